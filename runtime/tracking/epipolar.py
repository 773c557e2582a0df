"""Epipolar geometry of the two views and the 3D self-window masks built from it.

The host's share of 3D self-windowing (``docs/tracking-math.md`` section 9; the reference
paper's division of labour): from the two cameras' poses, the fundamental matrix and the
epipoles; from one board's frontier points, the two epipolar lines in the other board's
image, sent to it as an ``EpipolarMask``.

Conventions: pixel coordinates ``(u, v)`` of each board (origin at the top-left pixel's
centre), homogeneous ``x = (u, v, 1)``; ``(R, t)`` maps camera 1 to camera 2,
``X2 = R X1 + t`` (``drivers.geometry.relative_pose``), so

    F = K2^-T [t]x R K1^-1,        x2^T F x1 = 0,
    l2 = F x1  (a line a u + b v + c = 0 in image 2),   l1 = F^T x2,
    e1 = K1 (-R^T t)   (camera 2's centre seen by camera 1),   e2 = K2 t.

An epipole is a point of the projective plane; the wire carries it as a finite pixel
position.  When it lies further than ``MAX_EPIPOLE_PX`` from the image centre (near-parallel
cameras: it tends to infinity) it is moved in, along its direction, to that distance, and
each line is rebuilt through the moved epipole and the point of the true line nearest the
image centre.  Over the image the rebuilt line departs from the true one by at most
``half-diagonal^2 / MAX_EPIPOLE_PX`` px (~1e-2 px for 128 x 128), far below a pixel.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from drivers.types import EpipolarMask
from runtime.tracking.ellipse import Ellipse

Matrix = NDArray[np.float64]
Point = tuple[float, float]
Line = tuple[float, float, float]

#: Epipoles further than this from the image centre are moved in to it (module docstring), px.
MAX_EPIPOLE_PX = 1.0e6


def fundamental_matrix(k1_inv: Matrix, k2_inv: Matrix, r_b: Matrix, t_b: Matrix) -> Matrix:
    """``F = K2^-T [t]x R K1^-1``, with ``x2^T F x1 = 0`` for the two images of one point."""
    tx = np.array([[0.0, -t_b[2], t_b[1]], [t_b[2], 0.0, -t_b[0]], [-t_b[1], t_b[0], 0.0]])
    return k2_inv.T @ tx @ r_b @ k1_inv


def epipoles(k1: Matrix, k2: Matrix, r_b: Matrix, t_b: Matrix) -> tuple[Matrix, Matrix]:
    """Homogeneous epipoles ``(e1, e2)``: ``F e1 = 0`` and ``F^T e2 = 0``."""
    return k1 @ (-(r_b.T @ t_b)), k2 @ t_b


def finite_epipole(e: Matrix, centre: Point) -> Point:
    """The epipole ``e`` (homogeneous) as a pixel position, at most ``MAX_EPIPOLE_PX`` from ``centre``.

    The direction of an epipole at infinity (``e[2] == 0``) is kept; its sign is immaterial,
    lines through it being lines through the point at infinity.
    """
    cu, cv = centre
    w = float(e[2])
    du, dv = float(e[0]) - cu * w, float(e[1]) - cv * w  # e - w * centre
    if du == 0.0 and dv == 0.0:
        return centre
    if abs(w) * MAX_EPIPOLE_PX >= math.hypot(du, dv):
        return float(e[0]) / w, float(e[1]) / w
    scale = MAX_EPIPOLE_PX / math.hypot(du, dv) * (1.0 if w >= 0.0 else -1.0)
    return cu + du * scale, cv + dv * scale


def line_through(epipole: Point, line: Matrix, centre: Point) -> Line:
    """The line through ``epipole`` and the point of ``line`` nearest ``centre``.

    ``line`` itself when ``epipole`` lies on it (the true epipole); the rebuilt line of the
    module docstring when the epipole was moved in.
    """
    a, b, c = float(line[0]), float(line[1]), float(line[2])
    norm2 = a * a + b * b
    if norm2 == 0.0:
        raise ValueError("not a line: a = b = 0")
    cu, cv = centre
    k = (a * cu + b * cv + c) / norm2
    pu, pv = cu - k * a, cv - k * b  # the foot of the perpendicular from centre
    eu, ev = epipole
    # cross((eu, ev, 1), (pu, pv, 1))
    la, lb = ev - pv, pu - eu
    if la == 0.0 and lb == 0.0:  # the epipole is that foot: keep the line's direction
        return a, b, -(a * eu + b * ev)
    return la, lb, eu * pv - ev * pu


def ellipse_tangent_points(ellipse: Ellipse, point: Point) -> tuple[Point, Point] | None:
    """The two points where the lines through ``point`` touch ``ellipse`` (same pixel frame).

    The host's stand-in for a board's frontier points before the board knows its epipole
    (``docs/tracking-math.md`` section 9 step 2 on the ellipse of the moments instead of the
    pixels).  None when ``point`` lies on or inside the ellipse: no tangent exists.
    """
    c, s = math.cos(ellipse.theta), math.sin(ellipse.theta)
    du, dv = point[0] - ellipse.u, point[1] - ellipse.v
    a = ellipse.a
    b = max(ellipse.b, 1e-9 * max(a, 1.0))  # a line-like blob: a very thin ellipse
    # The point in the frame where the ellipse is the unit circle.
    qx, qy = (c * du + s * dv) / a, (-s * du + c * dv) / b
    d = math.hypot(qx, qy)
    if d <= 1.0:
        return None
    phi, spread = math.atan2(qy, qx), math.acos(1.0 / d)
    points = []
    for angle in (phi + spread, phi - spread):
        x, y = a * math.cos(angle), b * math.sin(angle)
        points.append((ellipse.u + c * x - s * y, ellipse.v + s * x + c * y))
    return points[0], points[1]


def mask_from_frontier(
    frontier: tuple[Point, Point],
    to_other: Matrix,
    epipole: Point,
    centre: Point,
    dilation_px: int,
) -> EpipolarMask | None:
    """The mask of the other board: the epipolar lines of one board's two frontier points.

    ``to_other`` maps this image's points to lines in the other image (``F`` from image 1,
    ``F^T`` from image 2); ``epipole`` and ``centre`` are the other image's.  None when a
    frontier point maps to no line (it is this image's epipole).
    """
    lines = []
    for u, v in frontier:
        line = to_other @ np.array([u, v, 1.0])
        if line[0] == 0.0 and line[1] == 0.0:
            return None
        lines.append(line_through(epipole, line, centre))
    return EpipolarMask(epipole, lines[0], lines[1], dilation_px)
