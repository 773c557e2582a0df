"""The simulated CSP servo axis: step response, limits, interpolation, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.types import AxisLimits
from sim_backends.head_model import SimAxis, _expm

WIDE = AxisLimits(-10.0, 10.0, 1e6, 1e9)
PERIOD = 1e-3


def make_axis(limits: AxisLimits = WIDE, damping: float = 0.9, substeps: int = 4, **kwargs) -> SimAxis:
    return SimAxis(limits, natural_freq_hz=40.0, damping=damping, period=PERIOD, substeps=substeps, **kwargs)


def step_response(damping: float, step: float = 0.1, cycles: int = 300, substeps: int = 4) -> list[float]:
    axis = make_axis(damping=damping, substeps=substeps)
    axis.set_target(0.0, step)
    positions = []
    for k in range(1, cycles + 1):
        axis.advance_to(k * PERIOD)
        positions.append(axis.state_at(k * PERIOD).position)
    return positions


@pytest.mark.parametrize("substeps", [1, 4])  # 1 is the mock rig's default
@pytest.mark.parametrize("damping", [0.3, 0.5, 0.9])
def test_step_overshoot_matches_damping_and_settles(damping, substeps):
    step = 0.1
    positions = step_response(damping, step, substeps=substeps)
    overshoot = (max(positions) - step) / step
    theory = math.exp(-damping * math.pi / math.sqrt(1.0 - damping**2))
    assert overshoot == pytest.approx(theory, abs=0.02)
    assert abs(positions[-1] - step) < 1e-4 * step  # settled after 0.3 s (time constant 4-13 ms)


@pytest.mark.parametrize("substeps", [1, 4])
def test_step_rise_time_follows_natural_frequency(substeps):
    zeta, wn = 0.9, 2 * math.pi * 40.0
    wd = wn * math.sqrt(1 - zeta**2)

    def exact(t: float) -> float:  # continuous unit-step response of the second-order loop
        return 1 - math.exp(-zeta * wn * t) * (
            math.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * math.sin(wd * t)
        )

    t_exact = next(k * 1e-6 for k in range(100_000) if exact(k * 1e-6) >= 0.5)  # ~6.3 ms
    positions = step_response(zeta, substeps=substeps)
    t_half = next(k for k, x in enumerate(positions, start=1) if x >= 0.05) * PERIOD
    # The CSP ramp delays the reference by half a period on average; samples are 1 period apart.
    assert abs(t_half - (t_exact + 0.5 * PERIOD)) <= PERIOD


@settings(max_examples=40, deadline=None)
@given(
    setpoints=st.lists(st.floats(-2.0, 2.0), min_size=1, max_size=30),
    hold=st.integers(1, 20),
    max_velocity=st.floats(0.5, 20.0),
    max_acceleration=st.floats(50.0, 5000.0),
)
def test_limits_are_never_exceeded(setpoints, hold, max_velocity, max_acceleration):
    limits = AxisLimits(-1.0, 1.2, max_velocity, max_acceleration)
    axis = make_axis(limits, damping=0.3)
    h = axis.step
    previous_v = 0.0
    k = 0
    for target in setpoints:
        assert limits.min_position <= axis.set_target(k * PERIOD, target) <= limits.max_position
        for _ in range(hold):
            k += 1
            axis.advance_to(k * PERIOD)
            for j in range(4, 0, -1):
                state = axis.state_at(k * PERIOD - (j - 1) * h)
                assert limits.min_position <= state.position <= limits.max_position
                assert abs(state.velocity) <= max_velocity + 1e-12
                at_stop = state.position in (limits.min_position, limits.max_position)
                if not at_stop:  # an end stop halts the axis outright
                    assert abs(state.velocity - previous_v) <= max_acceleration * h * (1 + 1e-9) + 1e-12
                previous_v = state.velocity


def test_csp_interpolates_the_setpoint_over_one_period():
    """With huge bandwidth the axis follows the reference: a ramp over the period after the write."""
    axis = SimAxis(WIDE, natural_freq_hz=20000.0, damping=1.0, period=PERIOD, substeps=400)
    axis.advance_to(0.010)
    axis.set_target(0.010, 1.0)
    axis.advance_to(0.0105)
    assert axis.state_at(0.0105).position == pytest.approx(0.5, abs=0.02)
    axis.advance_to(0.012)
    assert axis.state_at(0.012).position == pytest.approx(1.0, abs=0.01)


def test_state_between_samples_is_interpolated_and_before_start_is_at_rest():
    axis = make_axis(initial_position=0.3)
    assert axis.state_at(-1.0) == (0.3, 0.0)
    axis.set_target(0.0, 0.5)
    axis.advance_to(0.01)
    a, b = axis.state_at(0.0050), axis.state_at(0.00525)
    mid = axis.state_at(0.005125)
    assert mid.position == pytest.approx(0.5 * (a.position + b.position), rel=1e-12)
    assert mid.velocity == pytest.approx(0.5 * (a.velocity + b.velocity), rel=1e-12)


def test_state_beyond_one_substep_needs_advance_and_old_history_is_gone():
    axis = make_axis(history_s=0.01)
    axis.set_target(0.0, 0.1)
    axis.advance_to(0.001)
    axis.state_at(0.0011)  # within one substep: computed on the fly
    with pytest.raises(ValueError, match="advance"):
        axis.state_at(0.002)
    axis.advance_to(0.1)
    with pytest.raises(ValueError, match="history"):
        axis.state_at(0.05)
    with pytest.raises(ValueError, match="older"):
        axis.set_target(0.05, 0.0)


def test_advance_is_deterministic_and_independent_of_call_granularity():
    coarse, fine = make_axis(), make_axis()
    for ax in (coarse, fine):
        ax.set_target(0.0, 0.2)
    coarse.advance_to(0.05)
    for k in range(1, 201):
        fine.advance_to(k * 0.00025)
    assert coarse.state_at(0.05) == fine.state_at(0.05)  # bit-identical
    assert coarse.time == pytest.approx(0.05)


def test_setpoint_is_clamped_to_position_limits():
    axis = make_axis(AxisLimits(-0.5, 0.5, 100.0, 1e5))
    assert axis.set_target(0.0, 2.0) == 0.5
    axis.advance_to(0.5)
    assert axis.state_at(0.5).position == pytest.approx(0.5, abs=1e-6)


def test_unsaturated_axis_is_exact_whatever_the_step() -> None:
    """One step per period and ten give the same samples: the linear loop is integrated exactly."""
    coarse, fine = make_axis(substeps=1), make_axis(substeps=10)
    targets = [0.01 * math.sin(0.05 * k) for k in range(200)]  # gentle: no limit is reached
    for k, target in enumerate(targets):
        t = k * PERIOD
        for axis in (coarse, fine):
            axis.advance_to(t)
            axis.set_target(t, target)
        a, b = coarse.state_at(t), fine.state_at(t)
        assert a.position == pytest.approx(b.position, abs=1e-12)
        assert a.velocity == pytest.approx(b.velocity, abs=1e-9)


def test_matrix_exponential_matches_eigendecomposition() -> None:
    rng = np.random.default_rng(4)
    for _ in range(5):
        a = rng.normal(size=(4, 4)) * 3.0
        w, v = np.linalg.eig(a)
        expected = (v @ np.diag(np.exp(w)) @ np.linalg.inv(v)).real
        np.testing.assert_allclose(_expm(a), expected, rtol=1e-10, atol=1e-10)
