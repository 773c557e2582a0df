"""The compiled chip kernels of drivers.cpv_chip against the numpy/cv2 reference, frame by frame.

Random sequences of moving blobs with salt-and-pepper noise, through every self-window mode,
dilations 0..3, random configured rectangles, random re-acquisitions and, in 3D mode, random
wedges and epipoles: flags, moments and the carried target must be equal, and the frontier points
equal or on the same line through the epipole.  (Pixels on one line through the epipole have one
angle; the kernels' atan2, the C library's, may rank them 1 ulp apart where numpy's vectorised
arctan2 gives a tie.  Either pixel gives the host the same epipolar line.)
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from drivers.cpv_chip import WindowTracker, frontier_points, mask_keep
from drivers.types import EpipolarMask
from tests.chip_reference import ReferenceTracker, wedge_keep
from tests.chip_reference import frontier_points as reference_frontier_points

WIDTH, HEIGHT = 96, 80


def blob_frame(rng: np.random.Generator, t: int, threshold: int) -> np.ndarray:
    """A grey frame: one or two ellipses drifting with ``t``, plus salt-and-pepper pixels."""
    frame = np.full((HEIGHT, WIDTH), threshold // 2, dtype=np.uint8)
    cx, cy = 48 + 20 * math.sin(0.05 * t), 40 + 15 * math.cos(0.07 * t)
    cv2.ellipse(frame, (round(cx), round(cy)), (9, 5), 15 + t, 0, 360, threshold + 10, -1)
    if t % 3:
        cv2.circle(frame, (round(cx) + 14, round(cy) - 3), 4, threshold, -1)  # exactly at threshold
    flips = rng.integers(0, frame.size, size=rng.integers(0, 40))
    flat = frame.reshape(-1)
    flat[flips] = np.where(flat[flips] >= threshold, 0, 255)
    return frame


def same_lines(got: tuple[int, ...], expected: tuple[int, ...], epipole: tuple[float, float]) -> bool:
    """Whether two frontier-point quadruples give the same two lines through ``epipole``."""
    if got == expected:
        return True
    eu, ev = epipole
    for i in (0, 2):
        du1, dv1 = got[i] - eu, got[i + 1] - ev
        du2, dv2 = expected[i] - eu, expected[i + 1] - ev
        if abs(du1 * dv2 - dv1 * du2) > 1e-9 * math.hypot(du1, dv1) * math.hypot(du2, dv2):
            return False
    return True


def random_wedge(rng: np.random.Generator) -> EpipolarMask:
    """Two lines through a random epipole (inside or far outside the frame)."""
    eu, ev = (rng.uniform(-2000, 2000), rng.uniform(-2000, 2000)) if rng.random() < 0.7 else (48.0, 40.0)
    lines = []
    for _ in range(2):
        angle = rng.uniform(0, math.pi)
        a, b = math.sin(angle), -math.cos(angle)
        lines.append((a, b, -(a * eu + b * ev)))
    return EpipolarMask((eu, ev), lines[0], lines[1], int(rng.integers(0, 3)))


@pytest.mark.parametrize("seed", range(12))
def test_the_kernels_match_the_reference_tracker(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mode = seed % 3
    dilation = int(rng.integers(0, 4))
    threshold = int(rng.integers(60, 200))
    x0, y0 = int(rng.integers(0, 30)), int(rng.integers(0, 30))
    rect = (x0, y0, int(rng.integers(x0 + 1, WIDTH + 1)), int(rng.integers(y0 + 1, HEIGHT + 1)))
    kernel = WindowTracker(rect, WIDTH, HEIGHT, mode, dilation, threshold)
    reference = ReferenceTracker(rect, WIDTH, HEIGHT, mode, dilation)
    lost = 0
    for t in range(150):
        frame = blob_frame(rng, t, threshold)
        if rng.random() < 0.05:
            kernel.reacquire_next = reference.reacquire_next = True
        wedge = random_wedge(rng) if mode == 2 and rng.random() < 0.6 else None
        epipole = wedge.epipole if wedge is not None else (None if rng.random() < 0.5 else (-500.0, 10.0))
        got = kernel.process(frame, wedge, epipole)
        binary = (frame >= threshold).view(np.uint8)
        expected = reference.process(binary, wedge, epipole)
        assert got[:2] == expected[:2], f"frame {t}"
        assert same_lines(got[2], expected[2], epipole), f"frame {t}: {got[2]} != {expected[2]}"
        assert np.array_equal(kernel.target(), reference.target()), f"frame {t}"
        lost += got[1][0] == 0
    assert lost < 150  # the sequence exercised tracking, not only empty windows


def test_wedge_keep_and_frontier_points_match_the_reference() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        wedge = random_wedge(rng)
        centroid = (rng.uniform(0, WIDTH), rng.uniform(0, HEIGHT))
        x0, y0 = int(rng.integers(0, 20)), int(rng.integers(0, 20))
        keep = mask_keep(wedge, x0, y0, 50, 40, centroid)
        assert np.array_equal(keep, wedge_keep(wedge, x0, y0, 50, 40, centroid))
        pattern = (rng.random((40, 50)) < 0.02).astype(np.uint8)
        ours = frontier_points(pattern, x0, y0, centroid, wedge.epipole)
        expected = reference_frontier_points(pattern, x0, y0, centroid, wedge.epipole)
        assert same_lines(ours, expected, wedge.epipole)
        assert all(type(v) is int for v in ours)  # plain ints, as the codec and the digest need


def test_the_tracker_refuses_what_the_unchecked_kernels_could_overrun() -> None:
    with pytest.raises(ValueError, match="not inside"):
        WindowTracker((0, 0, WIDTH + 1, HEIGHT), WIDTH, HEIGHT, 1, 1)
    with pytest.raises(ValueError, match="not inside"):
        WindowTracker((10, 10, 10, 20), WIDTH, HEIGHT, 0, 1)  # empty
    tracker = WindowTracker((0, 0, WIDTH, HEIGHT), WIDTH, HEIGHT, 1, 1)
    with pytest.raises(ValueError, match="frame"):
        tracker.process(np.zeros((HEIGHT - 1, WIDTH), dtype=np.uint8), None, None)
