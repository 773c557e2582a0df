"""Seeded noise of the simulated vision board: pixel flips, dropped frames, exposure jitter.

Every random stream is derived from ``(seed, owner, purpose)`` with
``numpy.random.SeedSequence`` (never Python's ``hash()``, which is salted per
process), and each purpose has its own stream: switching one kind of noise
on or off leaves the draws of the others unchanged.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sim_backends.settings import BoardSettings, NoiseSettings


def _text_key(text: str) -> int:
    # A leading 0x01 byte keeps "a" and "\0a" apart; the int is arbitrary-size,
    # which SeedSequence accepts as a spawn-key word.
    return int.from_bytes(b"\x01" + text.encode("utf-8"), "big")


def rng_stream(seed: int, owner: str, purpose: str) -> np.random.Generator:
    """A PCG64 generator that depends only on ``(seed, owner, purpose)``.

    ``seed`` must be a non-negative int; ``owner`` is e.g. a view name
    ("left") or "scene", ``purpose`` what the draws are for ("pixels").
    """
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    sequence = np.random.SeedSequence(entropy=seed, spawn_key=(_text_key(owner), _text_key(purpose)))
    return np.random.Generator(np.random.PCG64(sequence))


class BoardNoise:
    """The noise of one simulated board; one call of each method per frame, in frame order."""

    def __init__(self, noise: NoiseSettings, board: BoardSettings, seed: int, view: str) -> None:
        self._flip_prob = noise.pixel_flip_prob
        self._drop_prob = noise.drop_prob
        self._jitter_s = noise.exposure_jitter_s
        # Grey level -> its inversion, as a lookup table.
        self._invert = np.where(
            np.arange(256) >= board.threshold, board.background_level, board.target_level
        ).astype(np.uint8)
        self._pixels = rng_stream(seed, view, "pixels")
        self._drops = rng_stream(seed, view, "drops")
        self._jitter = rng_stream(seed, view, "exposure_jitter")

    def exposure_offset(self) -> float:
        """Offset of this frame's exposure from its nominal time, s: Gaussian, clipped to +-3 sigma."""
        if self._jitter_s == 0.0:
            return 0.0
        z = float(self._jitter.standard_normal())
        return self._jitter_s * min(3.0, max(-3.0, z))

    def dropped(self) -> bool:
        """Whether this frame is lost on the link."""
        if self._drop_prob == 0.0:
            return False
        return bool(self._drops.random() < self._drop_prob)

    def flip_pixels(self, image: NDArray[np.uint8]) -> int:
        """Invert random pixels of ``image`` in place; return how many were drawn.

        An inverted pixel takes the background level if it was at or above the
        threshold, else the target level.  The count is drawn from
        Binomial(pixels, p) and the positions uniformly with replacement (a
        pixel drawn twice is inverted once): O(count), not O(pixels), per frame.
        """
        if self._flip_prob == 0.0:
            return 0
        count = int(self._pixels.binomial(image.size, self._flip_prob))
        if count == 0:
            return 0
        flat = image.reshape(-1)  # a view: the image is C-contiguous
        # floor(U * n) with U in [0, 1) is uniform on 0..n-1 (n < 2^53) and costs a
        # third of Generator.integers for a handful of draws.
        index = (self._pixels.random(count) * image.size).astype(np.intp)
        flat[index] = self._invert[flat[index]]
        return count
