"""A prolate spheroid from its two image ellipses (``docs/tracking-math.md`` sections 4-5).

Model: weak perspective.  Every point of the target is imaged as if it were
at the depth ``Tz`` of the centre, so in normalised coordinates (``f = 1``)
the image of a spheroid with centre ``C = (Tx, Ty, Tz)`` and shape matrix
``S = R diag(as^2, bs^2, bs^2) R^T`` (camera frame) is the ellipse centred at
``(Tx, Ty) / Tz`` with shape matrix ``S[:2, :2] / Tz^2``.  Writing
``R = Rz(theta_z) Ry(theta_y) Rx(theta_x)`` that gives ``theta_e = theta_z
(mod pi)``, ``be = bs / Tz`` and ``ae^2 = (as^2 cos^2 theta_y + bs^2 sin^2
theta_y) / Tz^2``.

Geometry of the two-view step, used below to explain the degenerate cases:
the image ellipse of view ``i`` says that the symmetry axis lies in the
*interpretation plane* spanned by camera ``i``'s optical axis and the image
major axis, with unit normal ``N_i = Rz(theta_z_i) e_y`` (camera ``i``).  The
axis is the intersection of the two planes.  With ``M = Rz(theta_z2)^T R_b
Rz(theta_z1)`` (columns ``n, o, a``), ``o_2 = N_1 . N_2`` in a common frame,
so ``hypot(n_2, a_2)`` (0-based ``n[1], a[1]`` in the code) is the sine of
the angle between the planes: it is the conditioning of the axis estimate.
It is at most about the angle between the optical axes (vergence), so
*parallel cameras cannot see theta_y at all under weak perspective*
(both images of the axis have the same direction).

Everything is plain Python floats inside (this runs every cycle); ``r_b``
and ``t_b`` are read once from numpy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from runtime.tracking.ellipse import Ellipse

__all__ = ["MIN_PLANE_SIN", "MIN_RAY_SIN2", "SpheroidEstimate", "estimate_spheroid", "wrap_half_pi"]

#: Rays whose directions make an angle with ``sin^2 < MIN_RAY_SIN2`` count as
#: parallel (the 2x2 normal equations are singular): target on the baseline,
#: or so far away that the depth is unobservable.  1e-12 is an angle of
#: 1 microradian; the rig's real vergence is tens of milliradians.
MIN_RAY_SIN2 = 1e-12

#: The two interpretation planes (see the module docstring) must make an
#: angle with ``sin >= MIN_PLANE_SIN``, else the axis direction is undefined.
MIN_PLANE_SIN = 1e-6

_HALF_PI = 0.5 * math.pi


class SpheroidEstimate(NamedTuple):
    """The target's pose and size from one stereo pair of ellipses."""

    position_cam1: NDArray[np.float64]  # centre, camera-1 frame, m, shape (3,)
    depths: tuple[float, float]  # (Tz1, Tz2): depth of the centre along each camera's z axis, m
    ray_gap: float  # closest-approach distance of the two centroid rays, m (quality figure)
    theta_z: tuple[float, float]  # per view, rad, in (-pi/2, pi/2]: image angle of the axis
    theta_y: tuple[float, float]  # per view, rad, in (-pi/2, pi/2]: axis' tilt out of the image plane
    semi_axes: tuple[float, float]  # (as, bs), m; as along the symmetry axis
    axis_cam1: NDArray[np.float64]  # unit vector along the symmetry axis, camera-1 frame (sign meaningless)
    ray_sin2: float  # sin^2 of the angle between the two centroid rays: the depths' conditioning


def wrap_half_pi(angle: float) -> float:
    """``angle`` modulo pi, into ``(-pi/2, pi/2]`` (angles of lines, not of vectors)."""
    if angle > _HALF_PI:
        return angle - math.pi
    if angle <= -_HALF_PI:
        return angle + math.pi
    return angle


def estimate_spheroid(
    e1: Ellipse,
    e2: Ellipse,
    r_b: NDArray[np.float64] | Sequence[Sequence[float]],
    t_b: NDArray[np.float64] | Sequence[float],
    *,
    min_ray_sin2: float = MIN_RAY_SIN2,
    min_plane_sin: float = MIN_PLANE_SIN,
    min_vergence_ratio: float = 0.0,
) -> SpheroidEstimate | None:
    """Centre, axis and semi-axes of a prolate spheroid seen in two views.

    ``e1``, ``e2``: the image ellipses in *normalised* coordinates (see
    :func:`runtime.tracking.ellipse.normalise_ellipse`).  ``(r_b, t_b)``:
    camera 1 -> camera 2, ``X2 = r_b @ X1 + t_b`` (3x3 and shape (3,), m).

    Steps (``docs/tracking-math.md`` section 5): with ``q_i = [u_i, v_i, 1]``, solve
    ``[r_b q1, -q2] [Tz1, Tz2]^T = -t_b`` by least squares (closed-form 2x2
    normal equations); the residual norm is ``ray_gap`` and the position is
    the midpoint of the rays' closest approach.  ``bs`` is the mean of
    ``be_i Tz_i``; ``theta_y`` per view from ``M``; ``as^2`` from each view,
    fused with weights ``cos^2 theta_y_i`` (a view along the axis tells
    nothing about ``as``): ``as^2 = sum((ae_i Tz_i)^2 - bs^2 sin^2 theta_y_i)
    / sum(cos^2 theta_y_i)``, clamped at 0 before the square root (noise can
    make it negative; it is not clamped to ``bs``, so ``as < bs`` stays
    visible).  ``theta_y`` is reduced modulo pi (the axis is a line), so
    it may differ from a true ``theta_y`` by its sign together with
    ``theta_z +- pi``: compare axes, not angles.

    An unoriented ellipse (round image: that camera looks along the axis)
    gets the ``theta_z`` that makes its interpretation plane perpendicular
    to the other view's, so the axis comes out as the direction in the other
    view's plane closest to this camera's line of sight (exact when the
    camera looks exactly along the axis); ``theta_z`` reports that choice.

    Returns ``None`` (degenerate input) when:

    * the optical axes converge less than ``min_vergence_ratio`` (0, the default: never
      checked) times the two centroid rays do (sines of the angles): the weak-perspective
      model sees each view along its optical axis, so with heads that do not look at the
      target (parallel heads, or one held at its limit while the other follows) its error
      swamps what the two views tell of the axis.  Parallel optical axes give both images of
      the axis the same direction, and the small differences perspective adds a solution
      that is noise: semi-axes of kilometres, and a perspective correction built on them
      moved the position by decimetres in the mock rig.  Heads that track the target have a
      ratio of 1 (0.82 at least over the mock rig's scenarios);
    * the rays are parallel, ``sin^2(angle) < min_ray_sin2``: the target is on
      the baseline (both cameras see it in the same direction) or at
      infinity; the depths are unobservable;
    * a depth is not positive: the rays meet behind a camera (wrong
      association, bad calibration);
    * the interpretation planes coincide, ``hypot(n_2, a_2) < min_plane_sin``
      (``docs/tracking-math.md`` section 5: ``hypot(n_2, a_2) ~= 0``, not ``a_2 ~= 0``;
      ``a_2`` alone vanishing is *not* degenerate: it means the axis lies along camera 1's line of sight and
      ``theta_y1 = +-pi/2`` comes out right): the axis lies in the common
      plane, e.g. parallel cameras, or an axis in the epipolar plane;
    * both ellipses are unoriented (round in both views), or one is and the
      other camera's plane is perpendicular to its line of sight: no
      direction information;
    * both views look along the axis (``sum cos^2 theta_y < 1e-12``): ``as``
      is unobservable.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r_b.tolist() if hasattr(r_b, "tolist") else r_b
    tx, ty, tz = t_b.tolist() if hasattr(t_b, "tolist") else t_b
    u1, v1 = e1.u, e1.v
    u2, v2 = e2.u, e2.v

    # --- depths: least squares [p, -q2] [Tz1, Tz2]^T = -T_b, p = R_b q1 ---
    p0 = r00 * u1 + r01 * v1 + r02
    p1 = r10 * u1 + r11 * v1 + r12
    p2 = r20 * u1 + r21 * v1 + r22
    pp = p0 * p0 + p1 * p1 + p2 * p2
    qq = u2 * u2 + v2 * v2 + 1.0
    pq = p0 * u2 + p1 * v2 + p2
    pt = p0 * tx + p1 * ty + p2 * tz
    qt = u2 * tx + v2 * ty + tz
    # det = |p x q2|^2 = pp qq sin^2(angle between the rays).
    det = pp * qq - pq * pq
    if not det >= min_ray_sin2 * pp * qq:  # `not >=` also rejects NaN input
        return None
    ray_sin2 = det / (pp * qq)
    # R_b e_z is camera 1's optical axis in camera 2: its sine with e_z is the optical axes'.
    if r02 * r02 + r12 * r12 < min_vergence_ratio * min_vergence_ratio * ray_sin2:
        return None
    tz1 = (pq * qt - qq * pt) / det
    tz2 = (pp * qt - pq * pt) / det
    if not (tz1 > 0.0 and tz2 > 0.0):
        return None
    # Residual g = p Tz1 + T_b - q2 Tz2 (camera-2 frame): the closest-approach vector.
    g0 = p0 * tz1 + tx - u2 * tz2
    g1 = p1 * tz1 + ty - v2 * tz2
    g2 = p2 * tz1 + tz - tz2
    ray_gap = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
    # Midpoint in camera 1: the ray-2 point is R_b^T (Tz2 q2 - T_b) = Tz1 q1 - R_b^T g.
    position = np.array(
        (
            tz1 * u1 - 0.5 * (r00 * g0 + r10 * g1 + r20 * g2),
            tz1 * v1 - 0.5 * (r01 * g0 + r11 * g1 + r21 * g2),
            tz1 - 0.5 * (r02 * g0 + r12 * g1 + r22 * g2),
        )
    )

    # --- image angles; choose one for a round image (see docstring) ---
    if e1.oriented:
        th_z1 = e1.theta
    elif e2.oriented:
        # N2 in camera 1 = R_b^T Rz(th_z2) e_y; N1 = Rz(th_z1) e_y must be along e_z x N2.
        c2, s2 = math.cos(e2.theta), math.sin(e2.theta)
        n2x = -r00 * s2 + r10 * c2
        n2y = -r01 * s2 + r11 * c2
        if math.hypot(n2x, n2y) < min_plane_sin:
            return None
        th_z1 = wrap_half_pi(math.atan2(n2y, n2x))
    else:
        return None
    cz1, sz1 = math.cos(th_z1), math.sin(th_z1)
    if e2.oriented:
        th_z2 = e2.theta
    else:
        # N1 in camera 2 = R_b Rz(th_z1) e_y; N2 must be along e_z x that.
        h0 = -r00 * sz1 + r01 * cz1
        h1 = -r10 * sz1 + r11 * cz1
        if math.hypot(h0, h1) < min_plane_sin:
            return None
        th_z2 = wrap_half_pi(math.atan2(h1, h0))
    cz2, sz2 = math.cos(th_z2), math.sin(th_z2)

    # --- theta_y: M = Rz(th_z2)^T R_b Rz(th_z1); n = M e_x, a = M e_z ---
    w0 = r00 * cz1 + r01 * sz1  # R_b Rz(th_z1) e_x
    w1 = r10 * cz1 + r11 * sz1
    w2 = r20 * cz1 + r21 * sz1
    n0 = cz2 * w0 + sz2 * w1
    n1 = -sz2 * w0 + cz2 * w1
    n2 = w2
    a0 = cz2 * r02 + sz2 * r12  # Rz(th_z2)^T R_b e_z (Rz(th_z1) leaves e_z alone)
    a1 = -sz2 * r02 + cz2 * r12
    a2 = r22
    # M Ry(th_y1) e_x must have no y component: n1 cos - a1 sin = 0.
    if math.hypot(n1, a1) < min_plane_sin:
        return None
    th_y1 = wrap_half_pi(math.atan2(n1, a1))
    cy1, sy1 = math.cos(th_y1), math.sin(th_y1)
    # v = n cos - a sin = +-[cos th_y2, 0, -sin th_y2]
    vx = n0 * cy1 - a0 * sy1
    vz = n2 * cy1 - a2 * sy1
    th_y2 = wrap_half_pi(math.atan2(-vz, vx))
    cy2, sy2 = math.cos(th_y2), math.sin(th_y2)

    # --- semi-axes ---
    bs = 0.5 * (e1.b * tz1 + e2.b * tz2)
    bs2 = bs * bs
    w_sum = cy1 * cy1 + cy2 * cy2
    if w_sum < 1e-12:
        return None
    ae1 = e1.a * tz1
    ae2 = e2.a * tz2
    as2 = (ae1 * ae1 - bs2 * sy1 * sy1 + ae2 * ae2 - bs2 * sy2 * sy2) / w_sum
    a_s = math.sqrt(as2) if as2 > 0.0 else 0.0

    axis = np.array((cz1 * cy1, sz1 * cy1, -sy1))
    return SpheroidEstimate(
        position, (tz1, tz2), ray_gap, (th_z1, th_z2), (th_y1, th_y2), (a_s, bs), axis, ray_sin2
    )
