"""The host's safety rules for head setpoints, in one place.

Whatever the controller computes, what reaches a head passes through
``SetpointLimiter.limit`` first.  The rules, in the order they are applied
(documented for users in ``docs/safety.md``):

1. A non-finite request (NaN, +-inf) is never sent, and counted in
   ``rejected_non_finite``.  It is taken as a request to stop: the axis
   brakes to rest at the acceleration limit (a moving axis cannot stop in
   zero time) and then holds its last good setpoint.
2. The velocity implied by the step from the last setpoint is clamped so it
   changes by at most ``max_acceleration * period`` from the last velocity
   (acceleration limit), then to ``+-max_velocity`` (velocity limit).
3. Towards a position limit the speed is capped at ``sqrt(2 a d)`` (``d``
   the distance left), so the axis can always brake to a stop at the limit
   within the acceleration limit instead of hitting it at speed.
4. The position is clamped to ``[min_position, max_position]`` as a backstop.

Each clamp is counted.  Limits are the rig file's, checked at load time
(finite, ``min < max``, positive rates).
"""

from __future__ import annotations

import math

from drivers.types import AxisLimits


class SetpointLimiter:
    """Keeps one axis' position setpoints within its limits, cycle by cycle."""

    def __init__(self, limits: AxisLimits, period: float, initial_position: float) -> None:
        """Start at ``initial_position`` (clamped into the limits) at rest."""
        self.limits = limits
        self.period = period
        # The limits as plain floats, and the two products of them every call needs: limit() runs
        # for every axis every cycle, and attribute lookups are a good part of its cost.
        self._min_position, self._max_position = limits.min_position, limits.max_position
        self._max_velocity = limits.max_velocity
        self._dv_max = limits.max_acceleration * period
        self._two_a = 2.0 * limits.max_acceleration
        self.position = min(max(initial_position, limits.min_position), limits.max_position)
        self.velocity = 0.0
        self.rejected_non_finite = 0
        self.clamped_acceleration = 0
        self.clamped_velocity = 0
        self.clamped_position = 0

    def limit(self, requested: float) -> float:
        """Return the setpoint to send this cycle for the ``requested`` position."""
        if not math.isfinite(requested):
            self.rejected_non_finite += 1
            requested = self.position
        dt = self.period
        last_position, last_velocity = self.position, self.velocity
        min_position, max_position, max_velocity = self._min_position, self._max_position, self._max_velocity
        velocity = (requested - last_position) / dt
        dv_max = self._dv_max
        if velocity > last_velocity + dv_max:
            velocity = last_velocity + dv_max
            self.clamped_acceleration += 1
        elif velocity < last_velocity - dv_max:
            velocity = last_velocity - dv_max
            self.clamped_acceleration += 1
        if velocity > max_velocity:
            velocity = max_velocity
            self.clamped_velocity += 1
        elif velocity < -max_velocity:
            velocity = -max_velocity
            self.clamped_velocity += 1
        if velocity > 0.0:
            braking = math.sqrt(self._two_a * max(max_position - last_position, 0.0))
            if velocity > braking:
                velocity = braking
                self.clamped_position += 1
        elif velocity < 0.0:
            braking = math.sqrt(self._two_a * max(last_position - min_position, 0.0))
            if -velocity > braking:
                velocity = -braking
                self.clamped_position += 1
        position = last_position + velocity * dt
        if position > max_position or position < min_position:
            position = min(max(position, min_position), max_position)
            velocity = (position - last_position) / dt
            self.clamped_position += 1
        self.position = position
        self.velocity = velocity
        return position

    def counters(self) -> dict[str, int]:
        return {
            "rejected_non_finite": self.rejected_non_finite,
            "clamped_acceleration": self.clamped_acceleration,
            "clamped_velocity": self.clamped_velocity,
            "clamped_position": self.clamped_position,
        }
