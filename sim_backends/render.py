"""Exact rendering of ellipsoids into a thresholdable grey frame.

A pixel ``p = (u, v, 1)`` (u column, v row, centres at integers) shows the
object iff its viewing ray meets the ellipsoid ``(X - c)^T Q (X - c) <= 1``.

Derivation.  With the camera pose ``T_rig<-cam = (R, t)`` the ray is
``X(l) = t + l w``, ``w = B p``, ``B = R K^-1``, ``l > 0``.  Put ``o = t - c``;
then ``(o + l w)^T Q (o + l w) = 1`` is ``a l^2 + 2 b l + k = 0`` with
``a = w^T Q w``, ``b = w^T Q o``, ``k = o^T Q o - 1``.  It has a real root iff
``b^2 - a k >= 0``, i.e. ``w^T (Q o o^T Q - k Q) w >= 0``, a quadratic form
in ``p``:

    p^T C p >= 0,    C = B^T (Q o o^T Q - k Q) B.

With the camera outside (``k > 0``) both roots have the sign of ``-b``, so a
hit in front of the camera also needs ``b < 0``, a linear condition
``f . p < 0`` with ``f = B^T Q o``: it selects the forward nappe of the cone.
With the camera inside (``k <= 0``) every ray hits.

When the ellipsoid lies wholly in front of the camera the conic is an
ellipse (upper-left 2x2 block of ``C`` negative definite).  Its bounding box
follows from the dual conic ``C* = adj(C)``: the vertical line ``u = u0``,
``l = (1, 0, -u0)``, is tangent iff ``l^T C* l = 0``, a quadratic in ``u0``
(likewise for rows).  Only the integer pixels inside the box are evaluated.
Any other case (hyperbola, parabola: the object reaches behind the image
plane through the camera centre) is evaluated on the whole frame.  Both
paths use the same inequalities, so the result is exact up to the rounding
of pixels whose ray is tangent to the surface.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from drivers.geometry import CameraIntrinsics, Pose

Matrix = NDArray[np.float64]

# Widen the analytic box by this much (px) so that rounding in the tangent
# solve can never cut off a pixel; pixels inside are tested exactly anyway.
_BOX_MARGIN_PX = 1e-6


def sphere_shape(radius: float) -> Matrix:
    """``Q`` of a sphere of ``radius`` (m): ``X^T Q X <= 1``."""
    return np.eye(3) / (radius * radius)


def ray_basis(inverse_intrinsics: Matrix, camera: Pose) -> Matrix:
    """``[R K^-1 | t]`` (3 x 4): the ray of pixel ``p`` is ``X(l) = t + l (R K^-1) p`` in the rig frame."""
    rays = np.empty((3, 4))
    rays[:, :3] = camera.rotation @ inverse_intrinsics
    rays[:, 3] = camera.translation
    return rays


def _conic_terms(
    rays: Matrix, centre: Matrix, shape: Matrix, shift: Matrix | None = None
) -> tuple[tuple[float, float, float, float, float, float], tuple[float, float, float]] | None:
    """``((c00, c01, c02, c11, c12, c22), f)`` of ``C`` and ``f``, or None if the camera is inside.

    One Gram matrix does it: with ``E = [B | o]`` (3 x 4), ``E^T Q E`` holds
    ``B^T Q B``, ``f = B^T Q o`` and ``o^T Q o``, and
    ``C = B^T (Q o o^T Q - k Q) B = f f^T - k B^T Q B``.

    ``shift``: a 3 x 4 scratch array whose first three columns are zero, or None.
    """
    if shift is None:
        shift = np.zeros((3, 4))
    # E = rays - [0 | centre] in one subtraction: x - (+0.0) is x exactly, signed zeros included.
    shift[:, 3] = centre
    e = rays - shift
    g = (e.T @ shape @ e).tolist()
    k = g[3][3] - 1.0
    if k <= 0.0:
        return None
    f0, f1, f2 = g[0][3], g[1][3], g[2][3]
    g0, g1, g2 = g[0], g[1], g[2]
    c = (
        f0 * f0 - k * g0[0],
        f0 * f1 - k * g0[1],
        f0 * f2 - k * g0[2],
        f1 * f1 - k * g1[1],
        f1 * f2 - k * g1[2],
        f2 * f2 - k * g2[2],
    )
    return c, (f0, f1, f2)


def image_conic(
    inverse_intrinsics: Matrix, camera: Pose, centre: Matrix, shape: Matrix
) -> tuple[Matrix, Matrix] | None:
    """``(C, f)`` such that pixel ``p`` shows the ellipsoid iff ``p^T C p >= 0`` and ``f . p < 0``.

    Returns None when the camera centre is inside (or on) the ellipsoid, in
    which case every pixel shows it.  ``camera`` is ``T_rig<-cam``; ``centre``
    (m) and ``shape`` (``Q``, 1/m^2) are in the rig frame.
    """
    terms = _conic_terms(ray_basis(inverse_intrinsics, camera), np.asarray(centre, dtype=float), shape)
    if terms is None:
        return None
    (c00, c01, c02, c11, c12, c22), f = terms
    conic = np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]])
    return conic, np.array(f)


def conic_bounding_box(
    conic: Matrix | tuple[float, float, float, float, float, float],
) -> tuple[float, float, float, float] | None:
    """``(u_min, u_max, v_min, v_max)`` of the ellipse ``p^T C p >= 0``, px; None if not a bounded ellipse.

    ``conic`` is ``C`` (3 x 3) or its entries ``(c00, c01, c02, c11, c12, c22)``.
    Also None for an empty ellipse (no real point).
    """
    if isinstance(conic, np.ndarray):
        c = conic.tolist()
        c00, c01, c02, c11, c12, c22 = c[0][0], c[0][1], c[0][2], c[1][1], c[1][2], c[2][2]
    else:
        c00, c01, c02, c11, c12, c22 = conic
    # Adjugate entries (the dual conic up to scale): only these five are needed.
    a00 = c11 * c22 - c12 * c12
    a11 = c00 * c22 - c02 * c02
    a22 = c00 * c11 - c01 * c01
    a02 = c01 * c12 - c02 * c11
    a12 = c01 * c02 - c00 * c12
    if not (c00 < 0.0 and a22 > 0.0):
        return None
    du = a02 * a02 - a00 * a22
    dv = a12 * a12 - a11 * a22
    if du < 0.0 or dv < 0.0:
        return None
    su, sv = math.sqrt(du), math.sqrt(dv)
    return (a02 - su) / a22, (a02 + su) / a22, (a12 - sv) / a22, (a12 + sv) / a22


class FrameRenderer:
    """Renders ellipsoids seen by one camera as a uint8 frame (height x width).

    Pixels showing any of the ellipsoids get ``object_level``, the others
    ``background_level``.  The objects are a union: an obstacle in front of
    the target has the same grey level as the target, which is the hard
    case for a threshold-based tracker.
    """

    def __init__(self, intrinsics: CameraIntrinsics, object_level: int, background_level: int) -> None:
        self.intrinsics = intrinsics
        self.object_level = object_level
        self.background_level = background_level
        self.inverse_intrinsics = intrinsics.inverse_matrix()
        u = np.arange(intrinsics.width, dtype=np.float64)
        v = np.arange(intrinsics.height, dtype=np.float64)
        # p^T C p = sum_ij a_ij v^i u^j (i, j in 0..2): a (rows x 3) . A (3 x 3) . (3 x columns)
        # product, so a whole box costs two small matrix products instead of a dozen ufunc passes.
        self._row_powers = np.stack([np.ones_like(v), v, v * v], axis=1)
        self._column_powers = np.stack([np.ones_like(u), u, u * u], axis=0)
        self._coefficients = np.zeros((3, 3))
        self._shift = np.zeros((3, 4))  # _conic_terms' scratch

    def render(self, camera: Pose, objects: Iterable[tuple[Matrix, Matrix]]) -> NDArray[np.uint8]:
        """A new frame showing each ``(centre, Q)`` of ``objects`` (rig frame, m) from ``camera``."""
        return self.render_rays(ray_basis(self.inverse_intrinsics, camera), objects)

    def render_rays(
        self,
        rays: Matrix,
        objects: Iterable[tuple[Matrix, Matrix]],
        out: NDArray[np.uint8] | None = None,
    ) -> NDArray[np.uint8]:
        """``render`` for a camera given as its ``ray_basis`` ``[R K^-1 | t]`` (3 x 4).

        With ``out`` (uint8, height x width, C-contiguous) the frame is drawn into it and it is
        returned: a caller rendering every frame reuses one buffer instead of allocating.
        """
        width, height = self.intrinsics.width, self.intrinsics.height
        if out is None:
            image = np.full((height, width), self.background_level, dtype=np.uint8)
        else:
            image = out
            image.fill(self.background_level)
        for centre, shape in objects:
            terms = _conic_terms(rays, centre, shape, self._shift)
            if terms is None:
                image.fill(self.object_level)
                continue
            c, front = terms
            box = conic_bounding_box(c)
            if box is None:
                self._fill(image, c, front, 0, width - 1, 0, height - 1, check_front=True)
                continue
            u0 = max(0, math.ceil(box[0] - _BOX_MARGIN_PX))
            u1 = min(width - 1, math.floor(box[1] + _BOX_MARGIN_PX))
            v0 = max(0, math.ceil(box[2] - _BOX_MARGIN_PX))
            v1 = min(height - 1, math.floor(box[3] + _BOX_MARGIN_PX))
            if u0 > u1 or v0 > v1:
                continue  # entirely outside the frame
            # An ellipse lies in one nappe of the cone: test the front condition once, at its centre.
            uc, vc = 0.5 * (box[0] + box[1]), 0.5 * (box[2] + box[3])
            if front[0] * uc + front[1] * vc + front[2] >= 0.0:
                continue  # the object is behind the camera
            self._fill(image, c, front, u0, u1, v0, v1, check_front=False)
        return image

    def _fill(
        self,
        image: NDArray[np.uint8],
        c: tuple[float, float, float, float, float, float],
        front: tuple[float, float, float],
        u0: int,
        u1: int,
        v0: int,
        v1: int,
        *,
        check_front: bool,
    ) -> None:
        c00, c01, c02, c11, c12, c22 = c
        a = self._coefficients
        a[0, 0], a[0, 1], a[0, 2] = c22, 2.0 * c02, c00
        a[1, 0], a[1, 1], a[2, 0] = 2.0 * c12, 2.0 * c01, c11
        q = self._row_powers[v0 : v1 + 1] @ a @ self._column_powers[:, u0 : u1 + 1]
        inside = q >= 0.0
        if check_front:
            u = self._column_powers[1, u0 : u1 + 1]
            v = self._row_powers[v0 : v1 + 1, 1:2]
            inside &= (front[0] * u + front[1] * v + front[2]) < 0.0
        image[v0 : v1 + 1, u0 : u1 + 1][inside] = self.object_level
