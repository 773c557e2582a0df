"""The setpoint limiter keeps every axis within position, velocity and acceleration limits."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.types import AxisLimits
from runtime.safety import SetpointLimiter

LIMITS = AxisLimits(-0.5, 0.5, 6.0, 300.0)
DT = 1e-3
requests = st.one_of(
    st.floats(-10.0, 10.0),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300]),
)


@settings(max_examples=300, deadline=None)
@given(st.floats(-0.4, 0.4), st.lists(requests, min_size=1, max_size=400))
def test_any_request_sequence_stays_within_every_limit(start: float, sequence: list[float]) -> None:
    limiter = SetpointLimiter(LIMITS, DT, start)
    position, velocity = limiter.position, 0.0
    for request in sequence:
        out = limiter.limit(request)
        assert math.isfinite(out)
        assert LIMITS.min_position <= out <= LIMITS.max_position
        new_velocity = (out - position) / DT
        assert abs(new_velocity) <= LIMITS.max_velocity * (1 + 1e-9)
        assert abs(new_velocity - velocity) <= LIMITS.max_acceleration * DT * (1 + 1e-6) + 1e-9
        position, velocity = out, new_velocity


def test_non_finite_request_holds_last_setpoint_and_is_counted() -> None:
    limiter = SetpointLimiter(LIMITS, DT, 0.1)
    assert limiter.limit(math.nan) == 0.1
    assert limiter.limit(math.inf) == 0.1
    assert limiter.counters()["rejected_non_finite"] == 2


def test_non_finite_request_on_a_moving_axis_brakes_to_rest() -> None:
    limiter = SetpointLimiter(LIMITS, DT, 0.0)
    for i in range(1, 20):
        limiter.limit(i * 0.003)  # 3 rad/s ramp, reached within the acceleration limit
    moving = limiter.velocity
    assert moving > 2.0
    for _ in range(100):
        limiter.limit(math.nan)
    assert limiter.velocity == 0.0
    assert limiter.counters()["rejected_non_finite"] == 100


def test_reachable_request_passes_unchanged() -> None:
    limiter = SetpointLimiter(LIMITS, DT, 0.0)
    assert limiter.limit(0.0001) == 0.0001  # 0.1 rad/s, 100 rad/s^2: inside every limit
    assert sum(limiter.counters().values()) == 0


def test_axis_brakes_before_the_position_limit() -> None:
    limiter = SetpointLimiter(LIMITS, DT, 0.0)
    for _ in range(2000):
        limiter.limit(10.0)  # far beyond the limit, every cycle
    assert limiter.position <= LIMITS.max_position
    assert limiter.position > LIMITS.max_position - 1e-3  # it does get there
    assert limiter.counters()["clamped_velocity"] > 0


def test_initial_position_outside_limits_is_clamped() -> None:
    assert SetpointLimiter(LIMITS, DT, 2.0).position == LIMITS.max_position
