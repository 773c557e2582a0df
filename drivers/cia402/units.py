"""Head angles (rad) <-> drive position units (encoder counts at the motor), per axis.

The drive's position units are taken as its motor encoder's counts, as with
the CiA 402 factor group left at its defaults (gear ratio and feed constant
1): ``0x6064``/``0x607A``/``0x607D`` in counts, ``0x606C``/``0x607F`` in
counts/s, ``0x60C5``/``0x60C6``/``0x6085`` in counts/s^2.  With ``g`` the
gear ratio (motor revolutions per head revolution) and ``s`` the direction::

    angle = zero_offset + s * counts * 2 pi / (counts_per_rev * g)

Rounding.  A position becomes the nearest count (ties to even, Python's
``round``), clamped to INTEGER32; non-finite input raises ``ValueError``
(the head refuses NaN/inf before converting).  Limits round *outward*
(``limits_to_counts``) and magnitudes (velocities, accelerations and
windows written as drive limits) round *up*, so a drive limit is never
tighter than the angle limit it stands for: any setpoint inside the angle
limits, rounded to the nearest count, is inside the drive's limits.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from drivers.cia402.settings import Cia402AxisSettings

INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1
UINT32_MAX = 2**32 - 1


def clamp_int32(counts: int) -> int:
    """``counts`` clamped to the INTEGER32 range of CiA 402 positions and velocities."""
    return INT32_MIN if counts < INT32_MIN else INT32_MAX if counts > INT32_MAX else counts


class AxisScale(NamedTuple):
    """The linear map between one axis' head angle and its drive's counts."""

    counts_per_rad: float  # signed: the direction is folded in
    zero_offset_rad: float

    @classmethod
    def from_settings(cls, axis: Cia402AxisSettings) -> AxisScale:
        return cls(
            axis.direction * axis.counts_per_rev * axis.gear_ratio / (2.0 * math.pi), axis.zero_offset_rad
        )

    def to_counts(self, angle: float) -> int:
        """Position ``angle`` (rad) as the nearest count, clamped to INTEGER32."""
        if not math.isfinite(angle):
            raise ValueError(f"cannot convert a non-finite angle ({angle}) to counts")
        return clamp_int32(round((angle - self.zero_offset_rad) * self.counts_per_rad))

    def to_rad(self, counts: int) -> float:
        """Position ``counts`` as a head angle, rad."""
        return self.zero_offset_rad + counts / self.counts_per_rad

    def velocity_to_counts(self, rad_s: float) -> int:
        """Velocity ``rad_s`` as the nearest count/s, clamped to INTEGER32 (no offset)."""
        if not math.isfinite(rad_s):
            raise ValueError(f"cannot convert a non-finite velocity ({rad_s}) to counts/s")
        return clamp_int32(round(rad_s * self.counts_per_rad))

    def velocity_to_rad(self, counts_s: int) -> float:
        """Velocity ``counts_s`` (counts/s) as rad/s."""
        return counts_s / self.counts_per_rad

    def magnitude_to_counts(self, value: float) -> int:
        """A non-negative magnitude (a window, a velocity or acceleration limit) in counts, rounded up.

        Direction-free (absolute), clamped to UNSIGNED32, the type of the CiA 402 limit objects.
        """
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"a magnitude must be finite and >= 0, got {value}")
        return min(UINT32_MAX, math.ceil(value * abs(self.counts_per_rad)))

    def limits_to_counts(self, min_rad: float, max_rad: float) -> tuple[int, int]:
        """(min, max) counts of the angle interval ``[min_rad, max_rad]``, rounded outward.

        With direction -1 the angle limits swap ends: the lowest count is the highest angle.
        """
        a = (min_rad - self.zero_offset_rad) * self.counts_per_rad
        b = (max_rad - self.zero_offset_rad) * self.counts_per_rad
        lo, hi = min(a, b), max(a, b)
        return clamp_int32(math.floor(lo)), clamp_int32(math.ceil(hi))
