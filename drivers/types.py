"""Value types that flow between devices and the runtime in one cycle.

They are immutable ``NamedTuple``s: cheap to build in the 1 ms hot path,
hashable, and safe to keep in histories.  Times are seconds on the run's
clock (the time the scheduler passed to ``read``), angles radians, image
coordinates pixels with ``u`` = column, ``v`` = row, origin at the top-left
pixel's centre.
"""

from __future__ import annotations

import math
from enum import IntFlag
from typing import NamedTuple

# A line may miss its epipole by this (px, plus a part relative to the epipole's coordinates) and
# still "pass through the epipole" (SPEC.md C4.6); the wire protocol states the numbers.
from firmware_protocol.clauses import LINE_EPIPOLE_TOLERANCE_PX, LINE_EPIPOLE_TOLERANCE_REL

#: A rig's choice of self-windowing (``tracking.self_window``), which every board backend honours:
#: the whole frame, the conventional 2D self-window, or 3D with epipolar masks
#: (``docs/tracking-math.md`` sections 8 and 9).
SELF_WINDOW_MODES = ("none", "2d", "3d")


class WindowFlags(IntFlag):
    """Per-window status bits a vision board reports with each window's moments."""

    NONE = 0
    SATURATED = 1  # a moment accumulator overflowed; the moments are not trustworthy
    LOST = 2  # the window holds no target pixel (m00 == 0)
    MASKED = 4  # a mask other than the 2D self-window was applied (3D self-windowing)
    REACQUIRING = 8  # the window was reset to the full frame this frame


class Moments(NamedTuple):
    """Raw image moments of order 0 to 2, ``m_ij = sum u^i v^j I(u, v)``.

    Integers for a binary image, exactly as a vision chip accumulates them.
    """

    m00: int
    m10: int
    m01: int
    m20: int
    m11: int
    m02: int


class WindowFeatures(NamedTuple):
    """The features of one tracking window in one frame.

    ``frontier`` (3D self-windowing, ``docs/tracking-math.md`` section 9 step 2): the window's pixels of
    largest and smallest angle about the epipole of the mask in force, ``(f_max_u, f_max_v,
    f_min_u, f_min_v)`` in pixels; None when the board sent none (2D mode, no epipole known
    yet, an empty window, or the epipole inside the pattern).
    """

    moments: Moments
    flags: WindowFlags = WindowFlags.NONE
    frontier: tuple[int, int, int, int] | None = None


class FeatureFrame(NamedTuple):
    """One frame of features from a vision board.

    ``frame_id`` increases by one per frame the board produced (gaps mean
    frames were lost on the way); ``exposure_time`` is the middle of the
    exposure on the run's clock.
    """

    frame_id: int
    exposure_time: float
    windows: tuple[WindowFeatures, ...]


class EpipolarMask(NamedTuple):
    """The 3D self-window mask of one board (``docs/tracking-math.md`` section 9 step 4), in its pixels.

    The board keeps only the pixels of its tentative pattern in the wedge at ``epipole``
    between ``line1`` and ``line2`` (``a u + b v + c = 0``, both through the epipole) that
    holds the pattern's centroid, each line first moved ``dilation_px`` away from it.  The
    same value is what the host sends, what MASK_UPDATE carries and what the chip applies
    (``drivers.cpv_chip``).
    """

    epipole: tuple[float, float]
    line1: tuple[float, float, float]
    line2: tuple[float, float, float]
    dilation_px: int

    def problem(self) -> str | None:
        """Why a chip refuses the mask (BAD_VALUE), or None: finite, real lines through the epipole."""
        values = (*self.epipole, *self.line1, *self.line2)
        if not all(math.isfinite(x) for x in values):
            return "non-finite value"
        eu, ev = self.epipole
        for name, (a, b, c) in (("line1", self.line1), ("line2", self.line2)):
            norm = math.hypot(a, b)
            if norm == 0.0:
                return f"{name} has a = b = 0"
            distance = abs(a * eu + b * ev + c) / norm
            if distance > LINE_EPIPOLE_TOLERANCE_PX + LINE_EPIPOLE_TOLERANCE_REL * (abs(eu) + abs(ev)):
                return f"{name} misses the epipole by {distance:.3g} px"
        return None


class BoardRequest(NamedTuple):
    """What the host asks of a vision board for the next frame."""

    reacquire: bool = False  # reset the self-window to the full frame (drops a 3D mask)
    mask: EpipolarMask | None = None  # 3D self-windowing: the mask for the next frame (replaces the last)


class AxisState(NamedTuple):
    """Measured state of one servo axis."""

    position: float  # rad
    velocity: float  # rad/s


class HeadState(NamedTuple):
    """Measured state of a pan-tilt head, sampled at ``stamp``."""

    stamp: float
    pan: AxisState
    tilt: AxisState
    fault: str | None = None  # None when healthy, else what the drive reports


class HeadSetpoint(NamedTuple):
    """Position setpoints for the next cycle (cyclic synchronous position)."""

    pan: float  # rad
    tilt: float  # rad


class AxisLimits(NamedTuple):
    """Limits of one axis; setpoints never leave them (see ``runtime.safety``)."""

    min_position: float  # rad
    max_position: float  # rad
    max_velocity: float  # rad/s
    max_acceleration: float  # rad/s^2


class TargetTruth(NamedTuple):
    """The true state of a simulated target, in the rig frame."""

    position: tuple[float, float, float]  # centre, m
    axis: tuple[float, float, float]  # unit vector along the symmetry axis (sign meaningless)
    semi_axes: tuple[float, float]  # (a_s, b_s), m, a_s along the axis
