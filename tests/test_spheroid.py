"""Spheroid from two views (``docs/tracking-math.md`` sections 4-5) on exact weak-perspective data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from drivers.geometry import (
    CameraIntrinsics,
    HeadMount,
    Pose,
    camera_pose,
    look_at_angles,
    relative_pose,
    rot_y,
    rot_z,
    rotation_zyx,
)
from drivers.types import Moments
from runtime.tracking.ellipse import Ellipse, ellipse_from_moments, normalise_ellipse
from runtime.tracking.spheroid import SpheroidEstimate, estimate_spheroid

E_X = np.array([1.0, 0.0, 0.0])


def spheroid_shape(axis: np.ndarray, a_s: float, b_s: float) -> np.ndarray:
    """R diag(as^2, bs^2, bs^2) R^T for a symmetry axis ``axis`` (any R with R e_x = axis)."""
    d = axis / np.linalg.norm(axis)
    return b_s * b_s * np.eye(3) + (a_s * a_s - b_s * b_s) * np.outer(d, d)


def moments_of(centre: np.ndarray, shape: np.ndarray) -> Moments:
    """Moments of the filled ellipse with this centre and 2x2 shape matrix (E = 4 cov)."""
    m00 = math.pi * math.sqrt(np.linalg.det(shape))
    mu = m00 * shape / 4
    u, v = centre
    return Moments(
        m00, m00 * u, m00 * v, mu[0, 0] + m00 * u * u, mu[0, 1] + m00 * u * v, mu[1, 1] + m00 * v * v
    )


def weak_perspective_image(
    centre_cam: np.ndarray, axis_cam: np.ndarray, a_s: float, b_s: float, intr: CameraIntrinsics | None = None
) -> Ellipse:
    """The normalised image ellipse of a spheroid under weak perspective, derived analytically.

    Orthographic projection onto the image plane keeps the top-left 2x2 block of the
    ellipsoid's shape matrix (the shadow of {x: x^T S^-1 x <= 1} along z is
    {y: y^T (S_xy)^-1 y <= 1}); scaling by 1/Tz gives S_xy / Tz^2.  With ``intr`` the
    ellipse is rendered in pixels (shape A S A^T for A = K[:2, :2]), turned into
    moments, and brought back by ellipse_from_moments + normalise_ellipse.
    """
    tz = centre_cam[2]
    shape = spheroid_shape(axis_cam, a_s, b_s)[:2, :2] / (tz * tz)
    centre = centre_cam[:2] / tz
    if intr is None:
        e = ellipse_from_moments(moments_of(centre, shape))
        assert e is not None
        return e
    k = intr.matrix()
    px = ellipse_from_moments(moments_of((k @ [*centre, 1.0])[:2], k[:2, :2] @ shape @ k[:2, :2].T))
    assert px is not None
    return normalise_ellipse(px, intr.inverse_matrix())


def unit(theta: float, phi: float) -> np.ndarray:
    return np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])


def line_angle_diff(t1: float, t2: float) -> float:
    d = (t1 - t2) % math.pi
    return min(d, math.pi - d)


def assert_recovers(
    est: SpheroidEstimate | None,
    centre1: np.ndarray,
    axis1: np.ndarray,
    a_s: float,
    b_s: float,
    r_b: np.ndarray,
    t_b: np.ndarray,
    rel: float = 1e-9,
) -> None:
    assert est is not None
    scale = float(np.linalg.norm(centre1))
    np.testing.assert_allclose(est.position_cam1, centre1, rtol=0, atol=rel * scale)
    centre2 = r_b @ centre1 + t_b
    assert est.depths == pytest.approx((centre1[2], centre2[2]), rel=rel)
    assert est.ray_gap < rel * scale
    # The axis and a_s come through theta_y, whose conditioning worsens as the two
    # views' relative rotation shrinks and as the axis turns towards a line of sight
    # (the random configurations reach both): rounding is amplified up to ~10x there.
    orientation_rel = 10 * rel
    assert est.semi_axes[1] == pytest.approx(b_s, rel=rel)
    assert est.semi_axes[0] == pytest.approx(a_s, rel=orientation_rel)
    d1 = axis1 / np.linalg.norm(axis1)
    assert np.linalg.norm(est.axis_cam1) == pytest.approx(1.0, rel=1e-12)
    assert np.linalg.norm(np.cross(est.axis_cam1, d1)) < orientation_rel  # same line, sign meaningless
    # Per-view angles describe the axis in each camera, up to sign (the theta_z +- pi,
    # -theta_y trap of ``docs/tracking-math.md`` section 5).
    d2 = r_b @ d1
    for (tz, ty), d in zip(zip(est.theta_z, est.theta_y, strict=True), (d1, d2), strict=True):
        assert -math.pi / 2 < tz <= math.pi / 2 and -math.pi / 2 < ty <= math.pi / 2
        view_axis = rot_z(tz) @ rot_y(ty) @ E_X
        assert np.linalg.norm(np.cross(view_axis, d)) < orientation_rel


# A stereo pair verging on a point ~0.8 m ahead, camera 2 10 cm to the right.
R_B = rotation_zyx(0.02, -0.12, 0.03)
T_B = -R_B @ np.array([0.1, 0.005, -0.01])  # camera 2's centre in camera 1 is (0.1, 0.005, -0.01)


@pytest.mark.parametrize(
    "axis",
    [
        rot_z(0.5) @ rot_y(0.4) @ E_X,
        rot_z(2.5) @ rot_y(0.4) @ E_X,  # true theta_z outside (-pi/2, pi/2]: comes back as -theta_y
        rot_z(-1.2) @ rot_y(-1.1) @ E_X,
        np.array([0.0, 1.0, 0.0]),
        np.array([1.0, 0.0, 0.0]),
        np.array([0.3, 0.4, 0.85]),  # close to camera 1's line of sight
    ],
)
def test_exact_recovery_fixed_configurations(axis: np.ndarray) -> None:
    centre1 = np.array([0.04, -0.03, 0.8])
    a_s, b_s = 0.06, 0.025
    e1 = weak_perspective_image(centre1, axis, a_s, b_s)
    e2 = weak_perspective_image(R_B @ centre1 + T_B, R_B @ axis, a_s, b_s)
    est = estimate_spheroid(e1, e2, R_B, T_B)
    assert_recovers(est, centre1, axis, a_s, b_s, R_B, T_B)


def test_through_drivers_geometry_with_pixels() -> None:
    # Two heads +-5 cm from the rig origin, cameras with a small hand-eye offset,
    # looking at a target 0.8 m ahead; pixel intrinsics with skew and fx != fy.
    hand_eye = Pose.from_euler((0.004, -0.012, 0.02), (0.01, -0.015, 0.004))
    mount1 = HeadMount(Pose.from_euler((-0.05, 0.0, 0.0), (0.0, 0.0, 0.0)), hand_eye)
    mount2 = HeadMount(Pose.from_euler((0.05, 0.0, 0.0), (0.0, 0.0, 0.002)), hand_eye)
    intr1 = CameraIntrinsics(fx=160.0, fy=158.0, cx=63.2, cy=64.1, skew=0.8)
    intr2 = CameraIntrinsics(fx=163.0, fy=161.5, cx=64.5, cy=62.9)
    target = np.array([0.03, -0.02, 0.8])
    axis_rig = rot_z(0.4) @ rot_y(0.5) @ E_X
    a_s, b_s = 0.05, 0.02
    # Heads slightly off the target so the blobs are not at the image centre.
    pan1, tilt1 = look_at_angles(mount1, target + np.array([0.01, 0.0, 0.0]))
    pan2, tilt2 = look_at_angles(mount2, target + np.array([0.0, -0.01, 0.0]))
    cam1 = camera_pose(mount1, pan1, tilt1)
    cam2 = camera_pose(mount2, pan2, tilt2)
    rel = relative_pose(cam1, cam2)
    centre1 = cam1.inverse().apply(target)
    centre2 = cam2.inverse().apply(target)
    axis1 = cam1.rotation.T @ axis_rig
    axis2 = cam2.rotation.T @ axis_rig
    e1 = weak_perspective_image(centre1, axis1, a_s, b_s, intr1)
    e2 = weak_perspective_image(centre2, axis2, a_s, b_s, intr2)
    for e, intr in ((e1, intr1), (e2, intr2)):  # the blob is on the 128 x 128 sensor
        u, v, _ = intr.matrix() @ [e.u, e.v, 1.0]
        assert 0 <= u < 128 and 0 <= v < 128 and (abs(u - intr.cx) > 1 or abs(v - intr.cy) > 1)
    est = estimate_spheroid(e1, e2, rel.rotation, rel.translation)
    assert_recovers(est, centre1, axis1, a_s, b_s, rel.rotation, rel.translation)
    assert est is not None
    np.testing.assert_allclose(cam1.apply(est.position_cam1), target, atol=1e-9)
    assert np.linalg.norm(np.cross(cam1.rotation @ est.axis_cam1, axis_rig)) < 1e-9


def test_least_squares_matches_numpy_on_inconsistent_rays() -> None:
    centre1 = np.array([0.04, -0.03, 0.8])
    axis = rot_z(0.5) @ rot_y(0.4) @ E_X
    e1 = weak_perspective_image(centre1, axis, 0.06, 0.025)
    e2 = weak_perspective_image(R_B @ centre1 + T_B, R_B @ axis, 0.06, 0.025)
    e2 = e2._replace(u=e2.u + 2e-3, v=e2.v - 1e-3)  # rays no longer meet
    est = estimate_spheroid(e1, e2, R_B, T_B)
    assert est is not None
    q1 = np.array([e1.u, e1.v, 1.0])
    q2 = np.array([e2.u, e2.v, 1.0])
    a_mat = np.stack([R_B @ q1, -q2], axis=1)
    sol, *_ = np.linalg.lstsq(a_mat, -T_B, rcond=None)
    assert est.depths == pytest.approx(tuple(sol), rel=1e-12)
    assert est.ray_gap == pytest.approx(np.linalg.norm(a_mat @ sol + T_B), rel=1e-9)
    assert est.ray_gap > 1e-4
    p1 = sol[0] * q1
    p2 = R_B.T @ (sol[1] * q2 - T_B)
    np.testing.assert_allclose(est.position_cam1, (p1 + p2) / 2, rtol=1e-12)
    # The closest-approach segment is perpendicular to both rays.
    seg = p2 - p1
    assert abs(seg @ q1) < 1e-12 and abs(seg @ (R_B.T @ q2)) < 1e-12


def test_end_on_view_in_camera_1() -> None:
    # Axis along camera 1's line of sight: image 1 is round (unoriented).
    centre1 = np.array([0.0, 0.0, 0.8])
    axis = np.array([0.0, 0.0, 1.0])
    e1 = weak_perspective_image(centre1, axis, 0.06, 0.025)
    e2 = weak_perspective_image(R_B @ centre1 + T_B, R_B @ axis, 0.06, 0.025)
    assert not e1.oriented and e2.oriented
    est = estimate_spheroid(e1, e2, R_B, T_B)
    assert_recovers(est, centre1, axis, 0.06, 0.025, R_B, T_B)
    assert est is not None and abs(est.theta_y[0]) == pytest.approx(math.pi / 2)


def test_end_on_view_in_camera_2() -> None:
    axis2 = np.array([0.0, 0.0, 1.0])
    axis1 = R_B.T @ axis2
    centre1 = np.array([0.05, 0.0, 0.8])
    e1 = weak_perspective_image(centre1, axis1, 0.06, 0.025)
    e2 = weak_perspective_image(R_B @ centre1 + T_B, axis2, 0.06, 0.025)
    assert e1.oriented and not e2.oriented
    est = estimate_spheroid(e1, e2, R_B, T_B)
    assert_recovers(est, centre1, axis1, 0.06, 0.025, R_B, T_B)


def test_a2_zero_is_not_degenerate() -> None:
    # ``docs/tracking-math.md`` section 5: "a2 ~= 0" alone is not degenerate, only with n2 ~= 0
    # too.  a2 = 0 with n2 != 0 means the axis is along camera 1's line of sight: theta_y1 = +-pi/2.
    # Reproduce it with image 1 nearly round but given a (noise) orientation.
    centre1 = np.array([0.0, 0.0, 0.8])
    axis = np.array([0.0, 0.0, 1.0])
    e2 = weak_perspective_image(R_B @ centre1 + T_B, R_B @ axis, 0.06, 0.025)
    e1 = weak_perspective_image(centre1, axis, 0.06, 0.025)._replace(theta=0.9, oriented=True)
    est = estimate_spheroid(e1, e2, R_B, T_B)
    assert_recovers(est, centre1, axis, 0.06, 0.025, R_B, T_B)


def test_target_on_the_baseline_is_none() -> None:
    # Camera 2's centre in camera 1 is c2; a target on the line through both centres,
    # in front of both cameras, is seen along the same ray by both.
    r_b = rotation_zyx(0.0, -0.3, 0.0)
    c2 = np.array([0.1, 0.0, 0.2])
    t_b = -r_b @ c2
    centre1 = 4.0 * c2
    axis = rot_z(0.5) @ rot_y(0.4) @ E_X
    e1 = weak_perspective_image(centre1, axis, 0.06, 0.025)
    e2 = weak_perspective_image(r_b @ centre1 + t_b, r_b @ axis, 0.06, 0.025)
    assert estimate_spheroid(e1, e2, r_b, t_b) is None


def test_parallel_rays_are_none() -> None:
    # Parallel cameras, both centroids in the same direction: a target at infinity.
    e = Ellipse(0.1, -0.05, 0.05, 0.02, 0.3, 1e-3, True)
    assert estimate_spheroid(e, e, np.eye(3), np.array([-0.1, 0.0, 0.0])) is None
    # NaN input is rejected, not propagated.
    bad = e._replace(u=float("nan"))
    assert estimate_spheroid(bad, e, np.eye(3), np.array([-0.1, 0.0, 0.0])) is None


def test_rays_meeting_behind_the_cameras_are_none() -> None:
    # The point -C1 (behind camera 1) projects to the same q1 as C1; with camera 2's
    # projection of -C1 the rays meet at negative depths.
    centre1 = np.array([0.04, -0.03, 0.8])
    axis = rot_z(0.5) @ rot_y(0.4) @ E_X
    e1 = weak_perspective_image(centre1, axis, 0.06, 0.025)
    behind2 = R_B @ -centre1 + T_B
    assert behind2[2] < 0
    e2 = weak_perspective_image(behind2, R_B @ axis, 0.06, 0.025)
    assert estimate_spheroid(e1, e2, R_B, T_B) is None
    # Control: the real target.
    e2 = weak_perspective_image(R_B @ centre1 + T_B, R_B @ axis, 0.06, 0.025)
    assert estimate_spheroid(e1, e2, R_B, T_B) is not None


def test_parallel_cameras_cannot_see_theta_y() -> None:
    # R_b = I: under weak perspective both images of the axis have the same direction,
    # the interpretation planes coincide (n2 = a2 = 0) and the axis is undetermined.
    t_b = np.array([-0.1, 0.0, 0.0])
    centre1 = np.array([0.05, 0.02, 0.8])
    axis = rot_z(0.5) @ rot_y(0.4) @ E_X
    e1 = weak_perspective_image(centre1, axis, 0.06, 0.025)
    e2 = weak_perspective_image(centre1 + t_b, axis, 0.06, 0.025)
    assert estimate_spheroid(e1, e2, np.eye(3), t_b) is None


def test_round_in_both_views_is_none() -> None:
    centre1 = np.array([0.04, -0.03, 0.8])
    axis = np.array([0.0, 0.0, 1.0])
    e1 = weak_perspective_image(centre1, axis, 0.025, 0.025)  # a sphere
    e2 = weak_perspective_image(R_B @ centre1 + T_B, R_B @ axis, 0.025, 0.025)
    assert not e1.oriented and not e2.oriented
    assert estimate_spheroid(e1, e2, R_B, T_B) is None


rotation_angle = st.floats(-0.6, 0.6)


@settings(max_examples=400, deadline=None)
@given(
    rb=st.tuples(rotation_angle, rotation_angle, rotation_angle),
    baseline=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.2, 0.2), st.floats(-0.2, 0.2)),
    centre_dir=st.tuples(st.floats(-0.4, 0.4), st.floats(-0.4, 0.4)),
    depth=st.floats(0.3, 3.0),
    axis_angles=st.tuples(st.floats(0.0, math.pi), st.floats(-math.pi, math.pi)),
    b_s=st.floats(0.005, 0.1),
    ratio=st.floats(1.2, 4.0),
)
def test_random_configurations_recover_exactly(
    rb: tuple[float, float, float],
    baseline: tuple[float, float, float],
    centre_dir: tuple[float, float],
    depth: float,
    axis_angles: tuple[float, float],
    b_s: float,
    ratio: float,
) -> None:
    r_b = rotation_zyx(*rb)
    c2 = np.array(baseline)  # camera 2's centre in camera 1
    assume(np.linalg.norm(c2) > 0.03)
    t_b = -r_b @ c2
    centre1 = depth * np.array([centre_dir[0], centre_dir[1], 1.0])
    centre2 = r_b @ centre1 + t_b
    assume(centre2[2] > 0.2)
    axis1 = unit(*axis_angles)
    a_s = b_s * ratio
    # Keep away from the degenerate zones: rays at least ~1 degree apart, both images
    # clearly elongated, interpretation planes at least ~3 degrees apart.
    ray1 = centre1 / np.linalg.norm(centre1)
    ray2 = (centre1 - c2) / np.linalg.norm(centre1 - c2)
    assume(np.linalg.norm(np.cross(ray1, ray2)) > 0.02)
    for d in (axis1, r_b @ axis1):
        assume(np.linalg.norm(d[:2]) > 0.05)
    n1 = np.cross([0.0, 0.0, 1.0], axis1)
    n2 = np.cross(r_b.T @ [0.0, 0.0, 1.0], axis1)
    n1 /= np.linalg.norm(n1)
    n2 /= np.linalg.norm(n2)
    assume(np.linalg.norm(np.cross(n1, n2)) > 0.05)

    e1 = weak_perspective_image(centre1, axis1, a_s, b_s)
    e2 = weak_perspective_image(centre2, r_b @ axis1, a_s, b_s)
    est = estimate_spheroid(e1, e2, r_b, t_b)
    assert_recovers(est, centre1, axis1, a_s, b_s, r_b, t_b)
