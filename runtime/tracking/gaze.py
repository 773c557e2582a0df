"""Image-based PD gaze control of one pan-tilt head (``docs/tracking-math.md`` section 7).

Only the control law: the commanded angular velocities it returns are
saturated (velocity, acceleration, position) by ``runtime.safety`` and
integrated into position setpoints elsewhere.

Sign convention (``drivers.geometry``): positive pan turns the optical axis
towards +u (right in the image), positive tilt towards +v (down), so the
errors of :func:`angular_error` drive (pan, tilt) with no sign flips.
"""

from __future__ import annotations

import math

from drivers.geometry import CameraIntrinsics

__all__ = ["GazeController", "angular_error"]


def angular_error(u: float, v: float, intrinsics: CameraIntrinsics) -> tuple[float, float]:
    """(pan error, tilt error), rad, of the image point ``(u, v)`` (pixels) from the optical axis.

    ``(atan(x), atan(y))`` with ``(x, y, 1) = K^-1 (u, v, 1)``: for zero skew
    that is ``(atan((u - cx) / fx), atan((v - cy) / fy))``; with skew the
    column offset is first corrected by ``skew (v - cy) / fy`` (that is what
    ``K^-1`` does), so a point straight below the principal point in the
    scene gives no pan error.  Lens distortion is not removed here.
    """
    y = (v - intrinsics.cy) / intrinsics.fy
    x = (u - intrinsics.cx - intrinsics.skew * y) / intrinsics.fx
    return math.atan(x), math.atan(y)


def _pair(value: float | tuple[float, float], name: str) -> tuple[float, float]:
    pan, tilt = (value, value) if isinstance(value, int | float) else value
    pan, tilt = float(pan), float(tilt)
    if not (math.isfinite(pan) and math.isfinite(tilt) and pan >= 0.0 and tilt >= 0.0):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return pan, tilt


class GazeController:
    """PD law ``omega = Kp eps + Kd d(eps)/dt (+ feed-forward)`` for (pan, tilt).

    ``kp`` in 1/s (rad/s commanded per rad of error), ``kd`` dimensionless
    (rad/s per rad/s of error rate); each a float for both axes or a
    ``(pan, tilt)`` pair.

    ``d(eps)/dt`` is the finite difference between successive calls,
    ``(eps_k - eps_{k-1}) / (t_k - t_{k-1})`` with ``t`` the times passed in
    (use the frames' exposure times).  On the first call after construction
    or :meth:`reset` it is 0.  When ``t_k <= t_{k-1}`` (a repeated frame, or
    the clock stepped back) the previous derivative is held, and the new
    sample replaces the stored one so that a clock step back does not freeze
    the derivative.  ``derivative_tau`` (s, default 0 = none) adds a
    first-order low-pass ``d += (raw - d) dt / (tau + dt)`` on the
    derivative: centroids are quantised and a raw difference at 1 kHz is
    noisy.

    Feed-forward (``feed_forward=True``): the target's angular velocity as
    seen from the head is estimated as ``head_velocity + d(eps)/dt`` (the
    head's measured rates plus how fast the target moves in the image) and
    added to the command, so a target moving at constant rate is followed
    without a steady-state error.  Off by default: its estimate contains the
    (noisy) derivative with unit gain.

    Robustness: a non-finite error or time (or head velocity, when
    feed-forward is on) returns ``(0.0, 0.0)`` and leaves the state
    untouched; a finite input never yields NaN (an overflowing derivative
    is held, an overflowing command returns ``(0.0, 0.0)``).
    """

    def __init__(
        self,
        kp: float | tuple[float, float],
        kd: float | tuple[float, float],
        feed_forward: bool = False,
        *,
        derivative_tau: float = 0.0,
    ) -> None:
        self.kp = _pair(kp, "kp")
        self.kd = _pair(kd, "kd")
        self.feed_forward = bool(feed_forward)
        if not (math.isfinite(derivative_tau) and derivative_tau >= 0.0):
            raise ValueError(f"derivative_tau must be finite and >= 0, got {derivative_tau!r}")
        self.derivative_tau = float(derivative_tau)
        self.reset()

    def reset(self) -> None:
        """Forget the previous sample and derivative (call when the target is lost)."""
        self._last: tuple[float, float, float] | None = None  # (time, eps_pan, eps_tilt)
        self._rate = (0.0, 0.0)  # current d(eps)/dt estimate, rad/s

    @property
    def error_rate(self) -> tuple[float, float]:
        """The current ``d(eps)/dt`` estimate (pan, tilt), rad/s."""
        return self._rate

    def update(
        self,
        error: tuple[float, float],
        time: float,
        head_velocity: tuple[float, float] = (0.0, 0.0),
    ) -> tuple[float, float]:
        """Commanded angular velocities (pan, tilt), rad/s, for ``error`` (rad) at ``time`` (s).

        ``head_velocity`` (rad/s, measured) is used only with feed-forward.
        """
        ep, et = error
        if not (math.isfinite(ep) and math.isfinite(et) and math.isfinite(time)):
            return 0.0, 0.0
        if self.feed_forward:
            hp, ht = head_velocity
            if not (math.isfinite(hp) and math.isfinite(ht)):
                return 0.0, 0.0
        rp, rt = self._rate
        last = self._last
        if last is not None:
            dt = time - last[0]
            if dt > 0.0:
                raw_p = (ep - last[1]) / dt
                raw_t = (et - last[2]) / dt
                if math.isfinite(raw_p) and math.isfinite(raw_t):
                    if self.derivative_tau > 0.0:
                        alpha = dt / (self.derivative_tau + dt)
                        rp += alpha * (raw_p - rp)
                        rt += alpha * (raw_t - rt)
                    else:
                        rp, rt = raw_p, raw_t
            # dt <= 0 or an overflowing difference: hold the previous rate.
        self._last = (time, ep, et)
        self._rate = (rp, rt)
        kp_p, kp_t = self.kp
        kd_p, kd_t = self.kd
        wp = kp_p * ep + kd_p * rp
        wt = kp_t * et + kd_t * rt
        if self.feed_forward:
            wp += hp + rp
            wt += ht + rt
        if not (math.isfinite(wp) and math.isfinite(wt)):
            return 0.0, 0.0
        return wp, wt
