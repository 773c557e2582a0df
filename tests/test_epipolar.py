"""Epipolar geometry and the 3D self-window masks the host builds (runtime.tracking.epipolar)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.cpv_chip import mask_keep
from drivers.geometry import CameraIntrinsics, Pose, relative_pose, rotation_zyx
from runtime.tracking.ellipse import Ellipse
from runtime.tracking.epipolar import (
    MAX_EPIPOLE_PX,
    ellipse_tangent_points,
    epipoles,
    finite_epipole,
    fundamental_matrix,
    line_through,
    mask_from_frontier,
)

K = CameraIntrinsics(200.0, 210.0, 63.5, 62.0, skew=0.5)
CENTRE = (63.5, 63.5)


def project(pose: Pose, point: np.ndarray) -> np.ndarray:
    """Pixel (u, v, 1) of a rig-frame point seen by camera ``pose`` (T_rig<-cam)."""
    x = K.matrix() @ (pose.rotation.T @ (point - pose.translation))
    return x / x[2]


def verging_pair(vergence: float = 0.0625) -> tuple[Pose, Pose]:
    left = Pose(rotation_zyx(0.01, vergence, 0.0), np.array([-0.05, 0.0, 0.0]))
    right = Pose(rotation_zyx(-0.02, -vergence, 0.005), np.array([0.05, 0.003, 0.0]))
    return left, right


def geometry(left: Pose, right: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rb = relative_pose(left, right)
    f = fundamental_matrix(K.inverse_matrix(), K.inverse_matrix(), rb.rotation, rb.translation)
    e1, e2 = epipoles(K.matrix(), K.matrix(), rb.rotation, rb.translation)
    return f, e1, e2


def test_fundamental_matrix_relates_the_two_images_of_every_point() -> None:
    left, right = verging_pair()
    f, e1, e2 = geometry(left, right)
    rng = np.random.default_rng(1)
    for point in rng.uniform((-0.2, -0.2, 0.5), (0.2, 0.2, 1.2), size=(50, 3)):
        x1, x2 = project(left, point), project(right, point)
        line = f @ x1
        assert abs(x2 @ line) / math.hypot(line[0], line[1]) < 1e-9  # px from the epipolar line
    scale = np.abs(f).max()
    assert np.abs(f @ e1).max() < 1e-12 * scale * np.abs(e1).max()
    assert np.abs(f.T @ e2).max() < 1e-12 * scale * np.abs(e2).max()
    # e1 is where camera 1 sees camera 2's centre
    assert e1[:2] / e1[2] == pytest.approx(project(left, right.translation)[:2], rel=1e-9)


def test_finite_epipole_moves_far_epipoles_in_along_their_direction() -> None:
    assert finite_epipole(np.array([200.0, 100.0, 2.0]), CENTRE) == (100.0, 50.0)
    far = finite_epipole(np.array([1.0, 0.0, 0.0]), CENTRE)  # at infinity along +u
    assert far == pytest.approx((CENTRE[0] + MAX_EPIPOLE_PX, CENTRE[1]))
    behind = finite_epipole(np.array([1.0, 1e-9, -1e-12]), CENTRE)  # tiny negative w
    assert math.hypot(behind[0] - CENTRE[0], behind[1] - CENTRE[1]) == pytest.approx(MAX_EPIPOLE_PX)
    assert finite_epipole(np.array([63.5, 63.5, 1.0]), CENTRE) == CENTRE


def test_line_through_keeps_a_line_through_the_epipole_and_rebuilds_one_otherwise() -> None:
    epipole = (500.0, 70.0)
    true = np.array([0.01, -1.0, 70.0 - 0.01 * 500.0])  # passes through the epipole
    rebuilt = np.array(line_through(epipole, true, CENTRE))
    assert np.cross(rebuilt, true) == pytest.approx(np.zeros(3), abs=1e-9 * np.abs(true).max() * 1e3)
    # an epipole at infinity along (1, 0.01), moved in to MAX_EPIPOLE_PX: the rebuilt line passes
    # through it and departs from the true one by < 0.01 px over the image
    direction = np.array([1.0, 0.01]) / math.hypot(1.0, 0.01)
    moved = tuple(np.add(CENTRE, MAX_EPIPOLE_PX * direction))
    true = np.array([0.01, -1.0, 65.0])  # v = 65 + 0.01 u: parallel to the direction
    a, b, c = line_through(moved, true, CENTRE)
    assert abs(a * moved[0] + b * moved[1] + c) / math.hypot(a, b) < 1e-6
    for u in (0.0, 127.0):
        v_true = -(true[0] * u + true[2]) / true[1]
        v_rebuilt = -(a * u + c) / b
        assert abs(v_true - v_rebuilt) < 0.01
    with pytest.raises(ValueError, match="not a line"):
        line_through(epipole, np.array([0.0, 0.0, 1.0]), CENTRE)


@given(
    st.floats(10.0, 40.0),
    st.floats(0.3, 1.0),
    st.floats(-1.5, 1.5),
    st.floats(-math.pi, math.pi),
    st.floats(1.2, 50.0),
)
def test_tangent_points_lie_on_the_ellipse_and_their_lines_touch_it(
    a: float, ratio: float, theta: float, direction: float, distance: float
) -> None:
    ellipse = Ellipse(60.0, 65.0, a, a * ratio, theta, 1.0, True)
    point = (60.0 + distance * a * math.cos(direction), 65.0 + distance * a * math.sin(direction))
    points = ellipse_tangent_points(ellipse, point)
    assert points is not None
    c, s = math.cos(theta), math.sin(theta)
    # the ellipse as a conic x^T C x = 0 in pixels
    rot = np.array([[c, -s], [s, c]])
    shape = rot @ np.diag([1.0 / ellipse.a**2, 1.0 / ellipse.b**2]) @ rot.T
    for pu, pv in points:
        d = np.array([pu - ellipse.u, pv - ellipse.v])
        assert d @ shape @ d == pytest.approx(1.0, abs=1e-9)
        # tangency: the gradient at the point is normal to the direction towards ``point``
        gradient = shape @ d
        towards = np.array([point[0] - pu, point[1] - pv])
        cosine = gradient @ towards / (np.linalg.norm(gradient) * np.linalg.norm(towards))
        assert abs(cosine) < 1e-7


def test_no_tangent_from_inside_the_ellipse() -> None:
    ellipse = Ellipse(60.0, 65.0, 20.0, 10.0, 0.3, 1.0, True)
    assert ellipse_tangent_points(ellipse, (62.0, 66.0)) is None
    assert ellipse_tangent_points(ellipse, (60.0, 65.0)) is None


def test_a_line_like_blob_has_its_end_points_as_tangent_points() -> None:
    ellipse = Ellipse(50.0, 50.0, 10.0, 0.0, 0.0, 1.0, True)
    points = ellipse_tangent_points(ellipse, (50.0, 0.0))
    assert points is not None
    assert sorted(p[0] for p in points) == pytest.approx([40.0, 60.0], abs=1e-6)


def test_masks_bound_the_target_in_the_other_view_and_pass_the_firmware_check() -> None:
    """The frontier points of a spheroid's silhouette in view 1 give lines in view 2 that pass
    through view 2's epipole, are accepted by the board (``EpipolarMask.problem``), and keep the target's
    own image in view 2 while cutting away a point well above it."""
    left, right = verging_pair()
    f, e1, e2 = geometry(left, right)
    centre = np.array([0.0, 0.0, 0.8])
    # the target's extremal points in view 1 about e1: use a sphere, whose silhouette is a circle
    radius = 0.05
    circle = [centre + radius * np.array([math.cos(t), math.sin(t), 0.0]) for t in np.linspace(0, 6.28, 720)]
    epipole1 = finite_epipole(e1, CENTRE)
    angles = []
    for p in circle:
        x = project(left, p)
        angles.append(math.atan2(x[1] - epipole1[1], x[0] - epipole1[0]))
    top, bottom = circle[int(np.argmax(angles))], circle[int(np.argmin(angles))]
    frontier = (tuple(project(left, top)[:2]), tuple(project(left, bottom)[:2]))
    epipole2 = finite_epipole(e2, CENTRE)
    mask = mask_from_frontier(frontier, f, epipole2, CENTRE, 1)
    assert mask is not None
    assert mask.problem() is None
    target2 = project(right, centre)
    keep = mask_keep(mask, 0, 0, 128, 128, (target2[0], target2[1]))
    assert keep[round(target2[1]), round(target2[0])] == 1
    above = project(right, centre + np.array([0.0, -0.12, 0.0]))
    assert keep[round(above[1]), round(above[0])] == 0
