"""Refusals (too few views, too high an error, degenerate motions), outlier views, and the pivot math."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from drivers.errors import ConfigurationError
from drivers.geometry import Pose
from runtime.calibration.calibration_file import Calibration, PivotResult
from runtime.calibration.hand_eye import calibrate_hand_eye
from runtime.calibration.intrinsics import calibrate_intrinsics
from runtime.calibration.mock_views import MOCK_BOARD, hand_eye_views, intrinsics_views
from runtime.calibration.outliers import inliers
from runtime.calibration.pivot import calibrate_pivot, solve_pivot
from runtime.calibration.quality import MIN_VIEWS, CalibrationRejected, QualityLimits, check_views, enforce
from runtime.calibration.targets import Checkerboard, Detection, require_oriented
from runtime.config import mock_rig

LEFT = mock_rig().view[0]
TIP = np.array([0.01, -0.02, 0.15])
PIVOT = np.array([0.1, 0.05, 0.8])


def _detections(count: int, seed: int = 0) -> list[Detection | None]:
    return [MOCK_BOARD.detect(i) for i in intrinsics_views(LEFT, count=count, seed=seed).images]


def _pivot_poses(count: int, seed: int, *, one_axis: bool = False) -> list[Pose]:
    """Tool poses turning about a tip fixed at ``PIVOT``, +-25 deg about x and y (or about x only)."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(count):
        angles = rng.uniform(-0.45, 0.45, 3) * np.array(
            [1.0, 0.0 if one_axis else 1.0, 0.0 if one_axis else 1.0]
        )
        rotation = cv2.Rodrigues(angles)[0]
        poses.append(Pose(rotation, PIVOT - rotation @ TIP))
    return poses


def test_refusal_is_a_configuration_error_with_one_line() -> None:
    with pytest.raises(CalibrationRejected) as err:
        check_views("intrinsics", 5, QualityLimits())
    assert str(err.value) == "refused: 5 views, need >= 8"
    assert isinstance(err.value, ConfigurationError) and isinstance(err.value, ValueError)
    assert MIN_VIEWS == {"intrinsics": 8, "stereo": 8, "hand-eye": 5, "pivot": 6}


def test_a_lowered_minimum_stops_where_the_problem_becomes_underdetermined() -> None:
    limits = QualityLimits(min_views=1)
    assert [limits.views_needed(k) for k in ("intrinsics", "stereo", "hand-eye", "pivot")] == [3, 1, 3, 2]
    with pytest.raises(CalibrationRejected, match=r"^refused: 1 poses, need >= 2$"):
        calibrate_pivot(_pivot_poses(1, seed=0), limits=limits)


def test_intrinsics_refuse_too_few_views_and_say_how_many_were_found() -> None:
    detections = [*_detections(5), None, None]
    with pytest.raises(
        CalibrationRejected, match=r"^refused: 5 views, need >= 8 \(target found in 5 of 7 images\)$"
    ):
        calibrate_intrinsics(detections, (128, 128))
    # The limit is the caller's to lower.
    cal = calibrate_intrinsics(detections, (128, 128), limits=QualityLimits(min_views=5))
    assert cal.views == 5


def test_intrinsics_refuse_a_high_reprojection_error() -> None:
    rng = np.random.default_rng(1)
    noisy = [
        d._replace(image_points=d.image_points + rng.normal(0.0, 1.5, d.image_points.shape))
        for d in _detections(12)
    ]
    with pytest.raises(
        CalibrationRejected, match=r"^refused: RMS reprojection error \d\.\d{3} px, limit 1 px$"
    ):
        calibrate_intrinsics(noisy, (128, 128))
    good = _detections(12)
    calibrate_intrinsics(good, (128, 128))
    with pytest.raises(CalibrationRejected, match=r"limit 0\.01 px"):
        calibrate_intrinsics(good, (128, 128), limits=QualityLimits(max_rms_px=0.01))


def test_one_bad_view_is_dropped_as_an_outlier() -> None:
    detections = _detections(14, seed=2)
    clean = calibrate_intrinsics(detections, (128, 128))
    bad = detections[3]
    shifted = bad.image_points.copy()
    shifted[5] += (3.0, -2.0)  # the detector locked onto the sheet's edge
    detections[3] = bad._replace(image_points=shifted)
    cal = calibrate_intrinsics(detections, (128, 128))
    assert cal.views == clean.views - 1
    assert (
        abs(cal.intrinsics.fx - 200.0) < 2.0
        and abs(cal.rms_reprojection_px - clean.rms_reprojection_px) < 0.01
    )


def test_inliers_keep_a_uniformly_good_set() -> None:
    assert inliers([0.02, 0.03, 0.2, 0.05]).all()  # 0.2 px is under the floor, however small the median
    assert list(inliers([0.1, 0.1, 0.12, 0.9])) == [True, True, True, False]


def test_hand_eye_refuses_a_sweep_of_one_axis() -> None:
    rendered = hand_eye_views(LEFT, count=8, seed=0)
    pan_only = [(pan, 0.0) for pan, _ in rendered.angles_rad]
    camera = Calibration(
        kind="intrinsics",
        views=0,
        rms_reprojection_px=0.0,
        intrinsics=rendered.intrinsics,
        distortion=(0.0,) * 5,
    )
    detections = [MOCK_BOARD.detect(i) for i in rendered.images]
    with pytest.raises(
        CalibrationRejected, match=r"^refused: the sweep moves tilt by 0.000 rad, need >= 0.05"
    ):
        calibrate_hand_eye(detections, pan_only, camera)
    with pytest.raises(CalibrationRejected, match=r"^refused: 3 poses, need >= 5"):
        calibrate_hand_eye(detections[:3], rendered.angles_rad[:3], camera)
    with pytest.raises(ConfigurationError, match="8 images but 7 head poses"):
        calibrate_hand_eye(detections, rendered.angles_rad[:7], camera)


def test_pivot_is_exact_on_noise_free_poses() -> None:
    result = solve_pivot(_pivot_poses(8, seed=0))
    assert np.allclose(result.tip_tool_m, TIP, atol=1e-12)
    assert np.allclose(result.pivot_world_m, PIVOT, atol=1e-12)
    assert result.residual_rms_m < 1e-12
    assert result.condition > 0.05


def test_pivot_is_close_with_tracker_noise() -> None:
    rng = np.random.default_rng(4)
    noisy = [
        Pose(
            cv2.Rodrigues(rng.normal(0.0, math.radians(0.1), 3))[0] @ p.rotation,
            p.translation + rng.normal(0, 3e-4, 3),
        )
        for p in _pivot_poses(30, seed=1)
    ]
    cal = calibrate_pivot(noisy)
    assert np.linalg.norm(cal.pivot.tip_tool_m - TIP) < 0.001
    assert np.linalg.norm(cal.pivot.pivot_world_m - PIVOT) < 0.001
    assert 2e-4 < cal.pivot.residual_rms_m < 1e-3  # ~ the 0.3 mm per axis put in, less what the fit absorbs


def test_pivot_refuses_rotations_about_one_axis() -> None:
    poses = _pivot_poses(10, seed=2, one_axis=True)
    with pytest.raises(
        CalibrationRejected, match=r"^refused: pivot poses are degenerate \(condition .* < 0.01\)"
    ):
        calibrate_pivot(poses)
    # Still refused with the tracker's noise making the system merely ill-conditioned.
    rng = np.random.default_rng(3)
    jittered = [Pose(p.rotation, p.translation + rng.normal(0, 1e-4, 3)) for p in poses]
    with pytest.raises(CalibrationRejected, match="degenerate"):
        calibrate_pivot(jittered)


def test_pivot_refuses_too_few_poses_and_a_slipping_tip() -> None:
    with pytest.raises(CalibrationRejected, match=r"^refused: 4 poses, need >= 6$"):
        calibrate_pivot(_pivot_poses(4, seed=0))
    poses = _pivot_poses(10, seed=5)
    slipped = [
        Pose(p.rotation, p.translation + np.array([0.006 * (k % 2), 0.0, 0.0])) for k, p in enumerate(poses)
    ]
    with pytest.raises(CalibrationRejected, match=r"^refused: pivot residual \d\.\d{3} mm RMS, limit 2 mm$"):
        calibrate_pivot(slipped)
    assert calibrate_pivot(slipped, limits=QualityLimits(max_residual_m=0.004)).views == 10


def test_enforce_checks_a_record_built_in_code() -> None:
    pivot = PivotResult(np.zeros(3), np.zeros(3), residual_rms_m=1e-4, condition=0.001)
    with pytest.raises(CalibrationRejected, match="degenerate"):
        enforce(Calibration(kind="pivot", views=10, pivot=pivot), QualityLimits())
    enforce(Calibration(kind="pivot", views=10, pivot=pivot), QualityLimits(min_pivot_condition=0.0))


@pytest.mark.parametrize(
    "kwargs",
    [{"min_views": 0}, {"max_rms_px": 0.0}, {"max_rms_px": math.inf}, {"max_residual_m": -1.0}],
)
def test_limits_reject_nonsense(kwargs) -> None:
    with pytest.raises(ConfigurationError):
        QualityLimits(**kwargs)


def test_a_symmetric_board_cannot_fix_the_board_frame() -> None:
    assert MOCK_BOARD.oriented and Checkerboard(9, 6, 0.02).oriented
    for symmetric in (Checkerboard(6, 6, 0.01), Checkerboard(7, 5, 0.01)):
        assert not symmetric.oriented
        with pytest.raises(ConfigurationError, match="looks the same after a half turn"):
            require_oriented(symmetric, "stereo")
