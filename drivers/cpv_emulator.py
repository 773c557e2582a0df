"""Emulation of what the Column Parallel Vision chip computes in each frame.

The chip's self-windowing of ``docs/tracking-math.md`` sections 8-9.  Per frame, with ``I`` the grey frame:

    S_t = I >= threshold                    (>=: a pixel at exactly the threshold is target)
    W_t = dilate(T_{t-1}, r)                (square (2r+1) x (2r+1) element, Chebyshev radius r)
    P_t = W_t AND S_t
    T_t = P_t AND M_t                       (3D mode with a mask in force, section 9; else T_t = P_t)
    m_ij = sum u^i v^j T_t(u, v)            (i + j <= 2, exact Python ints)

On the first frame and on the frame after ``reacquire()`` the window is the
whole frame (``W_t = 1``) and the features carry ``REACQUIRING``.  A frame
with ``m00 == 0`` carries ``LOST``; its ``T_t`` is empty, so every later
window is empty too until the host asks to re-acquire: the chip never
re-acquires on its own.  In 3D mode, once the host has sent a mask (and so
the epipole), each frame also carries the frontier points of ``T_t``.

This is one full-sensor window of ``drivers.cpv_chip.WindowTracker``, the
chip algorithm the simulated firmware runs too (its module docstring defines the edge
cases), behind the ``drivers.types`` values the in-process ``sim://`` board hands out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from drivers.cpv_chip import WindowTracker
from drivers.types import EpipolarMask, Moments, WindowFeatures, WindowFlags
from firmware_protocol import NO_POINT, SelfWindowMode

# flags int -> WindowFlags, built once: IntFlag construction per frame is slow.
_FLAGS = {bits: WindowFlags(bits) for bits in range(16)}


class CpvEmulator:
    """The self-windowing tracker of one chip; call ``process`` once per frame, in order.

    ``mode``: 2D (``docs/tracking-math.md`` section 8, the default) or 3D (section 9: ``set_mask``
    applies the host's wedge from the next frame on, and frames carry frontier points).  ``ValueError`` for a
    frame too large for exact int64 moments.
    """

    def __init__(
        self,
        width: int,
        height: int,
        threshold: int,
        dilation_px: int,
        mode: SelfWindowMode = SelfWindowMode.MODE_2D,
    ) -> None:
        if width * height * max(width, height) ** 2 >= 2**63:
            raise ValueError(f"a {width} x {height} frame is too large for exact int64 moments")
        self.mode = mode
        self._tracker = WindowTracker((0, 0, width, height), width, height, int(mode), dilation_px, threshold)
        self._mask: EpipolarMask | None = None
        self._epipole: tuple[float, float] | None = None
        self.refused_masks = 0

    def reacquire(self) -> None:
        """Make the next frame's window the whole frame; a 3D mask is dropped, its epipole kept."""
        self._tracker.reacquire_next = True
        self._mask = None

    def set_mask(self, mask: EpipolarMask) -> None:
        """Apply ``mask`` from the next frame on (3D mode; in other modes it is refused and counted).

        A mask with non-finite values or lines that miss its epipole is refused and counted,
        as the firmware NAKs it (SPEC.md C4.6); the mask in force stays.
        """
        if self.mode != SelfWindowMode.MODE_3D or mask.problem() is not None:
            self.refused_masks += 1
            return
        self._mask = mask
        self._epipole = mask.epipole

    def target_mask(self) -> NDArray[np.uint8]:
        """``T_t`` of the last processed frame, 0/1, height x width (a copy)."""
        return self._tracker.target()

    def process(self, image: NDArray[np.uint8]) -> WindowFeatures:
        """Run one frame (uint8, height x width) through the chip; return the window's features."""
        flags, m, frontier = self._tracker.process(image, self._mask, self._epipole)
        return WindowFeatures(Moments(*m), _FLAGS[flags], None if frontier[0] == NO_POINT else frontier)
