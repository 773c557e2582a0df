"""The calibration's share of an estimate's covariance (runtime.tracking.calibration_uncertainty)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.geometry import camera_pose, look_at_angles, relative_pose, rotation_zyx
from runtime.config import mock_rig
from runtime.tracking.calibration_uncertainty import CalibrationSigma, calibration_covariance_steps
from runtime.tracking.ellipse import ellipse_from_moments, normalise_ellipse
from runtime.tracking.perspective import run_to_end
from runtime.tracking.sensitivity import exact_moments, mock_scene, rotation_sensitivity, spheroid_shape
from runtime.tracking.spheroid import estimate_spheroid


def _exact_pair():
    rig = mock_rig()
    target = rig.sim.target
    centre = np.asarray(target.centre_m)
    shape = spheroid_shape(
        rotation_zyx(*(math.radians(a) for a in target.orientation_deg)), target.semi_axes_m
    )
    poses, pixels = [], []
    for view in rig.view:
        mount = view.mount.mount()
        pose = camera_pose(mount, *look_at_angles(mount, centre))
        poses.append(pose)
        pixels.append(ellipse_from_moments(exact_moments(view.camera.intrinsics(), pose, centre, shape)))
    intrinsics = tuple(v.camera.intrinsics() for v in rig.view)
    return rig, (pixels[0], pixels[1]), intrinsics, relative_pose(*poses)


def test_no_sigma_adds_nothing_and_a_stereo_sigma_matches_the_sensitivity_table() -> None:
    rig, pixels, intrinsics, rb = _exact_pair()
    none = CalibrationSigma((None, None), None)
    assert not none.any()
    zero = run_to_end(
        calibration_covariance_steps(pixels, intrinsics, rb.rotation, rb.translation, none, estimate_spheroid)
    )
    assert np.array_equal(zero, np.zeros((11, 11)))
    sigma = math.radians(0.05)
    about_y = CalibrationSigma((None, None), {"ry": sigma})
    cov = run_to_end(
        calibration_covariance_steps(
            pixels, intrinsics, rb.rotation, rb.translation, about_y, estimate_spheroid
        )
    )
    depth_sd_pct = (
        100
        * math.sqrt(cov[3, 3])
        / estimate_spheroid(
            *(e for e in _normalised(pixels, intrinsics)), rb.rotation, rb.translation
        ).depths[0]
    )
    row = next(r for r in rotation_sensitivity(mock_scene(rig)).rows if r.axis == "y" and r.angle_deg == 0.05)
    assert depth_sd_pct == pytest.approx(abs(row.errors.depth_pct[0]), rel=0.05)


def test_intrinsics_sigma_moves_the_depth_through_the_principal_point() -> None:
    _, pixels, intrinsics, rb = _exact_pair()
    cx_only = CalibrationSigma(({"cx": 0.5}, None), None)
    cov = run_to_end(
        calibration_covariance_steps(
            pixels, intrinsics, rb.rotation, rb.translation, cx_only, estimate_spheroid
        )
    )
    # half a pixel of one camera's cx is 2 % of the ~25 px disparity: ~2 % of the depth
    depth = 0.8
    assert 0.01 * depth < math.sqrt(cov[3, 3]) < 0.03 * depth


def _normalised(pixels, intrinsics):
    return [
        normalise_ellipse(p, k.inverse_matrix().tolist()) for p, k in zip(pixels, intrinsics, strict=True)
    ]
