"""Emulation of what the Column Parallel Vision chip computes in each frame (tracking-math section 8).

Per frame, with ``I`` the grey frame:

    S_t = I >= threshold                    (>=: a pixel at exactly the threshold is target)
    W_t = dilate(T_{t-1}, r)                (square (2r+1) x (2r+1) element, Chebyshev radius r)
    P_t = W_t AND S_t,    T_t = P_t
    m_ij = sum u^i v^j T_t(u, v)            (i + j <= 2, exact Python ints)

On the first frame and on the frame after ``reacquire()`` the window is the
whole frame (``W_t = 1``) and the features carry ``REACQUIRING``.  A frame
with ``m00 == 0`` carries ``LOST``; its ``T_t`` is empty, so every later
window is empty too until the host asks to re-acquire: the chip never
re-acquires on its own.

Speed: ``W_t`` is zero outside the bounding box of ``T_{t-1}`` grown by ``r``,
so the threshold, the dilation and the moments are computed only in that
box.  The moments are two small matrix products in float64, exact because
every partial sum is an integer below 2^53 (a 128 x 128 frame's largest
moment is below 2^29); they are returned as Python ints.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.types import Moments, WindowFeatures, WindowFlags

_NO_MOMENTS = Moments(0, 0, 0, 0, 0, 0)


# (reacquiring, lost) -> flags, built once: IntFlag arithmetic per frame is slow.
_FLAGS = {
    (False, False): WindowFlags.NONE,
    (True, False): WindowFlags.REACQUIRING,
    (False, True): WindowFlags.LOST,
    (True, True): WindowFlags.REACQUIRING | WindowFlags.LOST,
}


class CpvEmulator:
    """The 2D self-windowing tracker of one chip; call ``process`` once per frame, in order."""

    def __init__(self, width: int, height: int, threshold: int, dilation_px: int) -> None:
        self.width = width
        self.height = height
        self.threshold = threshold
        self.dilation_px = dilation_px
        if width * height * max(width, height) ** 2 >= 2**53:
            raise ValueError(f"a {width} x {height} frame is too large for exact float64 moments")
        side = 2 * dilation_px + 1
        self._kernel = np.ones((side, side), dtype=np.uint8)
        u = np.arange(width, dtype=np.float64)
        v = np.arange(height, dtype=np.float64)
        self._row_powers_t = np.stack([np.ones_like(v), v, v * v], axis=0)  # 3 x height
        self._column_powers = np.stack([np.ones_like(u), u, u * u], axis=1)  # width x 3
        # T_{t-1} as a full frame of 0/1, plus the bounding box of its nonzero
        # pixels (inclusive), or None when it is empty.
        self._target = np.zeros((height, width), dtype=np.uint8)
        self._target_box: tuple[int, int, int, int] | None = None
        self._full_frame_next = True

    def reacquire(self) -> None:
        """Make the next frame's window the whole frame."""
        self._full_frame_next = True

    def target_mask(self) -> NDArray[np.uint8]:
        """``T_t`` of the last processed frame, 0/1, height x width (a copy)."""
        return self._target.copy()

    def process(self, image: NDArray[np.uint8]) -> WindowFeatures:
        """Run one frame (uint8, height x width) through the chip; return the window's features."""
        reacquiring = False
        r = self.dilation_px
        if self._full_frame_next:
            self._full_frame_next = False
            reacquiring = True
            x0, x1, y0, y1 = 0, self.width, 0, self.height
            target = self._threshold(image)
        elif self._target_box is None:
            return WindowFeatures(_NO_MOMENTS, WindowFlags.LOST)  # empty window: nothing can appear
        else:
            bx0, bx1, by0, by1 = self._target_box
            x0, x1 = max(0, bx0 - r), min(self.width, bx1 + r + 1)
            y0, y1 = max(0, by0 - r), min(self.height, by1 + r + 1)
            window = self._target[y0:y1, x0:x1]
            if r > 0:
                # The box holds every pixel of T_{t-1} within r of it, and cv2's
                # default border for dilation never adds pixels, so this equals
                # the full-frame dilation restricted to the box.
                window = cv2.dilate(window, self._kernel)
            target = self._threshold(image[y0:y1, x0:x1]) & window
        moments, box = self._moments(target, x0, y0)
        if self._target_box is not None:
            ox0, ox1, oy0, oy1 = self._target_box
            self._target[oy0 : oy1 + 1, ox0 : ox1 + 1] = 0
        if box is not None:
            nx0, nx1, ny0, ny1 = box
            self._target[ny0 : ny1 + 1, nx0 : nx1 + 1] = target[
                ny0 - y0 : ny1 - y0 + 1, nx0 - x0 : nx1 - x0 + 1
            ]
        self._target_box = box
        return WindowFeatures(moments, _FLAGS[reacquiring, box is None])

    def _threshold(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """``S = I >= threshold`` as 0/1 (cv2's strict ``>`` at threshold - 1: the same for integers)."""
        return cv2.threshold(image, self.threshold - 1, 1, cv2.THRESH_BINARY)[1]

    def _moments(
        self, target: NDArray[np.uint8], x0: int, y0: int
    ) -> tuple[Moments, tuple[int, int, int, int] | None]:
        """Moments of ``target`` placed at column ``x0``, row ``y0``; and its nonzero bounding box."""
        y1, x1 = y0 + target.shape[0], x0 + target.shape[1]
        # M[i][j] = sum v^i u^j T(u, v) = (rows' powers) . T . (columns' powers).  float64 is
        # exact here: every product and partial sum is an integer below 2^53 (checked in
        # __init__), so the result does not depend on the summation order.
        m = (self._row_powers_t[:, y0:y1] @ (target @ self._column_powers[x0:x1])).tolist()
        m00 = int(m[0][0])
        if m00 == 0:
            return _NO_MOMENTS, None
        moments = Moments(m00, int(m[0][1]), int(m[1][0]), int(m[0][2]), int(m[1][1]), int(m[2][0]))
        bx, by, bw, bh = cv2.boundingRect(target)
        return moments, (x0 + bx, x0 + bx + bw - 1, y0 + by, y0 + by + bh - 1)
