"""The scene: analytic, seeded, bounded trajectories; the truth it reports."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from drivers.errors import ConfigurationError
from drivers.geometry import camera_pose, look_at_angles, rotation_zyx
from runtime.config import ViewSettings, mock_rig
from sim_backends.render import FrameRenderer, sphere_shape
from sim_backends.scene import OCCLUSION_OBSTACLE, Scene
from sim_backends.settings import (
    SCENARIO_NAMES,
    MotionSettings,
    ObstacleSettings,
    SimSettings,
    TargetSettings,
)

TIMES = np.linspace(0.0, 7.3, 1500)


def scene(scenario: str, seed: int = 0, **kwargs) -> Scene:
    return Scene(SimSettings(scenario=scenario, **kwargs), seed)


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_trajectory_is_a_pure_function_of_time_and_bounded(scenario):
    a, b = scene(scenario, seed=7), scene(scenario, seed=7)
    amplitude = np.array(MotionSettings().amplitude_m)
    centre = np.array(TargetSettings().centre_m)
    # query b in a scrambled order: no hidden state
    order = np.random.default_rng(0).permutation(len(TIMES))
    from_b = {i: b.target_centre(TIMES[i]) for i in order}
    for i, t in enumerate(TIMES):
        ca = a.target_centre(t)
        assert np.array_equal(ca, from_b[i])
        assert (np.abs(ca - centre) <= amplitude + 1e-12).all()


@pytest.mark.parametrize("scenario", [s for s in SCENARIO_NAMES if s not in ("static", "occlusion")])
def test_moving_scenarios_move_smoothly(scenario):
    s = scene(scenario)
    path = np.array([s.target_centre(t) for t in TIMES])
    assert np.ptp(path, axis=0).max() > 0.02
    step = np.linalg.norm(np.diff(path, axis=0), axis=1).max()
    dt = TIMES[1] - TIMES[0]
    assert step / dt < 2.0  # m/s: a plausible hand-held target speed


def test_static_and_linear_shapes():
    assert all(np.array_equal(scene("static").target_centre(t), (0.0, 0.0, 0.8)) for t in TIMES)
    lin = scene("linear", motion=MotionSettings(amplitude_m=(0.1, 0.0, 0.0), frequency_hz=1.0))
    xs = [lin.target_centre(t)[0] for t in (0.0, 0.125, 0.25, 0.5, 0.75, 1.0)]
    assert xs == pytest.approx([0.0, 0.05, 0.1, 0.0, -0.1, 0.0], abs=1e-12)  # a triangle wave


def test_random_walk_depends_on_the_seed():
    a, b = scene("random_walk", seed=1), scene("random_walk", seed=2)
    assert not np.allclose(a.target_centre(1.0), b.target_centre(1.0))


def test_unknown_scenario_raises_listing_valid_ones():
    with pytest.raises(ConfigurationError, match="random_walk"):
        Scene(SimSettings(scenario="spiral"), 0)


def test_truth_axis_and_shape():
    s = scene("static")
    truth = s.target_truth(0.3)
    expected_axis = rotation_zyx(0.0, math.radians(20.0), math.radians(30.0))[:, 0]
    assert truth.axis == pytest.approx(tuple(expected_axis))
    assert truth.semi_axes == (0.10, 0.05)
    centre, q = s.target_shape(0.3)
    tip = centre + 0.10 * np.asarray(truth.axis)
    assert float((tip - centre) @ q @ (tip - centre)) == pytest.approx(1.0)


def test_axis_rotates_slowly_when_asked():
    s = scene(
        "static", target=TargetSettings(axis_rotation_rate_deg_s=10.0, axis_rotation_about=(0.0, 1.0, 0.0))
    )
    a0, a1 = np.array(s.target_truth(0.0).axis), np.array(s.target_truth(1.0).axis)
    # rotation about y keeps the y component and turns the xz part by 10 degrees
    assert a1[1] == pytest.approx(a0[1])
    xz0, xz1 = a0[[0, 2]], a1[[0, 2]]
    cross = xz0[0] * xz1[1] - xz0[1] * xz1[0]
    angle = math.degrees(math.atan2(abs(float(cross)), float(xz0 @ xz1)))
    assert angle == pytest.approx(10.0, abs=1e-6)


def test_obstacle_is_optional_and_sweeps():
    assert scene("static").obstacle_at(1.0) is None
    s = scene("static", obstacle=ObstacleSettings(enabled=True))
    start, radius = s.obstacle_at(0.0)
    middle, _ = s.obstacle_at(1.0)  # a quarter period at 0.25 Hz
    assert radius == 0.03
    assert start == pytest.approx((-0.15, 0.0, 0.6))
    assert middle == pytest.approx((0.0, 0.0, 0.6))


def test_occlusion_scenario_has_a_static_target_and_its_preset_obstacle():
    s = scene("occlusion")
    assert all(np.array_equal(s.target_centre(t), (0.0, 0.0, 0.8)) for t in TIMES)
    start, radius = s.obstacle_at(0.0)
    crossing, _ = s.obstacle_at(1.0)  # a quarter period: the middle of the sweep
    assert radius == OCCLUSION_OBSTACLE.radius_m
    assert start == pytest.approx(np.subtract(OCCLUSION_OBSTACLE.centre_m, OCCLUSION_OBSTACLE.amplitude_m))
    assert crossing == pytest.approx(OCCLUSION_OBSTACLE.centre_m)
    # an enabled [sim.obstacle] replaces the preset
    own = scene("occlusion", obstacle=ObstacleSettings(enabled=True))
    assert own.obstacle_at(0.0)[1] == 0.03


def test_occlusion_obstacle_touches_the_target_in_one_view_while_the_other_sees_them_apart():
    """The reference paper's Fig. 7 in the mock rig: at t = 0.9 s the obstacle's pixels come within
    the board's self-window dilation of the target's in the left image (a 2D window merges them) and stay
    >= 10 px away in the right one; then the other way round; at t = 0 it is outside both."""
    rig = mock_rig()
    s = scene("occlusion")

    def gap_px(view: ViewSettings, t: float) -> float | None:
        mount = view.mount.mount()
        pose = camera_pose(mount, *look_at_angles(mount, s.target_centre(0.0)))
        renderer = FrameRenderer(view.camera.intrinsics(), 200, 20)
        target = renderer.render(pose, [s.target_shape(t)]) > 128
        centre, radius = s.obstacle_at(t)
        obstacle = renderer.render(pose, [(centre, sphere_shape(radius))]) > 128
        if not obstacle.any():
            return None
        distance = cv2.distanceTransform((~target).astype(np.uint8), cv2.DIST_C, 3)
        return float(distance[obstacle].min())

    left, right = rig.view
    dilation = SimSettings().board.dilation_px
    assert gap_px(left, 0.0) is None and gap_px(right, 0.0) is None
    assert gap_px(left, 0.9) <= dilation
    assert gap_px(right, 0.9) >= 10.0
    assert gap_px(right, 1.2) <= dilation  # then the other way round
    assert gap_px(left, 1.2) >= 10.0
