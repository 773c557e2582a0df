"""Seeded noise: stable streams, flip statistics, clipped jitter, drop rate."""

from __future__ import annotations

import numpy as np
import pytest

from sim_backends.noise import _BLOCK, BoardNoise, rng_stream
from sim_backends.settings import BoardSettings, NoiseSettings


def test_streams_depend_only_on_seed_owner_and_purpose():
    draw = lambda *key: rng_stream(*key).random(4).tolist()  # noqa: E731
    assert draw(3, "left", "pixels") == draw(3, "left", "pixels")
    keys = [(3, "left", "pixels"), (4, "left", "pixels"), (3, "right", "pixels"), (3, "left", "drops")]
    assert len({tuple(draw(*k)) for k in keys}) == len(keys)
    # field boundaries matter: ("ab", "c") is not ("a", "bc")
    assert draw(0, "ab", "c") != draw(0, "a", "bc")
    # pinned: the derivation must not change silently between versions (it decides every frame)
    # (also across processes: no hash() salt is involved)
    assert rng_stream(0, "left", "pixels").integers(0, 2**31, size=3).tolist() == [
        1858637595,
        681556738,
        1960080191,
    ]


def test_pixel_flips_invert_about_the_threshold_at_the_expected_rate():
    board = BoardSettings()
    noise = BoardNoise(NoiseSettings(pixel_flip_prob=1e-3), board, seed=1, view="left", pixels=128 * 128)
    flipped = 0
    frames = 400
    for _ in range(frames):
        image = np.full((128, 128), board.background_level, np.uint8)
        image[:, :64] = board.target_level
        before = image.copy()
        noise.flip_pixels(image)
        changed = image != before
        flipped += int(changed.sum())
        assert (image[changed] == np.where(before[changed] >= board.threshold, 30, 200)).all()
    expected = frames * 128 * 128 * 1e-3
    assert flipped == pytest.approx(expected, rel=0.05)


def test_no_noise_draws_nothing_and_changes_nothing():
    noise = BoardNoise(
        NoiseSettings(pixel_flip_prob=0.0, exposure_jitter_s=0.0), BoardSettings(), 0, "x", pixels=128 * 128
    )
    image = np.full((8, 8), 30, np.uint8)
    assert noise.flip_pixels(image) == 0 and (image == 30).all()
    assert noise.exposure_offset() == 0.0 and not noise.dropped()


def test_exposure_jitter_is_gaussian_and_clipped_at_three_sigma():
    sigma = 20e-6
    noise = BoardNoise(NoiseSettings(exposure_jitter_s=sigma), BoardSettings(), 0, "left", pixels=128 * 128)
    offsets = np.array([noise.exposure_offset() for _ in range(20000)])
    assert np.abs(offsets).max() <= 3 * sigma
    assert offsets.std() == pytest.approx(sigma, rel=0.05)
    assert abs(offsets.mean()) < 3 * sigma / np.sqrt(len(offsets)) * 3


def test_drop_rate():
    noise = BoardNoise(NoiseSettings(drop_prob=0.1), BoardSettings(), 5, "left", pixels=128 * 128)
    drops = sum(noise.dropped() for _ in range(10000))
    assert drops == pytest.approx(1000, abs=100)


def test_block_draws_are_the_stream_in_order():
    """Draws are made in blocks; across block boundaries they are still the stream's values in order."""
    sigma = 20e-6
    noise = BoardNoise(NoiseSettings(exposure_jitter_s=sigma), BoardSettings(), 3, "left", pixels=128 * 128)
    stream = rng_stream(3, "left", "exposure_jitter")
    expected = [sigma * min(3.0, max(-3.0, float(stream.standard_normal()))) for _ in range(10000)]
    assert [noise.exposure_offset() for _ in range(10000)] == expected


def test_more_flips_than_a_block_holds():
    """A frame that needs more positions than a block holds still gets uniform, independent ones."""
    noise = BoardNoise(NoiseSettings(pixel_flip_prob=0.5), BoardSettings(), 2, "left", pixels=128 * 128)
    fractions = []
    for _ in range(20):
        image = np.full((128, 128), 30, np.uint8)
        count = noise.flip_pixels(image)
        assert count > _BLOCK
        fractions.append((image != 30).mean())
    # n draws with replacement among n pixels at p = 0.5 leave 1 - exp(-0.5) of them flipped
    assert np.mean(fractions) == pytest.approx(1.0 - np.exp(-0.5), rel=0.01)
