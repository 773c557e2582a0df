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
"""

from __future__ import annotations

import math

from sim_backends.settings import AxisPhysics

NEGATIVE_LIMIT_BIT = 1 << 0  # 0x60FD bit 0
POSITIVE_LIMIT_BIT = 1 << 1  # 0x60FD bit 1


class Axis:
    """One axis with its drive's servo loops; state in rad, rad/s, N m; encoder in counts.

    ``step`` advances by one control period ``dt`` (the caller keeps ``dt`` at or below
    ``1 / control_rate_hz``; it may vary from call to call).
    """

    def __init__(self, physics: AxisPhysics) -> None:
        self.physics = physics
        self._counts_per_rad = physics.counts_per_rad
        self._position = physics.initial_position_rad
        self._velocity = 0.0
        self._torque = 0.0
        self._saturated = False
        self._counts = self._read_encoder()
        self._velocity_estimate = 0.0  # counts/s, filtered
        self._integral = 0.0  # N m

    @property
    def position_rad(self) -> float:
        """True position of the axis (what a camera on it sees)."""
        return self._position

    @property
    def velocity_rad_s(self) -> float:
        """True velocity of the axis."""
        return self._velocity

    @property
    def torque_nm(self) -> float:
        """Torque applied in the last step."""
        return self._torque

    @property
    def torque_saturated(self) -> bool:
        """Whether the torque limit clipped the controller in the last step."""
        return self._saturated

    @property
    def position_counts(self) -> int:
        """The encoder reading (unbounded; the drive wraps it to INTEGER32)."""
        return self._counts

    @property
    def velocity_counts_s(self) -> float:
        """The drive's filtered velocity estimate from encoder counts."""
        return self._velocity_estimate

    @property
    def limit_switches(self) -> int:
        """0x60FD bits: bit 0 at or beyond the negative switch, bit 1 at or beyond the positive one."""
        bits = 0
        if self._position <= self.physics.negative_limit_rad:
            bits |= NEGATIVE_LIMIT_BIT
        if self._position >= self.physics.positive_limit_rad:
            bits |= POSITIVE_LIMIT_BIT
        return bits

    def at_standstill(self) -> bool:
        """Whether the axis is (practically) at rest."""
        return abs(self._velocity) < self.physics.standstill_velocity_rad_s

    def reset_controller(self) -> None:
        """Clear the velocity integrator (the drive does this when it enables its power stage)."""
        self._integral = 0.0

    def step(self, demand_rad: float, demand_velocity_rad_s: float, dt: float, *, powered: bool) -> None:
        """One control period: run the loops on the encoder (if ``powered``), then the mechanics."""
        p = self.physics
        if powered:
            measured = self._counts / self._counts_per_rad
            velocity_ref = demand_velocity_rad_s + p.position_gain_per_s * (demand_rad - measured)
            velocity_ref = max(-p.max_velocity_rad_s, min(p.max_velocity_rad_s, velocity_ref))
            error = velocity_ref - self._velocity_estimate / self._counts_per_rad
            torque = p.velocity_gain_nm_s * error + self._integral
            self._saturated = abs(torque) > p.torque_limit_nm
            if self._saturated:
                torque = math.copysign(p.torque_limit_nm, torque)
            else:
                self._integral += p.velocity_integral_nm * error * dt
        else:
            torque = 0.0
            self._saturated = False
            self._integral = 0.0
        self._torque = torque
        self._integrate(torque, dt)
        counts = self._read_encoder()
        alpha = dt / (dt + 1.0 / (2.0 * math.pi * p.velocity_filter_hz))
        self._velocity_estimate += alpha * ((counts - self._counts) / dt - self._velocity_estimate)
        self._counts = counts

    def _integrate(self, torque: float, dt: float) -> None:
        p = self.physics
        w = self._velocity
        if w == 0.0 and abs(torque) <= p.coulomb_friction_nm:
            return  # stiction holds the axis
        direction = math.copysign(1.0, w) if w != 0.0 else math.copysign(1.0, torque)
        friction = p.coulomb_friction_nm * direction + p.viscous_friction_nm_s * w
        new_w = w + (torque - friction) / p.inertia_kg_m2 * dt
        if w != 0.0 and new_w * w <= 0.0 and abs(torque) <= p.coulomb_friction_nm:
            new_w = 0.0  # friction stops the axis; it does not push it backwards
        self._velocity = new_w
        self._position += new_w * dt

    def _read_encoder(self) -> int:
        return math.floor(self._position * self._counts_per_rad)


class FollowingErrorMonitor:
    """CiA 402 following error check: ``|demand - actual| > window`` for longer than ``timeout``.

    ``window`` is in counts (0x6065; 0xFFFFFFFF switches the check off), ``timeout`` in s (0x6066 is
    in ms).  ``update`` is called once per control period with that period's error and length.
    """

    OFF = 0xFFFFFFFF

    def __init__(self) -> None:
        self._outside_s = 0.0

    def reset(self) -> None:
        """Forget how long the error has been outside the window."""
        self._outside_s = 0.0

    def update(self, error_counts: float, dt: float, window_counts: int, timeout_s: float) -> bool:
        """Whether the following error has now been outside the window for longer than the timeout."""
        if window_counts == self.OFF or abs(error_counts) <= window_counts:
            self._outside_s = 0.0
            return False
        self._outside_s += dt
        return self._outside_s > timeout_s
