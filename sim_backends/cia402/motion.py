"""The drive's position demand, one interpolation period at a time (pure, in rad).

In cyclic synchronous position mode the demand runs linearly from where the previous period left
it to the new target over one interpolation period (``follow``).  Before that the target is limited
the way the drive's objects say: clamped to the software position limits (0x607D), and the
period's velocity to the max profile velocity (0x607F) and its change to the max acceleration /
deceleration (0x60C5 / 0x60C6).  Any clamp shows as "internal limit active".

When the drive stops by itself (halt, quick stop, fault reaction, or no mode in operation enabled)
the demand ramps its velocity down to zero at a given deceleration (``stop``) and then holds.  The
drive ``place``s the demand where the axis is when it enables, when a stop begins (the ramp starts
from the axis' own position and velocity, whatever the demand was) and while its power stage is off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from numba import types

from drivers.kernels import kernel


@dataclass(frozen=True)
class Segment:
    """Demand over one period: ``x(t) = x0 + v0 t + a t^2 / 2`` up to ``stop_s``, held after it."""

    start_rad: float
    velocity_rad_s: float
    acceleration_rad_s2: float = 0.0
    stop_s: float = math.inf

    def at(self, t: float) -> tuple[float, float]:
        """Demand position and velocity ``t`` seconds into the segment."""
        return segment_at(self.start_rad, self.velocity_rad_s, self.acceleration_rad_s2, self.stop_s, t)


@dataclass(frozen=True)
class DemandLimits:
    """The limits ``follow`` applies, from the drive's objects, in rad, rad/s and rad/s^2."""

    min_position_rad: float = -math.inf
    max_position_rad: float = math.inf
    max_velocity_rad_s: float = math.inf
    max_acceleration_rad_s2: float = math.inf
    max_deceleration_rad_s2: float = math.inf


class DemandGenerator:
    """Where the demand is at the end of the last period, and the next period's segment."""

    def __init__(self, position_rad: float) -> None:
        self.position_rad = position_rad
        self.velocity_rad_s = 0.0

    @property
    def at_rest(self) -> bool:
        """Whether the demand stands still."""
        return self.velocity_rad_s == 0.0

    def place(self, position_rad: float, velocity_rad_s: float = 0.0) -> None:
        """Put the demand at ``position_rad``, moving at ``velocity_rad_s``."""
        self.position_rad = position_rad
        self.velocity_rad_s = velocity_rad_s

    def follow(self, target_rad: float, period_s: float, limits: DemandLimits) -> tuple[Segment, bool]:
        """Linear segment to the (limited) target over ``period_s``; also whether a limit acted."""
        target = min(limits.max_position_rad, max(limits.min_position_rad, target_rad))
        limited = target != target_rad
        velocity = (target - self.position_rad) / period_s
        capped = max(-limits.max_velocity_rad_s, min(limits.max_velocity_rad_s, velocity))
        previous = self.velocity_rad_s
        speeding_up = capped * previous >= 0.0 and abs(capped) > abs(previous)
        rate = limits.max_acceleration_rad_s2 if speeding_up else limits.max_deceleration_rad_s2
        capped = max(previous - rate * period_s, min(previous + rate * period_s, capped))
        limited = limited or capped != velocity
        segment = Segment(self.position_rad, capped)
        self._end(segment, period_s)
        return segment, limited

    def stop(self, deceleration_rad_s2: float, duration_s: float) -> Segment:
        """Segment that ramps the velocity to zero at ``deceleration_rad_s2`` and then holds."""
        v = self.velocity_rad_s
        if v == 0.0:
            segment = Segment(self.position_rad, 0.0, 0.0, 0.0)
        else:
            a = abs(deceleration_rad_s2)
            segment = Segment(self.position_rad, v, -math.copysign(a, v), abs(v) / a)
        self._end(segment, duration_s)
        return segment

    def _end(self, segment: Segment, t: float) -> None:
        self.position_rad, self.velocity_rad_s = segment.at(t)


def segment_at(
    start_rad: float, velocity_rad_s: float, acceleration_rad_s2: float, stop_s: float, t: float
) -> tuple[float, float]:
    """``Segment.at`` on the segment's fields.

    Plain Python for ``Segment.at`` (once a SYNC: a compiled call from Python costs more than
    this does), and compiled as ``compiled_segment_at`` for the drive's servo loop
    (``physics.servo_period``), so both sample the demand with the same code.
    """
    if t >= stop_s:
        t = stop_s
        end_velocity = 0.0
    else:
        end_velocity = velocity_rad_s + acceleration_rad_s2 * t
    return start_rad + velocity_rad_s * t + 0.5 * acceleration_rad_s2 * t * t, end_velocity


compiled_segment_at = kernel(types.UniTuple(types.float64, 2)(*[types.float64] * 5))(segment_at)
