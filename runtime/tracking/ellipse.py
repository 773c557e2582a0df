"""Image ellipse from the moments a vision chip sends (``docs/tracking-math.md`` sections 1-3).

Two functions run on every frame of both cameras, so they are written in
plain Python on scalars (no numpy in the hot path):

* :func:`ellipse_from_moments`: raw moments ``m_ij`` (pixels) -> :class:`Ellipse`
  in pixels, by the eigenvalue form of ``docs/tracking-math.md`` section 2 (well defined at every
  orientation, unlike the reference paper's ``cos 2 theta`` formula that is singular at
  +-45 degrees).
* :func:`normalise_ellipse`: the same ellipse in normalised camera
  coordinates ``x = K^-1 [u, v, 1]``, transforming the second moments with
  the affine part of ``K^-1`` (``docs/tracking-math.md`` section 3), so skew and ``fx != fy`` are exact.

Conventions: ``u`` = column, ``v`` = row, origin at the top-left pixel's
centre; ``theta`` is the angle of the major axis measured from ``+u``
towards ``+v`` (clockwise on screen, since ``v`` points down), in
``(-pi/2, pi/2]``.

The *shape matrix* of an ellipse with semi-axes ``a >= b`` and orientation
``theta`` is ``E = R(theta) diag(a^2, b^2) R(theta)^T``: its boundary is
``{p : (p - c)^T E^-1 (p - c) = 1}``. For a filled (uniform) ellipse the
covariance of the pixel positions is ``E / 4``, hence ``a = 2 sqrt(lambda1)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers.types import Moments

__all__ = ["ROUND_RTOL", "Ellipse", "ellipse_from_moments", "normalise_ellipse"]

#: Relative tolerance below which an ellipse counts as round (orientation
#: undefined): ``(lambda1 - lambda2) / (lambda1 + lambda2) <= ROUND_RTOL``,
#: i.e. ``(a^2 - b^2) / (a^2 + b^2)``, which is about ``a / b - 1`` for a
#: nearly round ellipse.  1e-6 only catches numerically round ellipses (a
#: digitised circle has mu20 == mu02 and mu11 == 0 exactly); anything
#: rounder than the moment noise still gets an orientation that is noise,
#: callers who know their noise level pass a larger ``round_rtol``.
ROUND_RTOL = 1e-6

_HALF_PI = 0.5 * math.pi


class Ellipse(NamedTuple):
    """An image ellipse.

    In pixels when it comes from :func:`ellipse_from_moments`; in normalised
    camera coordinates (``f = 1``, dimensionless) after :func:`normalise_ellipse`.
    """

    u: float  # centroid, column (pixels) or normalised x
    v: float  # centroid, row (pixels) or normalised y
    a: float  # semi-major axis, a >= b >= 0 (a filled ellipse with these axes has the same moments)
    b: float  # semi-minor axis; 0 for a line-like blob
    theta: float  # major-axis angle from +u towards +v, rad, in (-pi/2, pi/2]; 0.0 when not oriented
    area: float  # m00 (pixel count, or grey-level sum); scaled by det(A) when normalised
    oriented: bool  # False when a ~= b (see ROUND_RTOL): theta is then meaningless and set to 0.0


def _from_shape(
    u: float, v: float, e00: float, e01: float, e11: float, area: float, round_rtol: float
) -> Ellipse:
    """Ellipse from a centre and a symmetric 2x2 shape matrix ``[[e00, e01], [e01, e11]]``."""
    half_sum = 0.5 * (e00 + e11)
    half_diff = 0.5 * (e00 - e11)
    # sqrt(((e00 - e11)/2)^2 + e01^2) without overflow or underflow.
    disc = math.hypot(half_diff, e01)
    l1 = half_sum + disc
    l2 = half_sum - disc
    a = math.sqrt(l1) if l1 > 0.0 else 0.0
    # lambda2 <= 0: a line-like blob (all pixels on one line, or rounding made
    # a tiny negative): the minor axis is zero, the orientation is still good.
    b = math.sqrt(l2) if l2 > 0.0 else 0.0
    if disc <= round_rtol * half_sum or l1 <= 0.0:
        # Round (or a single point): any direction is an eigenvector.
        return Ellipse(u, v, a, b, 0.0, area, False)
    # atan2 needs no cos(2 theta) denominator: exact at +-45 degrees too.
    theta = 0.5 * math.atan2(2.0 * e01, e00 - e11)
    if theta <= -_HALF_PI:  # atan2(-0.0, x < 0) = -pi: keep the range half-open
        theta += math.pi
    return Ellipse(u, v, a, b, theta, area, True)


def ellipse_from_moments(m: Moments, *, round_rtol: float = ROUND_RTOL) -> Ellipse | None:
    """The ellipse with the same moments of order 0 to 2 as the blob (``docs/tracking-math.md`` section 2).

    ``m`` holds raw moments in pixels: Python ints from the chip (floats work
    too).  Not numpy fixed-width ints: ``m20 * m00`` needs up to 59 bits for an
    8-bit grey 128 x 128 image and would wrap silently in ``uint32``.
    Returns ``None`` when ``m00 <= 0`` (no target, or a corrupted record).
    Result in pixels: centroid ``(m10/m00, m01/m00)``, ``a = 2 sqrt(lambda1)``,
    ``b = 2 sqrt(max(lambda2, 0))`` with ``lambda`` the eigenvalues of the
    covariance ``mu / m00``, ``theta = atan2(2 mu11, mu20 - mu02) / 2``.
    ``oriented`` is False (and ``theta`` 0.0) when the blob is round within
    ``round_rtol`` (see :data:`ROUND_RTOL`).
    """
    m00, m10, m01, m20, m11, m02 = m
    if not m00 > 0:  # also rejects NaN
        return None
    # Central moments times m00: m00*m20 - m10^2 = m00 * mu20.  With the chip's
    # integers this difference is exact (Python ints), so there is no
    # cancellation even for a small blob far from the origin.
    c20 = m20 * m00 - m10 * m10
    c02 = m02 * m00 - m01 * m01
    c11 = m11 * m00 - m10 * m01
    inv = 1.0 / m00
    # Shape matrix E = 4 * covariance = 4 * c / m00^2.
    s = 4.0 * inv * inv
    return _from_shape(m10 * inv, m01 * inv, c20 * s, c11 * s, c02 * s, float(m00), round_rtol)


def normalise_ellipse(
    e: Ellipse, k_inv: NDArray[np.float64] | Sequence[Sequence[float]], *, round_rtol: float = ROUND_RTOL
) -> Ellipse:
    """``e`` (pixels) expressed in normalised camera coordinates ``x = K^-1 [u, v, 1]``.

    ``k_inv`` is the 3x3 inverse of the intrinsic matrix (a numpy array, or
    nested sequences), last row ``[0, 0, 1]`` as for any pinhole ``K``; only
    its top two rows are read.  With ``A`` the top-left 2x2 block, the
    shape (second-moment) matrix transforms exactly as ``E' = A E A^T``: this
    is done on the matrix, not by scaling ``a`` and ``b``, so skew and
    ``fx != fy`` (which turn and stretch the ellipse) are right.  The result
    has ``u, v`` = normalised ``x, y`` of the centroid, ``a, b`` in the
    same dimensionless units (``a_px / f`` for square pixels),
    ``area * |det A|``, and its orientation recomputed (``oriented`` again
    by ``round_rtol``).  Lens distortion is not handled here.
    """
    rows = k_inv.tolist() if hasattr(k_inv, "tolist") else k_inv
    (p00, p01, p02), (p10, p11, p12) = rows[0], rows[1]
    u, v, a, b = e.u, e.v, e.a, e.b
    x = p00 * u + p01 * v + p02
    y = p10 * u + p11 * v + p12
    # Shape matrix of e.  An unoriented e has theta = 0 and a ~= b, so
    # diag(a^2, b^2) is right to within round_rtol.
    c = math.cos(e.theta)
    s = math.sin(e.theta)
    a2 = a * a
    b2 = b * b
    e00 = a2 * c * c + b2 * s * s
    e11 = a2 * s * s + b2 * c * c
    e01 = (a2 - b2) * c * s
    # A E A^T written out.
    t00 = p00 * e00 + p01 * e01  # (A E) row 0
    t01 = p00 * e01 + p01 * e11
    t10 = p10 * e00 + p11 * e01  # (A E) row 1
    t11 = p10 * e01 + p11 * e11
    f00 = t00 * p00 + t01 * p01
    f01 = t00 * p10 + t01 * p11
    f11 = t10 * p10 + t11 * p11
    det = abs(p00 * p11 - p01 * p10)
    return _from_shape(x, y, f00, f01, f11, e.area * det, round_rtol)
