"""The CPV emulator: exact moments, the self-window, its flags, and the merge weakness.

The self-windowing of ``docs/tracking-math.md`` sections 8 and 9.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.cpv_emulator import CpvEmulator
from drivers.geometry import CameraIntrinsics, Pose
from drivers.types import EpipolarMask, WindowFlags
from firmware_protocol import SelfWindowMode
from sim_backends.render import FrameRenderer, sphere_shape

THRESHOLD = 128


def cv2_moments(mask: np.ndarray) -> tuple[int, ...]:
    m = cv2.moments(mask, binaryImage=True)
    values = (m["m00"], m["m10"], m["m01"], m["m20"], m["m11"], m["m02"])
    assert all(float(x).is_integer() for x in values)
    return tuple(int(x) for x in values)


def reference_step(previous: np.ndarray | None, image: np.ndarray, r: int) -> np.ndarray:
    """``docs/tracking-math.md`` section 8 on the whole frame: W = dilate(T_prev) (or all ones), T = W & S."""
    s = (image >= THRESHOLD).astype(np.uint8)
    if previous is None:
        return s
    window = cv2.dilate(previous, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    return window & s


def grey(mask: np.ndarray) -> np.ndarray:
    return np.where(mask, 200, 30).astype(np.uint8)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    density=st.floats(0.0, 1.0),
    r=st.integers(0, 4),
    size=st.sampled_from([(128, 128), (96, 128), (17, 5)]),
)
def test_moments_equal_cv2_and_window_equals_full_frame_reference(seed, density, r, size):
    rng = np.random.default_rng(seed)
    height, width = size
    emulator = CpvEmulator(width, height, THRESHOLD, r)
    previous = None
    # A sequence of frames whose blobs drift, with random clutter.
    for k in range(6):
        yy, xx = np.mgrid[0:height, 0:width]
        cx, cy = width * (0.3 + 0.05 * k), height * 0.5
        blob = (xx - cx) ** 2 + ((yy - cy) * 1.5) ** 2 < (0.2 * min(width, height) + 2) ** 2
        clutter = rng.random((height, width)) < density * 0.2
        image = grey(blob | clutter)
        features = emulator.process(image)
        expected = reference_step(previous, image, r)
        mask = emulator.target_mask()
        assert np.array_equal(mask, expected)
        assert tuple(features.moments) == cv2_moments(mask)
        assert all(type(x) is int for x in features.moments)
        previous = expected


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), p=st.floats(0.0, 1.0))
def test_full_frame_moments_of_random_masks_are_exact(seed, p):
    mask = (np.random.default_rng(seed).random((128, 128)) < p).astype(np.uint8)
    features = CpvEmulator(128, 128, THRESHOLD, 3).process(grey(mask))
    assert tuple(features.moments) == cv2_moments(mask)


def test_threshold_is_greater_or_equal():
    image = np.array([[127, 128, 129, 255]], dtype=np.uint8)
    features = CpvEmulator(4, 1, 128, 1).process(image)
    assert features.moments.m00 == 3
    assert features.moments.m10 == 1 + 2 + 3


def test_first_frame_and_reacquire_use_full_frame_and_flag_it():
    emulator = CpvEmulator(32, 32, THRESHOLD, 1)
    a = np.zeros((32, 32), bool)
    a[5:8, 5:8] = True
    b = np.zeros((32, 32), bool)
    b[20:23, 20:23] = True
    first = emulator.process(grey(a))
    assert first.flags == WindowFlags.REACQUIRING and first.moments.m00 == 9
    # The blob jumps further than r: outside the window, the target is lost ...
    lost = emulator.process(grey(b))
    assert lost.flags == WindowFlags.LOST and lost.moments.m00 == 0
    # ... and stays lost (the chip does not re-acquire by itself) ...
    assert emulator.process(grey(b)).flags == WindowFlags.LOST
    # ... until the host asks.
    emulator.reacquire()
    again = emulator.process(grey(b))
    assert again.flags == WindowFlags.REACQUIRING and again.moments.m00 == 9
    assert emulator.process(grey(b)).flags == WindowFlags.NONE


def test_self_window_follows_a_moving_blob_and_ignores_distant_clutter():
    intrinsics = CameraIntrinsics(fx=160.0, fy=160.0, cx=63.5, cy=63.5)
    renderer = FrameRenderer(intrinsics, 200, 30)
    emulator = CpvEmulator(128, 128, THRESHOLD, 3)
    clutter = (np.array([0.2, 0.2, 0.8]), sphere_shape(0.02))
    for k in range(50):
        # 1.5 px per frame to the right, less than r = 3
        x = -0.2 + k * 1.5 * 0.8 / 160.0
        target = (np.array([x, 0.0, 0.8]), sphere_shape(0.03))
        image = renderer.render(Pose.identity(), [target, clutter] if k > 0 else [target])
        features = emulator.process(image)
        m = features.moments
        expected_u = 63.5 + 160.0 * x / 0.8
        assert m.m00 > 0
        assert abs(m.m10 / m.m00 - expected_u) < 0.3, k
        assert abs(m.m01 / m.m00 - 63.5) < 0.3, k
    # The clutter blob (visible in the frame, away from the window) never entered the window.
    full = CpvEmulator(128, 128, THRESHOLD, 3).process(image).moments.m00
    assert full > m.m00


def test_obstacle_touching_the_window_merges_with_the_target():
    """An obstacle entering the window is tracked with the target (``docs/tracking-math.md`` section 8)."""
    intrinsics = CameraIntrinsics(fx=160.0, fy=160.0, cx=63.5, cy=63.5)
    renderer = FrameRenderer(intrinsics, 200, 30)
    emulator = CpvEmulator(128, 128, THRESHOLD, 3)
    target = (np.array([0.0, 0.0, 0.8]), sphere_shape(0.05))
    areas, centroids = [], []
    for k in range(40):
        obstacle = (np.array([0.35 - k * 0.01, 0.0, 0.6]), sphere_shape(0.02))
        m = emulator.process(renderer.render(Pose.identity(), [target, obstacle])).moments
        areas.append(m.m00)
        centroids.append(m.m10 / m.m00)
    alone = areas[0]
    assert all(a == alone for a in areas[:5])  # far away: not in the window
    merged = [k for k, a in enumerate(areas) if a > alone + 20]
    assert merged, "the obstacle never merged"
    k = merged[0]
    # m00 jumps within one frame once the obstacle reaches the window, and the centroid is biased.
    assert areas[k] - areas[k - 1] > 20
    assert centroids[k] - centroids[0] > 1.0


@pytest.mark.parametrize("r", [0, 2])
def test_empty_window_stays_cheap_and_lost(r):
    emulator = CpvEmulator(16, 16, THRESHOLD, r)
    assert emulator.process(np.zeros((16, 16), np.uint8)).flags == WindowFlags.REACQUIRING | WindowFlags.LOST
    assert emulator.process(np.full((16, 16), 255, np.uint8)).flags == WindowFlags.LOST


def _blob_frame() -> np.ndarray:
    """A 64 x 64 frame: a 12 x 8 target block and, touching it from above, a 6 x 6 'obstacle'."""
    mask = np.zeros((64, 64), dtype=np.uint8)
    mask[30:38, 20:32] = 1  # target, rows 30-37
    mask[24:30, 24:30] = 1  # obstacle, rows 24-29: merged with the target
    return mask


def test_3d_mode_cuts_the_pattern_to_the_wedge_and_reports_frontier_points() -> None:
    """``docs/tracking-math.md`` section 9 steps 2, 4, 5 on one frame, against independent half-planes."""
    frame = _blob_frame()
    emulator = CpvEmulator(64, 64, THRESHOLD, 2, SelfWindowMode.MODE_3D)
    first = emulator.process(grey(frame))  # no mask yet: the whole merged pattern, no frontier
    assert first.moments == cv2_moments(frame) and first.frontier is None
    assert not first.flags & WindowFlags.MASKED
    # epipole far to the left; two lines through it bounding rows 30..37 (slightly tilted, and
    # between pixel rows: a pixel exactly on a line is a matter of rounding)
    epipole = (-2000.0, 33.5)
    lines = []
    for row in (29.6, 37.4):
        slope = (row - epipole[1]) / (20.0 - epipole[0])
        lines.append((slope, -1.0, epipole[1] - slope * epipole[0]))
    emulator.set_mask(EpipolarMask(epipole, lines[0], lines[1], 0))
    features = emulator.process(grey(frame))
    assert features.flags & WindowFlags.MASKED
    # the reference: keep pixels on the centroid's side of each line (the centroid of P)
    vs, us = np.mgrid[0:64, 0:64]
    m = cv2.moments(frame, binaryImage=True)
    cu, cv = m["m10"] / m["m00"], m["m01"] / m["m00"]
    keep = np.ones_like(frame, dtype=bool)
    for a, b, c in lines:
        side = np.sign(a * cu + b * cv + c)
        keep &= side * (a * us + b * vs + c) >= 0.0
    expected = frame & keep.astype(np.uint8)
    assert features.moments == cv2_moments(expected)
    assert np.array_equal(emulator.target_mask(), expected)
    # frontier points: pixels of T with the extreme angles about the epipole
    f_max_u, f_max_v, f_min_u, f_min_v = features.frontier
    assert expected[f_max_v, f_max_u] and expected[f_min_v, f_min_u]
    angles = np.arctan2(vs - epipole[1], us - epipole[0])[expected == 1]
    assert np.arctan2(f_max_v - epipole[1], f_max_u - epipole[0]) == pytest.approx(angles.max())
    assert np.arctan2(f_min_v - epipole[1], f_min_u - epipole[0]) == pytest.approx(angles.min())
    # reacquire drops the mask (the whole pattern again) but keeps the epipole for frontier points
    emulator.reacquire()
    again = emulator.process(grey(frame))
    assert again.moments == cv2_moments(frame) and not again.flags & WindowFlags.MASKED
    assert again.frontier is not None


def test_masks_are_refused_and_counted_outside_3d_mode_or_when_malformed() -> None:
    frame = _blob_frame()
    good = EpipolarMask((-2000.0, 33.5), (0.0, -1.0, 33.5), (0.001, -1.0, 35.5), 0)
    emulator = CpvEmulator(64, 64, THRESHOLD, 2)  # 2D
    emulator.set_mask(good)
    assert emulator.refused_masks == 1
    assert not emulator.process(grey(frame)).flags & WindowFlags.MASKED
    emulator = CpvEmulator(64, 64, THRESHOLD, 2, SelfWindowMode.MODE_3D)
    emulator.set_mask(EpipolarMask((0.0, 0.0), (0.0, -1.0, 33.5), (0.0, -1.0, 35.5), 0))  # miss it
    emulator.set_mask(EpipolarMask((float("nan"), 0.0), (0.0, -1.0, 33.5), (0.0, -1.0, 35.5), 0))
    assert emulator.refused_masks == 2
    assert not emulator.process(grey(frame)).flags & WindowFlags.MASKED
