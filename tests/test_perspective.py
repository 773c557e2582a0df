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
    corrected = corrected_estimate(
        *ellipses, rb.rotation, rb.translation, first.position_cam1, first.axis_cam1, first.semi_axes
    )
    assert corrected is not None
    truth_cam1 = poses[0].rotation.T @ (centre - poses[0].translation)
    first_error = np.linalg.norm(first.position_cam1 - truth_cam1)
    corrected_error = np.linalg.norm(corrected.position_cam1 - truth_cam1)
    assert first_error > 2e-3  # the weak-perspective bias: millimetres
    assert corrected_error < 0.1 * first_error


def _pair_moments():
    """Both views' moments of one mock-rig frame pair, with the geometry, from a short seeded run."""
    from runtime.session import RunOptions, run_rig

    caught = {}

    class Keep:
        def record(self, cycle) -> None:
            if cycle.estimate is not None and cycle.index == 300:
                caught["cycle"] = cycle

    rig = mock_rig()
    run_rig(rig, RunOptions(0.31, 0), (Keep(),))
    cycle = caught["cycle"]
    moments = [cycle.frames[v.name].windows[0].moments for v in rig.view]
    return rig, moments, cycle.estimate.cameras


def test_the_corrected_covariance_matches_central_differences_in_the_moments() -> None:
    """The forward differences in ellipse space, chained with the analytic moment Jacobian, agree
    with plain central differences of the whole corrected estimator in the twelve moments."""
    from runtime.tracking.perspective import corrected_covariance_steps, run_to_end, self_corrected_estimate
    from runtime.tracking.uncertainty import PixelNoise, moment_covariance, parameters_of

    rig, (m1, m2), (pose1, pose2) = _pair_moments()
    noise = PixelNoise.from_flip_prob(2e-4)
    covs = [moment_covariance(m, noise, dilation_px=3, width=128, height=128) for m in (m1, m2)]
    k_inv = rig.view[0].camera.intrinsics().inverse_matrix().tolist()
    rb = relative_pose(pose1, pose2)
    result = run_to_end(
        corrected_covariance_steps(m1, m2, *covs, k_inv, k_inv, rb.rotation, rb.translation, pose1)
    )
    assert result is not None

    def f(x: np.ndarray) -> np.ndarray:
        e1 = normalise_ellipse(ellipse_from_moments(x[:6].tolist()), k_inv)
        e2 = normalise_ellipse(ellipse_from_moments(x[6:].tolist()), k_inv)
        return parameters_of(self_corrected_estimate(e1, e2, rb.rotation, rb.translation))

    x0 = np.array([*m1, *m2], dtype=float)
    sigma = np.sqrt(np.concatenate([np.diag(covs[0]), np.diag(covs[1])]))
    jacobian = np.empty((11, 12))
    for k in range(12):
        step = np.zeros(12)
        step[k] = 1e-2 * sigma[k]
        jacobian[:, k] = (f(x0 + step) - f(x0 - step)) / (2 * step[k])
    cov_in = np.zeros((12, 12))
    cov_in[:6, :6], cov_in[6:, 6:] = covs
    reference = jacobian @ cov_in @ jacobian.T
    sd, sd_ref = np.sqrt(np.diag(result.parameters)), np.sqrt(np.diag(reference))
    assert sd == pytest.approx(sd_ref, rel=0.02)
