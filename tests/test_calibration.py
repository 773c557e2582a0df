"""Calibration end to end against the mock rig's ground truth: rendered views in, known rig out."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from drivers.geometry import Pose, camera_pose, look_at_angles, relative_pose
from runtime.calibration.board_pose import board_pose, reprojection_errors
from runtime.calibration.calibration_file import Calibration
from runtime.calibration.hand_eye import calibrate_hand_eye
from runtime.calibration.intrinsics import calibrate_intrinsics
from runtime.calibration.mock_views import (
    MOCK_BOARD,
    STEREO_FIXATION_M,
    hand_eye_views,
    intrinsics_views,
    pivot_views,
    stereo_views,
)
from runtime.calibration.pivot import calibrate_pivot
from runtime.calibration.stereo import calibrate_stereo
from runtime.calibration.targets import CharucoTarget
from runtime.config import CameraSettings, mock_rig

RIG = mock_rig()
LEFT, RIGHT = RIG.view
NO_DISTORTION = np.zeros(5)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(a @ b.T)[0])))


def _true_camera(view) -> Calibration:
    """The view's true intrinsics as a calibration (to isolate a later step from intrinsics error)."""
    return Calibration(
        kind="intrinsics",
        views=0,
        rms_reprojection_px=0.0,
        intrinsics=view.camera.intrinsics(),
        distortion=(0.0,) * 5,
    )


@pytest.fixture(scope="module")
def cameras() -> dict[str, Calibration]:
    """Each mock camera calibrated from 20 of its own rendered views (seed 0)."""
    out = {}
    for view in RIG.view:
        rendered = intrinsics_views(view, count=20, seed=0)
        out[view.name] = calibrate_intrinsics([MOCK_BOARD.detect(i) for i in rendered.images], (128, 128))
    return out


def test_rendered_corners_are_found_where_the_truth_projects_them() -> None:
    rendered = intrinsics_views(LEFT, count=8, seed=3)
    k = rendered.intrinsics.matrix()
    for image, pose in zip(rendered.images, rendered.board_poses, strict=True):
        assert image.shape == (128, 128) and image.dtype == np.uint8
        detection = MOCK_BOARD.detect(image)
        assert detection is not None
        # Sub-pixel and in the board frame's order: a flipped order would be off by tens of px.
        assert reprojection_errors(detection, pose, k, NO_DISTORTION).max() < 0.3


def test_mock_views_are_a_pure_function_of_the_seed() -> None:
    first = intrinsics_views(RIGHT, count=3, seed=7)
    again = intrinsics_views(RIGHT, count=3, seed=7)
    other = intrinsics_views(RIGHT, count=3, seed=8)
    assert all(np.array_equal(a, b) for a, b in zip(first.images, again.images, strict=True))
    assert not np.array_equal(first.images[0], other.images[0])


@pytest.mark.parametrize(("view", "seed"), [(LEFT, 0), (RIGHT, 0), (LEFT, 5), (RIGHT, 9)])
def test_intrinsics_recover_the_mock_camera(view, seed) -> None:
    rendered = intrinsics_views(view, count=20, seed=seed)
    cal = calibrate_intrinsics([MOCK_BOARD.detect(i) for i in rendered.images], (128, 128))
    truth, k = rendered.intrinsics, cal.intrinsics
    # Measured over 20 seeds x 2 views: |fx error| <= 0.8 %, |cx|, |cy| error <= 1.3 px, RMS 0.07 px.
    assert abs(k.fx - truth.fx) < 0.01 * truth.fx
    assert abs(k.fy - truth.fy) < 0.01 * truth.fy
    assert abs(k.cx - truth.cx) < 1.5
    assert abs(k.cy - truth.cy) < 1.5
    assert (k.width, k.height, k.skew) == (128, 128, 0.0)
    assert cal.rms_reprojection_px < 0.15
    assert cal.views >= 18
    # The reported 1-sigma is honest: the error lies within 4 of them.
    for name in ("fx", "fy", "cx", "cy"):
        assert abs(getattr(k, name) - getattr(truth, name)) < 4 * cal.intrinsics_sigma[name]
    assert np.allclose(cal.distortion[2:], 0.0)  # the default model fits no tangential terms, no k3


def test_stereo_recovers_the_relative_pose(cameras) -> None:
    rendered = stereo_views(RIG, count=15, seed=0)
    pairs = [(MOCK_BOARD.detect(a), MOCK_BOARD.detect(b)) for a, b in zip(*rendered.images, strict=True)]
    cal = calibrate_stereo(pairs, cameras["left"], cameras["right"], head_angles_rad=rendered.head_angles_rad)
    # The truth is the rig's own geometry: both heads fixating a point 25 cm ahead.
    fixation = np.array([0.0, 0.0, STEREO_FIXATION_M])
    poses = [camera_pose(v.mount.mount(), *look_at_angles(v.mount.mount(), fixation)) for v in RIG.view]
    truth = relative_pose(*poses)
    assert np.allclose(truth.translation, rendered.stereo.translation)
    # Measured over 5 seeds: rotation <= 0.34 deg, translation <= 2.6 mm (mostly depth: fx error).
    assert _angle_deg(cal.stereo.rotation, truth.rotation) < 0.5
    assert np.linalg.norm(cal.stereo.translation - truth.translation) < 0.004
    assert abs(np.linalg.norm(cal.stereo.translation) - 0.1) < 0.001  # the 10 cm baseline
    assert cal.rms_reprojection_px < 0.15 and cal.views == 15
    assert cal.head_angles_rad == rendered.head_angles_rad
    assert cal.intrinsics == cameras["left"].intrinsics and cal.intrinsics_2 == cameras["right"].intrinsics


def test_hand_eye_recovers_an_offset_camera_mount() -> None:
    # The mock rig's camera sits on the head's axes; this one is 1-2 cm off them and turned by a few deg.
    offset = Pose.from_euler((0.01, -0.02, 0.015), (0.02, -0.03, 0.05))
    rendered = hand_eye_views(LEFT, count=20, seed=0, hand_eye=offset)
    cal = calibrate_hand_eye(
        [MOCK_BOARD.detect(i) for i in rendered.images], rendered.angles_rad, _true_camera(LEFT)
    )
    # Measured over 6 seeds and both views with the true intrinsics: <= 0.18 deg, <= 1.5 mm.
    assert _angle_deg(cal.hand_eye.rotation, offset.rotation) < 0.3
    assert np.linalg.norm(cal.hand_eye.translation - offset.translation) < 0.002
    assert cal.rms_reprojection_px < 0.15
    assert min(cal.motion_spread_rad) > 0.1


def test_hand_eye_of_the_mock_rig_with_calibrated_intrinsics(cameras) -> None:
    rendered = hand_eye_views(RIGHT, count=20, seed=1)
    assert np.allclose(rendered.hand_eye.rotation, np.eye(3)) and not np.any(rendered.hand_eye.translation)
    cal = calibrate_hand_eye(
        [MOCK_BOARD.detect(i) for i in rendered.images], rendered.angles_rad, cameras["right"]
    )
    # Intrinsics error shows up here too; measured over 3 seeds: <= 0.27 deg, <= 3 mm.
    assert _angle_deg(cal.hand_eye.rotation, np.eye(3)) < 0.5
    assert np.linalg.norm(cal.hand_eye.translation) < 0.004
    assert cal.intrinsics == cameras["right"].intrinsics


def test_pivot_of_a_tool_tracked_through_the_camera() -> None:
    rendered = pivot_views(LEFT, count=12, seed=0)
    k = rendered.intrinsics.matrix()
    poses = [board_pose(MOCK_BOARD.detect(i), k, NO_DISTORTION)[0] for i in rendered.images]
    cal = calibrate_pivot(poses)
    # Measured over 6 seeds: tip and pivot point within 0.8 mm, residual ~0.3 mm RMS.
    assert np.linalg.norm(cal.pivot.tip_tool_m - rendered.tip_tool_m) < 0.0015
    assert np.linalg.norm(cal.pivot.pivot_world_m - rendered.pivot_camera_m) < 0.0015
    assert cal.pivot.residual_rms_m < 0.001
    # The rendered poses' own truth gives the exact tip.
    exact = calibrate_pivot(rendered.tool_poses)
    assert np.allclose(exact.pivot.tip_tool_m, rendered.tip_tool_m, atol=1e-12)


def test_charuco_on_a_larger_camera() -> None:
    # At 128 x 128 px a ChArUco marker is ~2 px per bit and never decodes; a 256 px camera with the
    # same field of view reads a 5 x 4 board.
    camera = CameraSettings(fx=400.0, fy=400.0, cx=127.5, cy=127.5, width=256, height=256)
    view = replace(LEFT, camera=camera)
    target = CharucoTarget(5, 4, 0.015, 0.011)
    rendered = intrinsics_views(view, count=12, seed=0, target=target)
    k = rendered.intrinsics.matrix()
    detections = [target.detect(i) for i in rendered.images]
    assert sum(d is not None for d in detections) >= 10
    for detection, pose in zip(detections, rendered.board_poses, strict=True):
        if detection is not None:
            assert reprojection_errors(detection, pose, k, NO_DISTORTION).max() < 0.3
    cal = calibrate_intrinsics(detections, (256, 256))
    assert abs(cal.intrinsics.fx - 400.0) < 0.03 * 400.0
    assert abs(cal.intrinsics.cx - 127.5) < 3.0
