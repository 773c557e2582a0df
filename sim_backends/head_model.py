"""A simulated servo axis in cyclic synchronous position (CSP) mode.

Reference.  A setpoint received at time ``t_w`` is interpolated linearly
from the reference value at ``t_w`` to the new setpoint over
``[t_w, t_w + period]`` and held afterwards (what a CSP drive does between
sync events).  Setpoints are clamped to the position limits.

Dynamics.  ``theta'' = wn^2 (theta_ref - theta) - 2 zeta wn theta'``, with the
acceleration limited to ``+-max_acceleration``, the velocity to
``+-max_velocity`` and the position to ``[min_position, max_position]`` (at
an end stop the velocity into the stop is zeroed).  Each step of length
``h = period / substeps`` on the grid ``start_time + n h`` is integrated
exactly for the linear loop: the reference is linear over the step (the CSP
ramp), so ``[theta, theta', ref, ref']`` obeys ``z' = M z`` and one step is
``z(h) = expm(M h) z(0)``, the matrix exponential computed once.  The limits
then act on the step's result: its mean acceleration ``(v1 - v0) / h`` is
clamped (and the position re-integrated with the clamped velocity), then the
velocity, then the position.  So an unsaturated axis is exact whatever ``h``
(one step per period is the mock rig's default), and a saturated one is
accurate to first order in ``h``.  The ramp is exactly linear over a step
when setpoints arrive on the grid, as they do in the loop.

States between grid samples are interpolated linearly (a frame's exposure
lies between cycle boundaries).  The grid advances only over whole substeps
that end at or before the requested time, so a setpoint written at ``t`` never
acts on the past.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

from drivers.types import AxisLimits, AxisState

# Times within this of a grid point count as on it (cycle times are sums of
# floating-point periods and must not lose a substep to rounding).
_GRID_EPS = 1e-9


class SimAxis:
    """One position-controlled axis; angles in rad, times in s on the run's clock."""

    def __init__(
        self,
        limits: AxisLimits,
        *,
        natural_freq_hz: float,
        damping: float,
        period: float,
        substeps: int = 1,
        initial_position: float = 0.0,
        start_time: float = 0.0,
        history_s: float = 0.1,
    ) -> None:
        if period <= 0.0 or substeps < 1:
            raise ValueError(f"period must be > 0 and substeps >= 1, got {period}, {substeps}")
        self.limits = limits
        self.period = period
        self.step = period / substeps
        wn = 2.0 * math.pi * natural_freq_hz
        self._step_matrix = _step_matrix(wn, damping, self.step)
        x = self._clamp_position(initial_position)
        self.start_time = start_time
        # The reference schedule: ramp from _ref_from at _ref_time to _ref_to.
        self._ref_time = start_time
        self._ref_from = x
        self._ref_to = x
        # Grid samples (position, velocity), n = _first .. _first + len - 1 at start_time + n * step.
        maxlen = max(4, math.ceil(history_s / self.step) + 2)
        self._samples: deque[tuple[float, float]] = deque([(x, 0.0)], maxlen=maxlen)
        self._last = 0  # grid index of the newest sample
        # The step after the newest sample, once computed (state_at between the newest sample and
        # the next grid point needs it, and advance_to then stores the same step): None until
        # asked for, and again after every setpoint, which changes the step.
        self._ahead: tuple[float, float] | None = None

    @property
    def time(self) -> float:
        """Time of the newest integrated sample, s."""
        return self.start_time + self._last * self.step

    @property
    def setpoint(self) -> float:
        """The last setpoint received (after clamping), rad."""
        return self._ref_to

    def set_target(self, time: float, position: float) -> float:
        """Receive a CSP setpoint at ``time``; return it as clamped to the position limits."""
        if time < self.time - _GRID_EPS:
            raise ValueError(f"setpoint at t={time} s is older than the simulated axis time {self.time} s")
        target = self._clamp_position(position)
        self._ref_from = self._reference(time)
        self._ref_time = time
        self._ref_to = target
        self._ahead = None
        return target

    def advance_to(self, time: float) -> None:
        """Integrate over every whole substep that ends at or before ``time``."""
        n = math.floor((time - self.start_time) / self.step + _GRID_EPS)
        while self._last < n:
            self._samples.append(self._next())
            self._last += 1
            self._ahead = None

    def state_at(self, time: float) -> AxisState:
        """Position and velocity at ``time``, interpolated between grid samples.

        Before ``start_time`` the axis is at rest at its initial position.  Up to
        one substep beyond ``self.time`` the next step is computed from the setpoints
        received so far (not yet a grid sample: ``advance_to`` makes it one).  Raises
        ``ValueError`` for a time further ahead (call ``advance_to`` first) or older than
        the history.
        """
        s = (time - self.start_time) / self.step
        samples = self._samples
        last = self._last
        if s <= 0.0 and last + 1 == len(samples):  # the first sample is still kept
            x0, v0 = samples[0]
            return AxisState(x0, v0)
        n = math.floor(s + _GRID_EPS)
        frac = s - n
        if n >= last:
            if n > last:
                raise ValueError(f"t={time} s is beyond the simulated axis time {self.time} s: advance first")
            if frac > _GRID_EPS:
                x0, v0 = samples[-1]
                x1, v1 = self._next()
                return AxisState(x0 + frac * (x1 - x0), v0 + frac * (v1 - v0))
        back = last - n
        if back >= len(samples):
            raise ValueError(f"t={time} s is older than the axis history kept")
        i = len(samples) - 1 - back
        x0, v0 = samples[i]
        if frac <= _GRID_EPS or back == 0:
            return AxisState(x0, v0)
        x1, v1 = samples[i + 1]
        return AxisState(x0 + frac * (x1 - x0), v0 + frac * (v1 - v0))

    def _next(self) -> tuple[float, float]:
        """The sample one substep after the newest, from the setpoints received so far."""
        if self._ahead is None:
            x, v = self._samples[-1]
            self._ahead = self._substep(self._last, x, v)
        return self._ahead

    def _reference(self, time: float) -> float:
        ramp = (time - self._ref_time) / self.period
        if ramp >= 1.0:
            return self._ref_to
        if ramp <= 0.0:
            return self._ref_from
        return self._ref_from + ramp * (self._ref_to - self._ref_from)

    def _substep(self, n: int, x: float, v: float) -> tuple[float, float]:
        """One step from grid point ``n``; returns (position, velocity)."""
        # Plain floats and comparisons rather than numpy or min()/max(): this runs
        # for every axis every cycle, and each call would cost as much as the maths.
        h = self.step
        t0 = self.start_time + n * h
        r0 = self._reference(t0)
        slope = (self._reference(t0 + h) - r0) / h
        (p0, p1, p2, p3), (q0, q1, q2, q3) = self._step_matrix
        x1 = p0 * x + p1 * v + p2 * r0 + p3 * slope
        v1 = q0 * x + q1 * v + q2 * r0 + q3 * slope
        lim = self.limits
        dv_max = lim.max_acceleration * h
        if v1 - v > dv_max or v - v1 > dv_max:
            v1 = v + dv_max if v1 > v else v - dv_max
            x1 = x + 0.5 * (v + v1) * h
        if v1 > lim.max_velocity or v1 < -lim.max_velocity:
            v1 = lim.max_velocity if v1 > 0.0 else -lim.max_velocity
            x1 = x + 0.5 * (v + v1) * h
        if x1 > lim.max_position:
            x1 = lim.max_position
            if v1 > 0.0:
                v1 = 0.0
        elif x1 < lim.min_position:
            x1 = lim.min_position
            if v1 < 0.0:
                v1 = 0.0
        return x1, v1

    def _clamp_position(self, x: float) -> float:
        # Comparisons rather than min()/max() (this runs for every setpoint, see _substep),
        # ordered as min(max_position, max(min_position, x)) was: NaN gives min_position.
        lim = self.limits
        if x > lim.max_position:
            return lim.max_position
        if x > lim.min_position:
            return x
        return lim.min_position


def _step_matrix(wn: float, damping: float, h: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Rows (position, velocity) of ``expm(M h)`` for ``z = [theta, theta', ref, ref']``."""
    m = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-wn * wn, -2.0 * damping * wn, wn * wn, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 0.0, 0.0],
        ]
    )
    e = _expm(m * h)
    return tuple(e[0].tolist()), tuple(e[1].tolist())


def _expm(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Matrix exponential by scaling and squaring of a Taylor series (a small, well-scaled matrix).

    Scaled to norm <= 1/2, 20 terms leave a truncation error below 1e-25
    relative: exact to double precision for the 4 x 4 step matrices here.
    """
    norm = float(np.abs(a).sum(axis=1).max())
    squarings = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    scaled = a / 2.0**squarings
    term = np.eye(len(a))
    result = term.copy()
    for k in range(1, 21):
        term = term @ scaled / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result
