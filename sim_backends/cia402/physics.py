"""Physics of one drive axis: the mechanics, the drive's own servo loops, its encoder, its monitors.

Pure: no CAN, no clock, no randomness.  The same sequence of calls gives bit-identical states
(only float arithmetic in a fixed order), which is what makes a simulated drive's motion a
function of its SYNC/RPDO sequence alone.

Mechanics.  A rigid axis of inertia ``J`` (everything reflected to the axis, i.e. after the gear):
``J w' = tau - b w - tau_c sign(w)``, with viscous friction ``b`` and Coulomb friction ``tau_c``.
At rest the axis sticks while ``|tau| <= tau_c``; a coasting axis whose velocity would cross zero
under friction alone stops there.  Integration is semi-implicit Euler at the control rate.

Drive control (what a servo drive runs internally, here at ``control_rate_hz``): a cascade of a
proportional position loop with velocity feed-forward, ``w_ref = w_ff + Kp (x_demand - x_enc)``,
clamped to ``+-max_velocity_rad_s``, and a PI velocity loop on the filtered encoder velocity,
``tau = Kv (w_ref - w_est) + Ki integral(w_ref - w_est)``, clamped to ``+-torque_limit_nm`` (which
bounds the acceleration, ``max_acceleration_rad_s2``); the integrator holds while the torque is
saturated (anti-windup).  Without power the torque is zero and the axis coasts.

Encoder.  ``counts_per_rev`` counts per motor revolution and ``gear_ratio`` motor revolutions per
axis revolution: ``counts = floor(x * counts_per_rad)``.  The loops see only the counts: the position
loop the quantised position, the velocity loop count differences through a first-order low-pass at
``velocity_filter_hz`` (also what the drive reports as velocity actual).

Monitors.  Limit switches are hardware positions (``negative_limit_rad`` / ``positive_limit_rad``)
read as the bits of 0x60FD; ``FollowingErrorMonitor`` is the 0x6065 / 0x6066 check.

The servo step, the monitors and a whole interpolation period of steps (``servo_period``) are
compiled (``drivers.kernels``): a drive runs eight servo steps per 1 ms SYNC, and four drives'
worth of them as Python was ~0.2 ms of every cycle of a rig with simulated CAN heads.
"""

from __future__ import annotations

import math

import numpy as np
from numba import types

from drivers.kernels import kernel
from sim_backends.cia402.motion import Segment, compiled_segment_at
from sim_backends.settings import AxisPhysics

NEGATIVE_LIMIT_BIT = 1 << 0  # 0x60FD bit 0
POSITIVE_LIMIT_BIT = 1 << 1  # 0x60FD bit 1


# Axis.state: the axis and its loops; Axis.parameters: the physics, in the order the kernels read.
_POSITION, _VELOCITY, _TORQUE, _SATURATED, _COUNTS, _VELOCITY_ESTIMATE, _INTEGRAL = range(7)
_STATE_SIZE = 7
#: ``servo_period`` events: the steps ran to the end, or a monitor faulted at the step returned.
NO_FAULT, LIMIT_SWITCH_FAULT, FOLLOWING_ERROR_FAULT = 0, 1, 2
#: 0x6065 value that switches the following-error check off.
FOLLOWING_ERROR_OFF = 0xFFFFFFFF


class Axis:
    """One axis with its drive's servo loops; state in rad, rad/s, N m; encoder in counts.

    ``step`` advances by one control period ``dt`` (the caller keeps ``dt`` at or below
    ``1 / control_rate_hz``; it may vary from call to call).
    """

    def __init__(self, physics: AxisPhysics) -> None:
        self.physics = physics
        p = physics
        self.parameters = np.array(
            (
                p.counts_per_rad,
                p.position_gain_per_s,
                p.max_velocity_rad_s,
                p.velocity_gain_nm_s,
                p.torque_limit_nm,
                p.velocity_integral_nm,
                p.coulomb_friction_nm,
                p.viscous_friction_nm_s,
                p.inertia_kg_m2,
                p.velocity_filter_hz,
                p.negative_limit_rad,
                p.positive_limit_rad,
            )
        )
        self.state = np.zeros(_STATE_SIZE)
        self.state[_POSITION] = p.initial_position_rad
        self.state[_COUNTS] = math.floor(p.initial_position_rad * p.counts_per_rad)

    @property
    def position_rad(self) -> float:
        """True position of the axis (what a camera on it sees)."""
        return float(self.state[_POSITION])

    @property
    def velocity_rad_s(self) -> float:
        """True velocity of the axis."""
        return float(self.state[_VELOCITY])

    @property
    def torque_nm(self) -> float:
        """Torque applied in the last step."""
        return float(self.state[_TORQUE])

    @property
    def torque_saturated(self) -> bool:
        """Whether the torque limit clipped the controller in the last step."""
        return bool(self.state[_SATURATED])

    @property
    def position_counts(self) -> int:
        """The encoder reading (unbounded; the drive wraps it to INTEGER32)."""
        return int(self.state[_COUNTS])

    @property
    def velocity_counts_s(self) -> float:
        """The drive's filtered velocity estimate from encoder counts."""
        return float(self.state[_VELOCITY_ESTIMATE])

    @property
    def limit_switches(self) -> int:
        """0x60FD bits: bit 0 at or beyond the negative switch, bit 1 at or beyond the positive one."""
        p = self.physics
        return switch_bits(float(self.state[_POSITION]), p.negative_limit_rad, p.positive_limit_rad)

    def at_standstill(self) -> bool:
        """Whether the axis is (practically) at rest."""
        return abs(self.state[_VELOCITY]) < self.physics.standstill_velocity_rad_s

    def reset_controller(self) -> None:
        """Clear the velocity integrator (the drive does this when it enables its power stage)."""
        self.state[_INTEGRAL] = 0.0

    def step(self, demand_rad: float, demand_velocity_rad_s: float, dt: float, *, powered: bool) -> None:
        """One control period: run the loops on the encoder (if ``powered``), then the mechanics."""
        _step(self.state, self.parameters, demand_rad, demand_velocity_rad_s, dt, powered)


class FollowingErrorMonitor:
    """CiA 402 following error check: ``|demand - actual| > window`` for longer than ``timeout``.

    ``window`` is in counts (0x6065; 0xFFFFFFFF switches the check off), ``timeout`` in s (0x6066 is
    in ms).  ``update`` is called once per control period with that period's error and length.
    """

    OFF = FOLLOWING_ERROR_OFF

    def __init__(self) -> None:
        self.state = np.zeros(1)  # how long the error has been outside the window, s

    def reset(self) -> None:
        """Forget how long the error has been outside the window."""
        self.state[0] = 0.0

    def update(self, error_counts: float, dt: float, window_counts: int, timeout_s: float) -> bool:
        """Whether the following error has now been outside the window for longer than the timeout."""
        return _following_error(self.state, error_counts, dt, window_counts, timeout_s)


def servo_period(
    axis: Axis,
    monitor: FollowingErrorMonitor,
    inputs: np.ndarray,
    segment: Segment | None,
    start_s: float,
    first: int,
    steps: int,
    dt: float,
    window_counts: int,
    timeout_s: float,
    supervise: bool,
) -> tuple[int, int, bool]:
    """Servo steps ``first .. steps - 1`` of a period: ``(step, event, limited)``.

    Each step samples the demand ``segment`` (None: power stage off)
    at ``step * dt - start_s``, checks the limit switches (a rising edge, or a demand moving
    into a pressed one) and the following error when ``supervise``, then runs the axis.  A
    monitor that faults stops the loop at that step, before its axis step, with the event
    (``LIMIT_SWITCH_FAULT``, ``FOLLOWING_ERROR_FAULT``); else ``step == steps`` and ``NO_FAULT``.
    ``limited``: the torque saturated in a step.  ``inputs`` (one int64) holds the switch
    bits of the previous step, for the edges.
    """
    powered = segment is not None
    if segment is None:
        x0 = v0 = a0 = stop = 0.0
    else:
        x0, v0 = segment.start_rad, segment.velocity_rad_s
        a0, stop = segment.acceleration_rad_s2, segment.stop_s
    step, event, limited = _servo_period(
        axis.state,
        axis.parameters,
        monitor.state,
        inputs,
        powered,
        x0,
        v0,
        a0,
        stop,
        start_s,
        first,
        steps,
        dt,
        window_counts,
        timeout_s,
        supervise,
    )
    return step, event, bool(limited)


def switch_bits(position_rad: float, negative_limit_rad: float, positive_limit_rad: float) -> int:
    """The 0x60FD limit switch bits of an axis at ``position_rad``.

    Plain Python for the drive's status reads (a compiled call from Python costs more than this
    does), and compiled for the servo loop as ``_switch_bits``: one rule, one source.
    """
    bits = 0
    if position_rad <= negative_limit_rad:
        bits |= NEGATIVE_LIMIT_BIT
    if position_rad >= positive_limit_rad:
        bits |= POSITIVE_LIMIT_BIT
    return bits


# ------------------------------------------------------------------------------------ the kernels
# See drivers.kernels.  The arithmetic is the Python's it replaced, in the same order
# (bit-identical states).

_switch_bits = kernel(types.int64(types.float64, types.float64, types.float64))(switch_bits)


@kernel(types.int64(types.float64[::1], types.float64[::1]))
def _limit_bits(state, parameters):
    return _switch_bits(state[_POSITION], parameters[10], parameters[11])


@kernel(types.boolean(types.float64[::1], types.float64, types.float64, types.int64, types.float64))
def _following_error(state, error_counts, dt, window_counts, timeout_s):
    if window_counts == FOLLOWING_ERROR_OFF or abs(error_counts) <= window_counts:
        state[0] = 0.0
        return False
    state[0] += dt
    return state[0] > timeout_s


@kernel(
    types.void(
        types.float64[::1], types.float64[::1], types.float64, types.float64, types.float64, types.boolean
    )
)
def _step(s, p, demand_rad, demand_velocity_rad_s, dt, powered):
    cpr, kp, max_velocity, kv, torque_limit = p[0], p[1], p[2], p[3], p[4]
    ki, coulomb, viscous, inertia, filter_hz = p[5], p[6], p[7], p[8], p[9]
    if powered:
        measured = s[_COUNTS] / cpr
        velocity_ref = demand_velocity_rad_s + kp * (demand_rad - measured)
        velocity_ref = max(-max_velocity, min(max_velocity, velocity_ref))
        error = velocity_ref - s[_VELOCITY_ESTIMATE] / cpr
        torque = kv * error + s[_INTEGRAL]
        saturated = abs(torque) > torque_limit
        if saturated:
            torque = math.copysign(torque_limit, torque)
        else:
            s[_INTEGRAL] += ki * error * dt
    else:
        torque = 0.0
        saturated = False
        s[_INTEGRAL] = 0.0
    s[_TORQUE] = torque
    s[_SATURATED] = saturated
    # mechanics: semi-implicit Euler with stiction (module docstring)
    w = s[_VELOCITY]
    if not (w == 0.0 and abs(torque) <= coulomb):  # else stiction holds the axis
        direction = math.copysign(1.0, w) if w != 0.0 else math.copysign(1.0, torque)
        friction = coulomb * direction + viscous * w
        new_w = w + (torque - friction) / inertia * dt
        if w != 0.0 and new_w * w <= 0.0 and abs(torque) <= coulomb:
            new_w = 0.0  # friction stops the axis; it does not push it backwards
        s[_VELOCITY] = new_w
        s[_POSITION] += new_w * dt
    # encoder, and the drive's filtered velocity from its counts
    counts = math.floor(s[_POSITION] * cpr)
    alpha = dt / (dt + 1.0 / (2.0 * math.pi * filter_hz))
    s[_VELOCITY_ESTIMATE] += alpha * ((counts - s[_COUNTS]) / dt - s[_VELOCITY_ESTIMATE])
    s[_COUNTS] = counts


_PERIOD_SIGNATURE = types.UniTuple(types.int64, 3)(
    types.float64[::1],  # axis state
    types.float64[::1],  # axis parameters
    types.float64[::1],  # following-error monitor state
    types.int64[::1],  # the switch bits of the previous step
    types.boolean,  # powered
    *[types.float64] * 5,  # segment start, velocity, acceleration, stop; start_s
    types.int64,  # first
    types.int64,  # steps
    types.float64,  # dt
    types.int64,  # window
    types.float64,  # timeout_s
    types.boolean,  # supervise
)


@kernel(_PERIOD_SIGNATURE)
def _servo_period(
    s, p, monitor, inputs, powered, x0, v0, a0, stop, start_s, first, steps, dt, window, timeout_s, supervise
):
    """``servo_period``: ``(step, event, limited)``."""
    limited = 0
    for i in range(first, steps):
        if not powered:
            _step(s, p, 0.0, 0.0, dt, False)
            inputs[0] = _limit_bits(s, p)
            continue
        position, velocity = compiled_segment_at(x0, v0, a0, stop, i * dt - start_s)
        # the monitors, at the step's start
        switches = _limit_bits(s, p)
        rising = switches & ~inputs[0]
        inputs[0] = switches
        if supervise:
            into = (switches & POSITIVE_LIMIT_BIT != 0 and velocity > 0.0) or (
                switches & NEGATIVE_LIMIT_BIT != 0 and velocity < 0.0
            )
            if rising != 0 or into:
                return i, LIMIT_SWITCH_FAULT, limited
            if _following_error(monitor, position * p[0] - s[_COUNTS], dt, window, timeout_s):
                return i, FOLLOWING_ERROR_FAULT, limited
        _step(s, p, position, velocity, dt, True)
        if s[_SATURATED]:
            limited = 1
    return steps, NO_FAULT, limited


def _warm_up() -> None:
    """Call the kernels once at import: a dispatcher's first call fills its type caches (~0.3 ms,
    ``drivers.kernels``), which must not land in a drive's SYNC."""
    axis, monitor = Axis(AxisPhysics()), FollowingErrorMonitor()
    inputs = np.zeros(1, dtype=np.int64)
    for segment in (Segment(0.0, 0.1), None):
        servo_period(axis, monitor, inputs, segment, 0.0, 0, 2, 1e-4, 10, 0.01, True)
    axis.step(0.0, 0.0, 1e-4, powered=True)
    monitor.update(1.0, 1e-4, 10, 0.01)


_warm_up()
