"""Next-view ranking by the predicted error-ellipsoid volume (runtime.tracking.next_view)."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from drivers.geometry import HeadMount, Pose, camera_pose, look_at_angles, rot_y
from runtime.config import mock_rig
from runtime.tracking.next_view import (
    TargetState,
    Viewpoint,
    grid_viewpoints,
    predict_view,
    rank_next_views,
    view_information,
)
from runtime.tracking.next_view_cli import add_next_view_parser, mock_estimate, run_next_view
from runtime.tracking.uncertainty import PixelNoise, ellipsoid_volume

RIG = mock_rig()
NOW = mock_estimate(RIG, seed=0)
INTRINSICS = [v.camera.intrinsics() for v in RIG.view]
NOISE = PixelNoise.from_flip_prob(RIG.sim.noise.pixel_flip_prob)
DILATION = RIG.sim.board.dilation_px


def looking_from(base: Pose, view: int = 0) -> Viewpoint:
    """A head standing at ``base`` (T_rig<-base), turned to look at the estimated target."""
    mount = HeadMount(base, Pose.identity())
    pan, tilt = look_at_angles(mount, NOW.state.position)
    return Viewpoint(view, pan, tilt, camera_pose(mount, pan, tilt))


def test_mock_estimate_is_near_the_truth_with_a_positive_definite_covariance() -> None:
    state = NOW.state
    sigma = np.sqrt(np.diag(state.covariance))
    assert np.all(np.linalg.eigvalsh(state.covariance) > 0.0)
    # Within the weak-perspective bias (~6 mm at this geometry) plus 3 sigma.
    assert np.linalg.norm(state.position - NOW.truth) < 0.01 + 3.0 * np.linalg.norm(sigma[:3])
    assert abs(state.axis @ state.tangents[:, 0]) < 1e-12 and abs(state.axis @ state.tangents[:, 1]) < 1e-12
    # a_s, b_s within the model's ~1 % bias plus 3 sigma (a_s leans on the ill-conditioned theta_y).
    for value, truth, s in zip(state.semi_axes, RIG.sim.target.semi_axes_m, sigma[5:], strict=True):
        assert abs(value - truth) < 0.01 * truth + 3.0 * s


def test_prediction_jacobian_matches_central_differences() -> None:
    state = NOW.state
    camera = NOW.viewpoints[1].camera
    pred = predict_view(state, camera, INTRINSICS[1], DILATION)
    assert pred is not None

    def perturbed(k: int, h: float) -> TargetState:
        position, axis, semi = state.position.copy(), state.axis.copy(), list(state.semi_axes)
        if k < 3:
            position[k] += h
        elif k < 5:
            axis = axis + h * state.tangents[:, k - 3]
            axis /= np.linalg.norm(axis)
        else:
            semi[k - 5] += h
        return state._replace(position=position, axis=axis, semi_axes=tuple(semi))

    for k, h in enumerate((1e-6, 1e-6, 1e-6, 1e-7, 1e-7, 1e-7, 1e-7)):
        z_up = predict_view(perturbed(k, h), camera, INTRINSICS[1], DILATION).z
        z_down = predict_view(perturbed(k, -h), camera, INTRINSICS[1], DILATION).z
        numeric = (z_up - z_down) / (2 * h)
        np.testing.assert_allclose(pred.jacobian[:, k], numeric, rtol=1e-5, atol=1e-9 * np.abs(numeric).max())


def test_prediction_reproduces_the_current_views() -> None:
    """From where the heads are, the predicted centroid is the target's direction (on the optical axis)."""
    for vp, intr in zip(NOW.viewpoints, INTRINSICS, strict=True):
        pred = predict_view(NOW.state, vp.camera, intr, DILATION)
        assert pred is not None
        assert abs(pred.z[0]) < 5e-3 and abs(pred.z[1]) < 5e-3  # looked at the true centre


def test_a_view_from_the_side_beats_one_beside_the_rig() -> None:
    """The two cameras are 10 cm apart at 0.8 m: depth is the weak direction.  A camera at
    the side, looking across, measures depth as a lateral position; one next to the rig
    adds a third nearly parallel ray."""
    side = looking_from(Pose(rot_y(-math.pi / 2), np.array([0.8, 0.0, 0.8])))
    beside = looking_from(Pose.identity()._replace(translation=np.array([0.15, 0.0, 0.0])))
    ranked = rank_next_views(NOW.state, [(beside,), (side,)], INTRINSICS, NOISE, DILATION)
    assert [c.viewpoints[0] for c in ranked] == [side, beside]
    assert ranked[1].volume / ranked[0].volume > 3.0
    # Depth is what improved: the side view's fused z variance is far below the other's.
    assert ranked[0].position_covariance[2, 2] < 0.2 * ranked[1].position_covariance[2, 2]


def test_volumes_are_positive_and_below_the_prior() -> None:
    grid = grid_viewpoints(
        0, RIG.view[0].mount.mount(), (NOW.viewpoints[0].pan, NOW.viewpoints[0].tilt), 0.1, 0.05
    )
    ranked = rank_next_views(NOW.state, [(vp, NOW.viewpoints[1]) for vp in grid], INTRINSICS, NOISE, DILATION)
    assert len(ranked) == len(grid) == 25
    prior = ellipsoid_volume(NOW.state.covariance[:3, :3])
    volumes = [c.volume for c in ranked]
    assert all(0.0 < v < prior for v in volumes)
    assert volumes == sorted(volumes)
    for cand in ranked:
        assert cand.volume == pytest.approx(ellipsoid_volume(cand.position_covariance), rel=1e-9)


def test_ranking_is_deterministic_and_ties_keep_their_order() -> None:
    grid = grid_viewpoints(
        1, RIG.view[1].mount.mount(), (NOW.viewpoints[1].pan, NOW.viewpoints[1].tilt), 0.1, 0.05
    )
    candidates = [(NOW.viewpoints[0], vp) for vp in grid]
    candidates += [(vp, NOW.viewpoints[1]) for vp in reversed(grid)]
    first = rank_next_views(NOW.state, candidates, INTRINSICS, NOISE, DILATION)
    second = rank_next_views(NOW.state, candidates, INTRINSICS, NOISE, DILATION)
    assert [c.viewpoints for c in first] == [c.viewpoints for c in second]
    twins = rank_next_views(NOW.state, [candidates[3], candidates[3]], INTRINSICS, NOISE, DILATION)
    assert twins[0].volume == twins[1].volume


def test_views_that_lose_the_target_are_left_out() -> None:
    vp = NOW.viewpoints[0]
    mount = RIG.view[0].mount.mount()
    away = Viewpoint(0, vp.pan + 0.5, vp.tilt, camera_pose(mount, vp.pan + 0.5, vp.tilt))  # 29 deg off
    behind = Viewpoint(0, vp.pan + math.pi, vp.tilt, camera_pose(mount, vp.pan + math.pi, vp.tilt))
    assert view_information(NOW.state, away.camera, INTRINSICS[0], NOISE, DILATION) is None
    assert view_information(NOW.state, behind.camera, INTRINSICS[0], NOISE, DILATION) is None
    ranked = rank_next_views(NOW.state, [(away,), (vp,), (behind, vp)], INTRINSICS, NOISE, DILATION)
    assert [c.viewpoints for c in ranked] == [(vp,)]


def test_grid_respects_limits_and_rejects_a_bad_step() -> None:
    mount = RIG.view[0].mount.mount()
    grid = grid_viewpoints(0, mount, (0.0, 0.0), 0.2, 0.1, ((-0.1, 0.5), (-0.5, 0.5)))
    assert sorted({round(vp.pan, 9) for vp in grid}) == [-0.1, 0.0, 0.1, 0.2]
    assert len(grid) == 4 * 5
    with pytest.raises(ValueError, match="step"):
        grid_viewpoints(0, mount, (0.0, 0.0), 0.2, 0.0)


def test_cli_prints_the_ranking(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    add_next_view_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["next-view", "--mock", "--seed", "2", "--grid-deg", "2", "--span-deg", "4"])
    assert run_next_view(args) == 0
    out = capsys.readouterr().out
    assert "candidates seeing the target: 626 of 626" in out  # 25 x 25 pairs and staying put
    assert "volume ratio worst / best:" in out
    assert "staying put: rank" in out
    with pytest.raises(SystemExit):
        parser.parse_args(["next-view", "--grid-deg", "2"])  # --mock is required
