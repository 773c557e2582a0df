"""Ellipse from moments and its normalisation (``docs/tracking-math.md`` sections 2-3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.geometry import CameraIntrinsics
from drivers.types import Moments
from runtime.tracking.ellipse import Ellipse, ellipse_from_moments, normalise_ellipse


def filled_ellipse_moments(u0: float, v0: float, a: float, b: float, theta: float) -> Moments:
    """Exact raw moments of a uniform filled ellipse (``docs/tracking-math.md`` section 2), as floats."""
    m00 = math.pi * a * b
    c, s = math.cos(theta), math.sin(theta)
    mu20 = m00 / 4 * (a * a * c * c + b * b * s * s)
    mu02 = m00 / 4 * (a * a * s * s + b * b * c * c)
    mu11 = m00 / 8 * (a * a - b * b) * math.sin(2 * theta)
    return Moments(m00, m00 * u0, m00 * v0, mu20 + m00 * u0 * u0, mu11 + m00 * u0 * v0, mu02 + m00 * v0 * v0)


def raster_moments(img: np.ndarray) -> Moments:
    """Integer moments of a 0/1 image, u = column, v = row (``docs/tracking-math.md`` section 1)."""
    v, u = np.nonzero(img)
    u = u.astype(np.int64)
    v = v.astype(np.int64)
    return Moments(
        len(u),
        int(u.sum()),
        int(v.sum()),
        int((u * u).sum()),
        int((u * v).sum()),
        int((v * v).sum()),
    )


def line_angle_diff(t1: float, t2: float) -> float:
    """Distance between two line orientations (modulo pi)."""
    d = (t1 - t2) % math.pi
    return min(d, math.pi - d)


@pytest.mark.parametrize(
    "theta",
    [0.0, 0.3, math.pi / 4, -math.pi / 4, math.pi / 4 + 1e-12, -math.pi / 4 - 1e-12, 1.2, -1.2, math.pi / 2],
)
def test_exact_moments_recover_the_ellipse(theta: float) -> None:
    # +-45 degrees is where the reference paper's cos(2 theta) formula divides by zero.
    e = ellipse_from_moments(filled_ellipse_moments(64.3, 40.7, 12.0, 5.0, theta))
    assert e is not None
    assert e.oriented
    assert e.u == pytest.approx(64.3, rel=1e-12)
    assert e.v == pytest.approx(40.7, rel=1e-12)
    assert e.a == pytest.approx(12.0, rel=1e-9)
    assert e.b == pytest.approx(5.0, rel=1e-9)
    assert e.area == pytest.approx(math.pi * 60.0, rel=1e-12)
    assert -math.pi / 2 < e.theta <= math.pi / 2
    assert line_angle_diff(e.theta, theta) < 1e-9


def test_theta_range_is_half_open() -> None:
    # A vertical ellipse: 2 mu11 = 0 and mu20 - mu02 < 0.  Both -0.0 and 0.0 for mu11
    # must give +pi/2, never -pi/2.
    m = Moments(100.0, 0.0, 0.0, 100.0, -0.0, 400.0)
    e = ellipse_from_moments(m)
    assert e is not None and e.theta == math.pi / 2
    e = ellipse_from_moments(m._replace(m11=0.0))
    assert e is not None and e.theta == math.pi / 2


@given(
    u0=st.floats(0.0, 127.0),
    v0=st.floats(0.0, 127.0),
    b=st.floats(0.5, 40.0),
    ratio=st.floats(1.01, 20.0),
    theta=st.floats(-math.pi / 2, math.pi / 2, exclude_min=True),
)
def test_exact_moments_property(u0: float, v0: float, b: float, ratio: float, theta: float) -> None:
    a = b * ratio
    e = ellipse_from_moments(filled_ellipse_moments(u0, v0, a, b, theta))
    assert e is not None and e.oriented
    assert e.a == pytest.approx(a, rel=1e-9)
    assert e.b == pytest.approx(b, rel=1e-7)
    assert abs(e.u - u0) < 1e-9 and abs(e.v - v0) < 1e-9
    # Float raw moments lose ~eps * (u0^2 + v0^2) / b^2 of the central moments to
    # cancellation (the chip's integer moments do not), and theta amplifies that by
    # (a^2 + b^2) / (a^2 - b^2).
    cond = (1 + (u0 * u0 + v0 * v0) / (b * b)) * (a * a + b * b) / (a * a - b * b)
    assert line_angle_diff(e.theta, theta) < 1e-14 * cond + 1e-12
    assert -math.pi / 2 < e.theta <= math.pi / 2


def test_no_target_is_none() -> None:
    assert ellipse_from_moments(Moments(0, 0, 0, 0, 0, 0)) is None
    assert ellipse_from_moments(Moments(-1, 0, 0, 0, 0, 0)) is None
    assert ellipse_from_moments(Moments(float("nan"), 0, 0, 0, 0, 0)) is None


def test_round_blob_is_not_oriented() -> None:
    e = ellipse_from_moments(filled_ellipse_moments(30.0, 20.0, 7.0, 7.0, 0.7))
    assert e is not None
    assert not e.oriented and e.theta == 0.0
    assert e.a == pytest.approx(7.0, rel=1e-9) and e.b == pytest.approx(7.0, rel=1e-9)
    # Just outside the tolerance it is oriented again.
    e = ellipse_from_moments(filled_ellipse_moments(30.0, 20.0, 7.0 * (1 + 1e-4), 7.0, 0.7))
    assert e is not None and e.oriented and line_angle_diff(e.theta, 0.7) < 1e-6
    # A caller with noisy moments can widen the tolerance.
    e = ellipse_from_moments(filled_ellipse_moments(30.0, 20.0, 7.07, 7.0, 0.7), round_rtol=0.02)
    assert e is not None and not e.oriented


def test_single_pixel_is_a_point() -> None:
    e = ellipse_from_moments(Moments(1, 5, 9, 25, 45, 81))
    assert e == Ellipse(5.0, 9.0, 0.0, 0.0, 0.0, 1.0, False)


def test_digitised_circle_is_exactly_round() -> None:
    vv, uu = np.mgrid[0:128, 0:128]
    img = (uu - 60) ** 2 + (vv - 70) ** 2 <= 15**2
    e = ellipse_from_moments(raster_moments(img))
    assert e is not None and not e.oriented
    assert (e.u, e.v) == (60.0, 70.0)
    assert e.a == pytest.approx(15.0, rel=0.02)


def test_line_like_blob_has_zero_minor_axis() -> None:
    # A one-pixel-wide diagonal line: mu20 mu02 = mu11^2 exactly, lambda2 = 0.
    img = np.eye(128, dtype=bool)[10:50, 10:50]
    e = ellipse_from_moments(raster_moments(img))
    assert e is not None and e.oriented
    assert e.b == 0.0
    assert e.theta == pytest.approx(math.pi / 4, abs=1e-12)
    # Half-length of a uniform segment is sqrt(3) * std; the filled-ellipse a is 2 * std.
    n = 40
    std = math.sqrt(2 * (n * n - 1) / 12)
    assert e.a == pytest.approx(2 * std, rel=1e-12)
    # Rounding that makes lambda2 slightly negative still gives b = 0, not NaN.
    m00, c, s = 50.0, math.cos(0.3), math.sin(0.3)
    mu20, mu11, mu02 = m00 * 16 * c * c, m00 * 16 * c * s, m00 * 16 * s * s - 1e-9
    e = ellipse_from_moments(
        Moments(m00, m00 * 10, m00 * 10, mu20 + m00 * 100, mu11 + m00 * 100, mu02 + m00 * 100)
    )
    assert e is not None and e.b == 0.0 and line_angle_diff(e.theta, 0.3) < 1e-9


def test_integer_moments_far_from_origin_are_exact() -> None:
    # Small blob at the far corner: raw moments ~ 2^21, central ones tiny.  The
    # integer path subtracts exactly, so a shifted copy gives the same shape.
    vv, uu = np.mgrid[0:128, 0:128]
    blob = ((uu - 3) * 0.8 + (vv - 4) * 0.6) ** 2 / 9 + ((vv - 4) * 0.8 - (uu - 3) * 0.6) ** 2 / 2 <= 1
    shifted = np.roll(blob, (120, 120), axis=(0, 1))
    e0 = ellipse_from_moments(raster_moments(blob))
    e1 = ellipse_from_moments(raster_moments(shifted))
    assert e0 is not None and e1 is not None
    assert (e1.a, e1.b, e1.theta) == (e0.a, e0.b, e0.theta)
    assert (e1.u - e0.u, e1.v - e0.v) == (120.0, 120.0)


def test_rasterised_ellipse_is_close_to_the_true_one() -> None:
    a, b, theta, u0, v0 = 30.0, 12.0, 0.6, 63.2, 58.9
    vv, uu = np.mgrid[0:128, 0:128].astype(float)
    du, dv = uu - u0, vv - v0
    c, s = math.cos(theta), math.sin(theta)
    img = ((du * c + dv * s) / a) ** 2 + ((-du * s + dv * c) / b) ** 2 <= 1
    e = ellipse_from_moments(raster_moments(img))
    assert e is not None and e.oriented
    assert e.a == pytest.approx(a, rel=0.01)
    assert e.b == pytest.approx(b, rel=0.02)
    assert line_angle_diff(e.theta, theta) < 0.005
    assert abs(e.u - u0) < 0.1 and abs(e.v - v0) < 0.1


# --- normalisation ---


def boundary_points(e: Ellipse, n: int = 16) -> np.ndarray:
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    c, s = math.cos(e.theta), math.sin(e.theta)
    x = e.a * np.cos(t)
    y = e.b * np.sin(t)
    return np.stack([e.u + c * x - s * y, e.v + s * x + c * y], axis=1)


def on_boundary(e: Ellipse, pts: np.ndarray) -> np.ndarray:
    """(p - c)^T E^-1 (p - c) for each point: 1 on the boundary."""
    c, s = math.cos(e.theta), math.sin(e.theta)
    d = pts - np.array([e.u, e.v])
    x = d[:, 0] * c + d[:, 1] * s
    y = -d[:, 0] * s + d[:, 1] * c
    return (x / e.a) ** 2 + (y / e.b) ** 2


@pytest.mark.parametrize(
    "intr",
    [
        CameraIntrinsics(fx=200.0, fy=200.0, cx=63.5, cy=63.5),
        CameraIntrinsics(fx=210.0, fy=180.0, cx=60.0, cy=66.0),
        CameraIntrinsics(fx=210.0, fy=180.0, cx=60.0, cy=66.0, skew=25.0),
    ],
)
@pytest.mark.parametrize("theta", [0.0, math.pi / 4, -1.0, math.pi / 2])
def test_normalised_ellipse_is_the_image_of_the_pixel_ellipse(intr: CameraIntrinsics, theta: float) -> None:
    e = Ellipse(80.0, 30.0, 14.0, 6.0, theta, math.pi * 84.0, True)
    k_inv = intr.inverse_matrix()
    n = normalise_ellipse(e, k_inv)
    # Boundary points of the pixel ellipse, mapped by K^-1, lie on the normalised ellipse.
    pts = boundary_points(e, 24)
    mapped = (np.c_[pts, np.ones(len(pts))] @ k_inv.T)[:, :2]
    np.testing.assert_allclose(on_boundary(n, mapped), 1.0, rtol=1e-12)
    centre = k_inv @ [80.0, 30.0, 1.0]
    assert (n.u, n.v) == pytest.approx((centre[0], centre[1]), rel=1e-14)
    assert n.area == pytest.approx(e.area / (intr.fx * intr.fy), rel=1e-14)
    assert n.a >= n.b > 0 and -math.pi / 2 < n.theta <= math.pi / 2 and n.oriented
    # Area of the geometric ellipse scales by det A as well.
    assert n.a * n.b == pytest.approx(e.a * e.b / (intr.fx * intr.fy), rel=1e-12)


def test_square_pixels_scale_axes_and_keep_theta() -> None:
    intr = CameraIntrinsics(fx=250.0, fy=250.0, cx=64.0, cy=64.0)
    e = Ellipse(70.0, 50.0, 10.0, 4.0, 0.4, 125.0, True)
    n = normalise_ellipse(e, intr.inverse_matrix())
    assert n.a == pytest.approx(10.0 / 250, rel=1e-14)
    assert n.b == pytest.approx(4.0 / 250, rel=1e-14)
    assert n.theta == pytest.approx(0.4, rel=1e-13)
    assert (n.u, n.v) == pytest.approx((6.0 / 250, -14.0 / 250), rel=1e-14)
    # Nested lists work as well as numpy arrays.
    assert normalise_ellipse(e, intr.inverse_matrix().tolist()) == n


def test_round_pixel_ellipse_becomes_axis_aligned_with_unequal_focal_lengths() -> None:
    intr = CameraIntrinsics(fx=200.0, fy=100.0, cx=64.0, cy=64.0)
    e = Ellipse(64.0, 64.0, 10.0, 10.0, 0.0, math.pi * 100, False)
    n = normalise_ellipse(e, intr.inverse_matrix())
    # x is squeezed twice as much as y: the major axis is now along v.
    assert n.oriented and n.theta == pytest.approx(math.pi / 2)
    assert n.a == pytest.approx(0.1) and n.b == pytest.approx(0.05)
    # Square pixels keep a round ellipse round.
    n = normalise_ellipse(e, CameraIntrinsics(150.0, 150.0, 64.0, 64.0).inverse_matrix())
    assert not n.oriented and n.a == pytest.approx(10 / 150)


def test_moments_then_normalise_matches_normalised_moments() -> None:
    # Moments transform linearly: normalising the pixel ellipse equals building the
    # ellipse from moments taken in normalised coordinates.
    intr = CameraIntrinsics(fx=190.0, fy=205.0, cx=61.0, cy=67.0, skew=-12.0)
    k_inv = intr.inverse_matrix()
    e_px = ellipse_from_moments(filled_ellipse_moments(40.0, 90.0, 18.0, 7.0, -0.9))
    assert e_px is not None
    n = normalise_ellipse(e_px, k_inv)
    a_mat = k_inv[:2, :2]
    c, s = math.cos(-0.9), math.sin(-0.9)
    rot = np.array([[c, -s], [s, c]])
    shape = a_mat @ rot @ np.diag([18.0**2, 7.0**2]) @ rot.T @ a_mat.T
    evals, evecs = np.linalg.eigh(shape)
    assert n.a == pytest.approx(math.sqrt(evals[1]), rel=1e-12)
    assert n.b == pytest.approx(math.sqrt(evals[0]), rel=1e-12)
    assert line_angle_diff(n.theta, math.atan2(evecs[1, 1], evecs[0, 1])) < 1e-12
