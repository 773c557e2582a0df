"""The CPV chip's window algorithm written with numpy and cv2, as an independent reference.

This was ``drivers.cpv_chip``'s implementation before its per-pixel work moved to compiled
kernels; ``tests/test_cpv_chip_kernels.py`` checks the kernels against it frame by frame.  It is
kept in tests only, as the oracle: the kernels are the one implementation the runtime uses.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.cpv_chip import NO_FRONTIER
from drivers.types import EpipolarMask
from firmware_protocol import WindowFlags

U8 = NDArray[np.uint8]
_REACQUIRING = int(WindowFlags.REACQUIRING)
_MASKED = int(WindowFlags.MASKED)
_LOST = int(WindowFlags.LOST)


def wedge_keep(
    wedge: EpipolarMask, x0: int, y0: int, width: int, height: int, centroid: tuple[float, float]
) -> U8:
    """0/1 mask (height x width) of the dilated wedge over the region at (x0, y0)."""
    u = np.arange(x0, x0 + width, dtype=np.float64)
    v = np.arange(y0, y0 + height, dtype=np.float64)
    keep: NDArray[np.bool_] | None = None
    cu, cv = centroid
    for a, b, c in (wedge.line1, wedge.line2):
        norm = math.hypot(a, b)
        side = a * cu + b * cv + c
        if side == 0.0:
            continue  # the centroid lies on this line: it cannot choose a side (module docstring)
        s = (1.0 if side > 0.0 else -1.0) / norm
        # signed distance towards the centroid's side >= -dilation (the line moved outward),
        # as one outer sum of a per-row and a per-column term: two passes over the region
        half = np.add.outer((s * b) * v + (s * c + wedge.dilation_px), (s * a) * u) >= 0.0
        keep = half if keep is None else keep & half
    if keep is None:
        return np.ones((height, width), dtype=np.uint8)
    return keep.view(np.uint8)


class ReferenceTracker:
    """One tracking window of the chip.  ``process`` once per captured frame, in order.

    ``rect`` is the configured window ``(x0, y0, x1, y1)``, half-open (SPEC.md C4.3).
    """

    def __init__(self, rect: tuple[int, int, int, int], width: int, height: int, mode: int, dilation: int):
        self.rect = rect
        self.width, self.height = width, height
        self.mode = mode  # SelfWindowMode value: 0 NONE, 1 2D, 2 3D
        self.dilation = dilation
        side = 2 * dilation + 1
        self._kernel = np.ones((side, side), dtype=np.uint8)
        self._target = np.zeros((height, width), dtype=np.uint8)  # T_prev, full frame
        self._box: tuple[int, int, int, int] | None = None  # T_prev's bounding box, inclusive
        self.reacquire_next = True
        u = np.arange(width, dtype=np.float64)
        v = np.arange(height, dtype=np.float64)
        self._rows = np.stack([np.ones_like(v), v, v * v], axis=0)  # 3 x height
        self._cols = np.stack([np.ones_like(u), u, u * u], axis=1)  # width x 3

    def target(self) -> U8:
        """T of the last processed frame, 0/1, full frame (a copy)."""
        return self._target.copy()

    def process(
        self, binary: U8, wedge: EpipolarMask | None, epipole: tuple[float, float] | None
    ) -> tuple[int, tuple[int, int, int, int, int, int], tuple[int, int, int, int]]:
        """``(flags, (m00, m10, m01, m20, m11, m02), (f_max_u, f_max_v, f_min_u, f_min_v))`` of a frame.

        ``binary`` is the full 0/1 frame; ``wedge`` the mask in force for this frame (3D mode), or
        None; ``epipole`` the one frontier points are measured from (None: NO_POINT).
        """
        flags = 0
        x0, y0, x1, y1 = self.rect
        # Whether the region the pattern covers holds T_prev (the dilated window does): then writing
        # T into that region also erases T_prev, and the target needs no separate clearing.
        covers_previous = False
        if self.mode == 0:
            pattern = binary[y0:y1, x0:x1]
        elif self.reacquire_next:
            self.reacquire_next = False
            flags |= _REACQUIRING
            pattern = binary[y0:y1, x0:x1]
        elif self._box is None:
            pattern = None  # an empty self-window stays empty until REACQUIRE
        else:
            bx0, bx1, by0, by1 = self._box
            r = self.dilation
            x0, x1 = max(0, bx0 - r), min(self.width, bx1 + r + 1)
            y0, y1 = max(0, by0 - r), min(self.height, by1 + r + 1)
            window = self._target[y0:y1, x0:x1]
            if r > 0:
                # the box holds every pixel within r of T_prev; cv2's default border never adds
                # pixels, so this is the full-frame dilation restricted to the box (as CpvEmulator)
                window = cv2.dilate(window, self._kernel)
            pattern = binary[y0:y1, x0:x1] & window
            covers_previous = True
        if wedge is not None:
            flags |= _MASKED
        moments = (0, 0, 0, 0, 0, 0)
        box = None
        frontier = NO_FRONTIER
        if pattern is not None:
            m = self._moments(pattern, x0, y0)
            if m[0] and wedge is not None:
                centroid = (m[1] / m[0], m[2] / m[0])  # P's centroid, before masking (C4.6)
                pattern = pattern & wedge_keep(wedge, x0, y0, x1 - x0, y1 - y0, centroid)
                m = self._moments(pattern, x0, y0)
            if m[0]:
                moments = m
                bx, by, bw, bh = cv2.boundingRect(pattern)
                box = (x0 + bx, x0 + bx + bw - 1, y0 + by, y0 + by + bh - 1)
                if self.mode == 2 and epipole is not None:
                    frontier = frontier_points(pattern, x0, y0, (m[1] / m[0], m[2] / m[0]), epipole)
        if self.mode != 0:
            if self._box is not None and not covers_previous:
                ox0, ox1, oy0, oy1 = self._box
                self._target[oy0 : oy1 + 1, ox0 : ox1 + 1] = 0
            if pattern is not None:
                # T is the pattern, which is zero outside its bounding box: the whole region at once
                self._target[y0:y1, x0:x1] = pattern
            self._box = box
        if moments[0] == 0:
            flags |= _LOST
        return flags, moments, frontier

    def _moments(self, pattern: U8, x0: int, y0: int) -> tuple[int, int, int, int, int, int]:
        """Exact moments of the 0/1 ``pattern`` placed at (x0, y0): float64 sums of integers < 2^53."""
        y1, x1 = y0 + pattern.shape[0], x0 + pattern.shape[1]
        m = (self._rows[:, y0:y1] @ (pattern @ self._cols[x0:x1])).tolist()
        return int(m[0][0]), int(m[0][1]), int(m[1][0]), int(m[0][2]), int(m[1][1]), int(m[2][0])


def frontier_points(
    pattern: U8, x0: int, y0: int, centroid: tuple[float, float], epipole: tuple[float, float]
) -> tuple[int, int, int, int]:
    """``drivers.cpv_chip.frontier_points`` with numpy's arctan2 (the same contract)."""
    vs, us = np.nonzero(pattern)
    if us.size == 0:
        return NO_FRONTIER
    eu, ev = epipole
    ru, rv = centroid[0] - eu, centroid[1] - ev
    if ru == 0.0 and rv == 0.0:
        return NO_FRONTIER
    du = (us + x0) - eu
    dv = (vs + y0) - ev
    angle = np.arctan2(ru * dv - rv * du, ru * du + rv * dv)
    i_max, i_min = int(np.argmax(angle)), int(np.argmin(angle))  # first in row-major order on ties
    if angle[i_max] - angle[i_min] >= math.pi:
        return NO_FRONTIER
    return int(us[i_max]) + x0, int(vs[i_max]) + y0, int(us[i_min]) + x0, int(vs[i_min]) + y0
