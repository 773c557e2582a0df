"""A simulated drive's cyclic synchronous position motion: one interpolation period per SYNC.

``CspStepper`` owns the axis (``physics.Axis``), the demand (``motion.DemandGenerator``), the
following-error monitor and the limit-switch inputs, and reads what it needs of the drive's
objects through ``value(index, subindex=0)``: the SYNC settings (``settings``, read on the first
SYNC after ``forget_settings``), the target, the halt and quick stop options and the
decelerations.

Contract.  ``step_period`` advances the axis by exactly one interpolation period T in
``ceil(T * control_rate_hz)`` equal servo steps.  In operation enabled, following the command,
the demand runs linearly from the previous target to 0x607A (after the limits of ``motion``);
halted, in quick stop active or in fault reaction active it ramps to rest from the axis' measured
position and velocity (``place_demand_at_axis``), at the deceleration the halt / quick stop
option selects (decelerations of 0x6084 / 0x6085 capped by 0x60C6).  Each servo step samples the
encoder and the demand at its start, checks the monitors there, then applies the loops' torque
over the step.  A following error or a limit switch (power stage on, not already reacting to a
fault) calls ``fault(emcy_code)`` at once, and the rest of the period ramps to rest from the axis
at 0x6085 with the monitors quiet.  It returns the period's last demand segment (None: the power
stage is off) and whether a limit acted on the demand or the torque saturated.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from sim_backends.cia402 import objects as obj
from sim_backends.cia402.motion import DemandGenerator, DemandLimits, Segment
from sim_backends.cia402.physics import (
    FOLLOWING_ERROR_FAULT,
    NO_FAULT,
    Axis,
    FollowingErrorMonitor,
    servo_period,
)
from sim_backends.cia402.state_machine import PowerState
from sim_backends.settings import AxisPhysics

SETTING_OBJECTS = frozenset(
    (
        obj.INTERPOLATION_TIME_PERIOD,
        obj.FOLLOWING_ERROR_WINDOW,
        obj.FOLLOWING_ERROR_TIMEOUT,
        obj.SOFTWARE_POSITION_LIMIT,
        obj.MAX_PROFILE_VELOCITY,
        obj.MAX_ACCELERATION,
        obj.MAX_DECELERATION,
    )
)  # what SyncSettings is made of


class SyncSettings(NamedTuple):
    """What every SYNC's motion reads from the drive's objects, in its own units."""

    period_s: float  # 0x60C2
    following_error_window: int  # 0x6065, counts
    following_error_timeout_s: float  # 0x6066
    limits: DemandLimits  # 0x607D, 0x607F, 0x60C5, 0x60C6


class CspStepper:
    """The CSP motion of one axis; see the module docstring."""

    def __init__(self, physics: AxisPhysics, value: Callable[..., Any]) -> None:
        self.physics = physics
        self._value = value
        self._counts_per_rad = physics.counts_per_rad
        self.axis = Axis(physics)
        self.demand = DemandGenerator(physics.initial_position_rad)
        self.monitor = FollowingErrorMonitor()
        self._inputs = np.array([self.axis.limit_switches], dtype=np.int64)  # the switch bits last seen
        self._stopping = False  # a stop ramp has begun (and been placed at the axis)
        self._sync_settings: SyncSettings | None = None  # read once, again after forget_settings

    def forget_settings(self) -> None:
        """One of ``SETTING_OBJECTS`` changed (or the objects were reset): read them again."""
        self._sync_settings = None

    def place_demand_at_axis(self, *, moving: bool) -> None:
        """The demand where the encoder says the axis is (and, ``moving``, as fast as it goes)."""
        velocity = self.axis.velocity_counts_s / self._counts_per_rad if moving else 0.0
        self.demand.place(self.axis.position_counts / self._counts_per_rad, velocity)
        self._stopping = moving

    def step_period(
        self,
        settings: SyncSettings,
        state: PowerState,
        follows_command: bool,
        halted: bool,
        fault: Callable[[int], None],
    ) -> tuple[Segment | None, bool]:
        """One interpolation period of servo steps in power state ``state``: the last demand segment
        (None: power stage off) and whether a limit acted.

        Each servo step samples the encoder and the demand at its start, checks the monitors there,
        then applies the loops' torque over the step (the drive's one-sample control delay).
        """
        period = settings.period_s
        steps = max(1, math.ceil(period * self.physics.control_rate_hz - 1e-9))
        dt = period / steps
        window, timeout_s = settings.following_error_window, settings.following_error_timeout_s
        segment, limited = self._segment(period, settings.limits, state, follows_command, halted)
        supervise = state is not PowerState.FAULT_REACTION_ACTIVE
        run = (self.axis, self.monitor, self._inputs)
        first, event, saturated = servo_period(*run, segment, 0.0, 0, steps, dt, window, timeout_s, supervise)
        limited = limited or saturated
        if event != NO_FAULT:
            fault(obj.EMCY_FOLLOWING_ERROR if event == FOLLOWING_ERROR_FAULT else obj.EMCY_REFERENCE_LIMIT)
            # The reaction ramps from where the axis is, from this step for the rest of the period,
            # with the monitors quiet: the fault (the power stage on) made the state FAULT REACTION
            # ACTIVE, in which a second fault changes nothing.
            t = first * dt
            self.place_demand_at_axis(moving=True)
            segment = self.demand.stop(self._deceleration(obj.QUICK_STOP_DECELERATION), period - t)
            _, _, saturated = servo_period(*run, segment, t, first, steps, dt, window, timeout_s, False)
            limited = limited or saturated
        return segment, limited

    def _segment(
        self, period: float, limits: DemandLimits, state: PowerState, follows_command: bool, halted: bool
    ) -> tuple[Segment | None, bool]:
        """This period's demand (None: power stage off) and whether a limit acted on it."""
        if not state.torque_on:
            return None, False
        if state is PowerState.OPERATION_ENABLED:
            if follows_command:
                self._stopping = False
                target_rad = self._value(obj.TARGET_POSITION) / self._counts_per_rad
                return self.demand.follow(target_rad, period, limits)
            option = self._value(obj.HALT_OPTION) if halted else 1
            return self._stop(self._stop_deceleration(option), period), False
        if state is PowerState.QUICK_STOP_ACTIVE:
            option = self._value(obj.QUICK_STOP_OPTION)
            option = option if option <= 4 else option - 4  # 5-8 ramp as 1-4
            return self._stop(self._stop_deceleration(option), period), False
        return self._stop(self._deceleration(obj.QUICK_STOP_DECELERATION), period), False

    def _stop(self, deceleration: float, period: float) -> Segment:
        if not self._stopping:
            self.place_demand_at_axis(moving=True)
        return self.demand.stop(deceleration, period)

    def _stop_deceleration(self, option: int) -> float:
        """Deceleration of halt option ``option`` (quick stop options 1-4 mean the same)."""
        if option == 1:
            return self._deceleration(obj.PROFILE_DECELERATION)
        if option == 2:
            return self._deceleration(obj.QUICK_STOP_DECELERATION)
        return self.physics.max_acceleration_rad_s2  # 3, 4: current (voltage) limit

    def _deceleration(self, index: int) -> float:
        counts = min(self._value(index), self._value(obj.MAX_DECELERATION))
        return max(1, counts) / self._counts_per_rad  # a zero ramp would never end

    def settings(self) -> SyncSettings:
        """The SYNC settings: read from the objects on the first SYNC after one of them changed."""
        if self._sync_settings is None:
            low = self._value(obj.SOFTWARE_POSITION_LIMIT, 1)
            high = self._value(obj.SOFTWARE_POSITION_LIMIT, 2)
            scale = self._counts_per_rad
            limits = DemandLimits(
                min_position_rad=low / scale if low <= high else -math.inf,
                max_position_rad=high / scale if low <= high else math.inf,
                max_velocity_rad_s=self._value(obj.MAX_PROFILE_VELOCITY) / scale,
                max_acceleration_rad_s2=self._value(obj.MAX_ACCELERATION) / scale,
                max_deceleration_rad_s2=self._value(obj.MAX_DECELERATION) / scale,
            )
            base, exponent = (
                self._value(obj.INTERPOLATION_TIME_PERIOD, 1),
                self._value(obj.INTERPOLATION_TIME_PERIOD, 2),
            )
            self._sync_settings = SyncSettings(
                period_s=base * 10.0**exponent,
                following_error_window=self._value(obj.FOLLOWING_ERROR_WINDOW),
                following_error_timeout_s=self._value(obj.FOLLOWING_ERROR_TIMEOUT) / 1000.0,
                limits=limits,
            )
        return self._sync_settings
