"""Perspective correction of the two-view estimate (runtime.tracking.perspective)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.geometry import CameraIntrinsics, Pose, camera_pose, look_at_angles, relative_pose, rotation_zyx
from runtime.config import mock_rig
from runtime.tracking.ellipse import ellipse_from_moments, normalise_ellipse
from runtime.tracking.perspective import centroid_offset, corrected_estimate
from runtime.tracking.sensitivity import exact_moments, spheroid_shape
from runtime.tracking.spheroid import estimate_spheroid

K = CameraIntrinsics(200.0, 200.0, 63.5, 63.5)


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.8), (0.05, -0.03, 0.6), (-0.1, 0.02, 1.5)])
@pytest.mark.parametrize("angles_deg", [(0.0, 20.0, 30.0), (10.0, -40.0, 75.0), (0.0, 0.0, 0.0)])
def test_the_offset_is_the_exact_images_centroid_minus_the_centres_image(centre, angles_deg) -> None:
    rotation = rotation_zyx(*(math.radians(a) for a in angles_deg))
    c = np.asarray(centre)
    m = exact_moments(K, Pose.identity(), c, spheroid_shape(rotation, (0.1, 0.05)))
    measured = ((m[1] / m[0] - K.cx) / K.fx, (m[2] / m[0] - K.cy) / K.fy)
    du, dv = centroid_offset(centre, tuple(rotation[:, 0]), (0.1, 0.05))
    assert measured[0] - c[0] / c[2] == pytest.approx(du, abs=1e-12)
    assert measured[1] - c[1] / c[2] == pytest.approx(dv, abs=1e-12)


def test_the_corrected_estimate_recovers_the_centre_the_first_one_misses() -> None:
    """Exact (noise-free) images of the mock rig's target: the weak-perspective estimate is
    millimetres off in depth, the corrected one well under a tenth of that."""
    rig = mock_rig()
    target = rig.sim.target
    centre = np.asarray(target.centre_m)
    rotation = rotation_zyx(*(math.radians(a) for a in target.orientation_deg))
    shape = spheroid_shape(rotation, target.semi_axes_m)
    poses, ellipses = [], []
    for view in rig.view:
        mount = view.mount.mount()
        pose = camera_pose(mount, *look_at_angles(mount, centre))
        k = view.camera.intrinsics()
        moments = exact_moments(k, pose, centre, shape)
        poses.append(pose)
        ellipses.append(normalise_ellipse(ellipse_from_moments(moments), k.inverse_matrix().tolist()))
    rb = relative_pose(*poses)
    first = estimate_spheroid(*ellipses, rb.rotation, rb.translation)
    assert first is not None
    corrected = corrected_estimate(*ellipses, rb.rotation, rb.translation, first)
    assert corrected is not None
    truth_cam1 = poses[0].rotation.T @ (centre - poses[0].translation)
    first_error = np.linalg.norm(first.position_cam1 - truth_cam1)
    corrected_error = np.linalg.norm(corrected.position_cam1 - truth_cam1)
    assert first_error > 2e-3  # the weak-perspective bias: millimetres
    assert corrected_error < 0.1 * first_error
