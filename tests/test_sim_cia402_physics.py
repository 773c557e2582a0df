"""The simulated drive's pure parts: axis physics, demand generation, following-error monitor."""

from __future__ import annotations

import itertools
import math

import pytest

from sim_backends.cia402.motion import DemandGenerator, DemandLimits, Segment, compiled_segment_at, segment_at
from sim_backends.cia402.physics import (
    NEGATIVE_LIMIT_BIT,
    POSITIVE_LIMIT_BIT,
    Axis,
    FollowingErrorMonitor,
    _switch_bits,
    switch_bits,
)
from sim_backends.settings import AxisPhysics

PHYSICS = AxisPhysics()
DT = 1.0 / PHYSICS.control_rate_hz


def _run(axis: Axis, demand: float, seconds: float, *, velocity: float = 0.0, powered: bool = True) -> list:
    """Hold ``demand`` for ``seconds``; return (position, velocity, torque) after each step."""
    states = []
    for _ in range(round(seconds / DT)):
        axis.step(demand, velocity, DT, powered=powered)
        states.append((axis.position_rad, axis.velocity_rad_s, axis.torque_nm))
    return states


@pytest.mark.parametrize(
    "changes",
    [
        {"inertia_kg_m2": 0.0},
        {"counts_per_rev": 0},
        {"viscous_friction_nm_s": -1.0},
        {"coulomb_friction_nm": 0.3, "torque_limit_nm": 0.25},
        {"initial_position_rad": 4.0},
    ],
)
def test_axis_physics_rejects_impossible_parameters(changes: dict) -> None:
    with pytest.raises(ValueError):
        AxisPhysics(**changes)


def test_default_axis_can_do_what_a_camera_head_asks() -> None:
    # a 1 kHz CSP trajectory of a few rad/s and ~100 rad/s^2 needs a big margin of acceleration
    assert PHYSICS.max_acceleration_rad_s2 > 1000.0
    assert PHYSICS.counts_per_rad == pytest.approx(131072 / (2 * math.pi))


def test_step_response_settles_without_much_overshoot() -> None:
    axis = Axis(PHYSICS)
    step = 0.01  # rad, about 209 counts
    states = _run(axis, step, 0.1)
    positions = [p for p, _, _ in states]
    assert max(positions) < step * 1.15
    final_error_counts = (step - positions[-1]) * PHYSICS.counts_per_rad
    assert abs(final_error_counts) < 2.0
    assert abs(states[-1][1]) < PHYSICS.standstill_velocity_rad_s


def test_friction_stops_a_coasting_axis_and_holds_it() -> None:
    axis = Axis(PHYSICS)
    v0 = 3.0
    for _ in range(200):  # bring the axis to speed under control
        axis.step(axis.position_rad + v0 * DT, v0, DT, powered=True)
    assert axis.velocity_rad_s == pytest.approx(v0, rel=0.05)
    start = axis.velocity_rad_s
    states = _run(axis, 0.0, 0.5, powered=False)
    stopped_at = next(i for i, (_, v, _) in enumerate(states) if v == 0.0)
    # Coulomb friction alone would stop it in J v / tau_c; viscous friction only shortens that
    assert stopped_at * DT <= PHYSICS.inertia_kg_m2 * start / PHYSICS.coulomb_friction_nm
    velocities = [v for _, v, _ in states[stopped_at:]]
    assert velocities == [0.0] * len(velocities)
    assert all(t == 0.0 for _, _, t in states)


def test_torque_limit_caps_the_acceleration() -> None:
    axis = Axis(PHYSICS)
    states = _run(axis, 2.0, 0.01)  # far away: the loops ask for far more than the limit
    torques = [abs(t) for _, _, t in states]
    assert max(torques) == PHYSICS.torque_limit_nm
    assert axis.torque_saturated
    velocities = [0.0] + [v for _, v, _ in states]
    accelerations = [(b - a) / DT for a, b in itertools.pairwise(velocities)]
    assert max(accelerations) <= PHYSICS.max_acceleration_rad_s2 * (1 + 1e-9)
    assert max(accelerations) > 0.9 * PHYSICS.max_acceleration_rad_s2


def test_encoder_quantises_the_position() -> None:
    geared = AxisPhysics(counts_per_rev=4096, gear_ratio=10.0)
    axis = Axis(geared)
    _run(axis, 0.3, 0.2)
    counts_per_rad = 4096 * 10.0 / (2 * math.pi)
    assert axis.position_counts == math.floor(axis.position_rad * counts_per_rad)
    # the loops only see the counts: the axis rests within a count or two of the demand
    assert abs(axis.position_rad - 0.3) * counts_per_rad < 2.0


def test_limit_switches_are_hardware_positions() -> None:
    axis = Axis(AxisPhysics(negative_limit_rad=-0.02, positive_limit_rad=0.02))
    assert axis.limit_switches == 0
    _run(axis, 0.03, 0.2)
    assert axis.limit_switches == POSITIVE_LIMIT_BIT
    _run(axis, -0.03, 0.2)
    assert axis.limit_switches == NEGATIVE_LIMIT_BIT


def test_the_python_and_compiled_forms_of_a_rule_agree_exactly() -> None:
    # Python callers (the drive's status, Segment.at) and the servo kernel run the same source:
    # the results must be the same floats, or a SYNC's demand would drift from its servo loop's.
    values = (-1.5, -0.02, -1e-300, 0.0, 0.02, 0.3, 1.5, math.inf)
    for position, low, high in itertools.product(values, repeat=3):
        assert switch_bits(position, low, high) == _switch_bits(position, low, high)
    for args in itertools.product(
        (0.1, -0.7), (2.0, -3.3), (0.0, -25.0), (0.013, math.inf), (0.0, 0.0007, 0.05)
    ):
        assert segment_at(*args) == compiled_segment_at(*args)


def test_same_inputs_give_bit_identical_outputs() -> None:
    def trajectory() -> list[tuple[float, ...]]:
        axis = Axis(PHYSICS)
        out = []
        for k in range(2000):
            t = k * DT
            demand = 0.5 * math.sin(7.0 * t)
            axis.step(demand, 3.5 * math.cos(7.0 * t), DT, powered=k < 1500)
            a = axis
            out.append((a.position_rad, a.velocity_rad_s, a.torque_nm, a.position_counts))
            out.append((a.velocity_counts_s,))
        return out

    first, second = trajectory(), trajectory()
    assert first == second  # floats compared exactly


def test_following_error_monitor_needs_longer_than_the_timeout() -> None:
    monitor = FollowingErrorMonitor()
    window, timeout = 100, 0.002
    assert not monitor.update(100.0, 0.001, window, timeout)  # on the window is inside
    assert not monitor.update(-101.0, 0.001, window, timeout)
    assert not monitor.update(101.0, 0.001, window, timeout)  # 2 ms outside: not longer yet
    assert monitor.update(101.0, 0.001, window, timeout)
    monitor.reset()
    assert not monitor.update(101.0, 0.001, window, timeout)
    assert not monitor.update(0.0, 0.001, window, timeout)  # back inside: the clock restarts
    assert not monitor.update(101.0, 0.002, window, timeout)
    assert not monitor.update(1e9, 1.0, FollowingErrorMonitor.OFF, timeout)


def test_follow_interpolates_linearly_to_the_target() -> None:
    demand = DemandGenerator(1.0)
    segment, limited = demand.follow(1.002, 0.001, DemandLimits())
    assert not limited
    assert segment.at(0.0) == (1.0, pytest.approx(2.0))
    assert segment.at(0.0005)[0] == pytest.approx(1.001)
    assert demand.position_rad == pytest.approx(1.002)
    assert demand.velocity_rad_s == pytest.approx(2.0)


def test_follow_applies_the_drive_limits() -> None:
    demand = DemandGenerator(0.0)
    _, limited = demand.follow(5.0, 0.001, DemandLimits(max_position_rad=0.001))
    assert limited and demand.position_rad == pytest.approx(0.001)

    demand = DemandGenerator(0.0)
    _, limited = demand.follow(1.0, 0.001, DemandLimits(max_velocity_rad_s=2.0))
    assert limited and demand.velocity_rad_s == 2.0

    demand = DemandGenerator(0.0)
    limits = DemandLimits(max_acceleration_rad_s2=100.0, max_deceleration_rad_s2=50.0)
    _, limited = demand.follow(1.0, 0.001, limits)
    assert limited and demand.velocity_rad_s == pytest.approx(0.1)  # 100 rad/s^2 for 1 ms
    _, limited = demand.follow(demand.position_rad, 0.001, limits)
    assert limited and demand.velocity_rad_s == pytest.approx(0.05)  # slowing down: 50 rad/s^2


def test_stop_ramps_to_rest_and_holds() -> None:
    demand = DemandGenerator(0.0)
    demand.place(0.0, 2.0)
    segment = demand.stop(100.0, 0.05)
    assert segment.stop_s == pytest.approx(0.02)
    assert demand.at_rest
    assert demand.position_rad == pytest.approx(2.0**2 / (2 * 100.0))  # v^2 / 2a
    assert segment.at(0.01) == (pytest.approx(0.015), pytest.approx(1.0))
    assert demand.stop(100.0, 0.001) == Segment(demand.position_rad, 0.0, 0.0, 0.0)
