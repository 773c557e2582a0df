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
from numba import types
from numpy.typing import NDArray

from drivers.geometry import CameraIntrinsics, Pose
from drivers.kernels import kernel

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


def image_conic(
    inverse_intrinsics: Matrix, camera: Pose, centre: Matrix, shape: Matrix
) -> tuple[Matrix, Matrix] | None:
    """``(C, f)`` such that pixel ``p`` shows the ellipsoid iff ``p^T C p >= 0`` and ``f . p < 0``.

    Returns None when the camera centre is inside (or on) the ellipsoid, in
    which case every pixel shows it.  ``camera`` is ``T_rig<-cam``; ``centre``
    (m) and ``shape`` (``Q``, 1/m^2) are in the rig frame.
    """
    rays = ray_basis(inverse_intrinsics, camera)
    k, c00, c01, c02, c11, c12, c22, f0, f1, f2 = _conic_terms(
        rays, np.ascontiguousarray(centre, dtype=float), np.ascontiguousarray(shape, dtype=float)
    )
    if k <= 0.0:
        return None
    conic = np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]])
    return conic, np.array((f0, f1, f2))


def conic_bounding_box(
    conic: Matrix | tuple[float, float, float, float, float, float],
) -> tuple[float, float, float, float] | None:
    """``(u_min, u_max, v_min, v_max)`` of the ellipse ``p^T C p >= 0``, px; None if not a bounded ellipse.

    ``conic`` is ``C`` (3 x 3) or its entries ``(c00, c01, c02, c11, c12, c22)``.
    Also None for an empty ellipse (no real point).
    """
    if isinstance(conic, np.ndarray):
        c = conic.tolist()
        conic = (c[0][0], c[0][1], c[0][2], c[1][1], c[1][2], c[2][2])
    bounded, u_min, u_max, v_min, v_max = _bounding_box(*conic)
    return (u_min, u_max, v_min, v_max) if bounded else None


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
        if out is None:
            image = np.full((self.intrinsics.height, self.intrinsics.width), self.background_level, np.uint8)
        else:
            image = out
            image.fill(self.background_level)
        for centre, shape in objects:
            _render_object(rays, centre, shape, image, self.object_level)
        return image


# ------------------------------------------------------------------------------------ the kernels
# See drivers.kernels.  As numpy, one object cost ~30 calls' worth of call overhead, far more than
# its ~1000 pixels of arithmetic.
_SHAPES = (types.Array(types.float64, 2, "C"), types.Array(types.float64, 2, "C", readonly=True))


@kernel(
    [types.UniTuple(types.float64, 10)(types.float64[:, ::1], types.float64[::1], q) for q in _SHAPES],
)
def _conic_terms(rays, centre, shape):
    """``(k, c00, c01, c02, c11, c12, c22, f0, f1, f2)``: ``C``'s entries and ``f``, for ``k > 0``;
    ``k <= 0``: the camera is inside (the rest is then meaningless).

    One Gram matrix does it: with ``E = [B | o]`` (3 x 4), ``E^T Q E`` holds
    ``B^T Q B``, ``f = B^T Q o`` and ``o^T Q o``, and
    ``C = B^T (Q o o^T Q - k Q) B = f f^T - k B^T Q B``.
    """
    e = np.empty((3, 4))
    for i in range(3):
        e[i, 0], e[i, 1], e[i, 2] = rays[i, 0], rays[i, 1], rays[i, 2]
        e[i, 3] = rays[i, 3] - centre[i]
    qe = np.zeros((3, 4))  # Q E
    for i in range(3):
        for j in range(4):
            for m in range(3):
                qe[i, j] += shape[i, m] * e[m, j]
    g = np.zeros((4, 4))  # E^T Q E
    for i in range(4):
        for j in range(i, 4):
            for m in range(3):
                g[i, j] += e[m, i] * qe[m, j]
    k = g[3, 3] - 1.0
    f0, f1, f2 = g[0, 3], g[1, 3], g[2, 3]
    return (
        k,
        f0 * f0 - k * g[0, 0],
        f0 * f1 - k * g[0, 1],
        f0 * f2 - k * g[0, 2],
        f1 * f1 - k * g[1, 1],
        f1 * f2 - k * g[1, 2],
        f2 * f2 - k * g[2, 2],
        f0,
        f1,
        f2,
    )


@kernel(
    types.Tuple((types.boolean, *[types.float64] * 4))(*[types.float64] * 6),
)
def _bounding_box(c00, c01, c02, c11, c12, c22):
    """``(bounded, u_min, u_max, v_min, v_max)`` of the conic (module docstring: the dual conic)."""
    # Adjugate entries (the dual conic up to scale): only these five are needed.
    a00 = c11 * c22 - c12 * c12
    a11 = c00 * c22 - c02 * c02
    a22 = c00 * c11 - c01 * c01
    a02 = c01 * c12 - c02 * c11
    a12 = c01 * c02 - c00 * c12
    if not (c00 < 0.0 and a22 > 0.0):
        return False, 0.0, 0.0, 0.0, 0.0
    du = a02 * a02 - a00 * a22
    dv = a12 * a12 - a11 * a22
    if du < 0.0 or dv < 0.0:
        return False, 0.0, 0.0, 0.0, 0.0
    su, sv = math.sqrt(du), math.sqrt(dv)
    return True, (a02 - su) / a22, (a02 + su) / a22, (a12 - sv) / a22, (a12 + sv) / a22


@kernel()
def _fill(image, c00, c01, c02, c11, c12, c22, f0, f1, f2, u0, u1, v0, v1, check_front, level):
    """Set the pixels of the box ``[u0, u1] x [v0, v1]`` (inclusive) that show the object to ``level``:
    ``p^T C p >= 0``, and with ``check_front`` also ``f . p < 0``."""
    for v in range(v0, v1 + 1):
        fv = float(v)
        # p^T C p = c00 u^2 + 2 (c01 v + c02) u + (c11 v^2 + 2 c12 v + c22), in Horner form
        linear = 2.0 * (c01 * fv + c02)
        constant = (c11 * fv + 2.0 * c12) * fv + c22
        for u in range(u0, u1 + 1):
            fu = float(u)
            inside = (c00 * fu + linear) * fu + constant >= 0.0
            if inside and (not check_front or f0 * fu + f1 * fv + f2 < 0.0):
                image[v, u] = level


@kernel(
    [
        types.void(types.float64[:, ::1], types.float64[::1], q, types.uint8[:, ::1], types.uint8)
        for q in _SHAPES
    ],
)
def _render_object(rays, centre, shape, image, level):
    """Draw one ellipsoid ``(centre, Q)`` into ``image`` at ``level`` (``FrameRenderer.render_rays``)."""
    height, width = image.shape
    k, c00, c01, c02, c11, c12, c22, f0, f1, f2 = _conic_terms(rays, centre, shape)
    if k <= 0.0:
        image[:, :] = level  # the camera is inside: every pixel shows the object
        return
    bounded, bu0, bu1, bv0, bv1 = _bounding_box(c00, c01, c02, c11, c12, c22)
    if not bounded:
        _fill(image, c00, c01, c02, c11, c12, c22, f0, f1, f2, 0, width - 1, 0, height - 1, True, level)
        return
    u0 = max(0, math.ceil(bu0 - _BOX_MARGIN_PX))
    u1 = min(width - 1, math.floor(bu1 + _BOX_MARGIN_PX))
    v0 = max(0, math.ceil(bv0 - _BOX_MARGIN_PX))
    v1 = min(height - 1, math.floor(bv1 + _BOX_MARGIN_PX))
    if u0 > u1 or v0 > v1:
        return  # entirely outside the frame
    # An ellipse lies in one nappe of the cone: test the front condition once, at its centre.
    uc, vc = 0.5 * (bu0 + bu1), 0.5 * (bv0 + bv1)
    if f0 * uc + f1 * vc + f2 >= 0.0:
        return  # the object is behind the camera
    _fill(image, c00, c01, c02, c11, c12, c22, f0, f1, f2, u0, u1, v0, v1, False, level)


def _warm_up() -> None:
    """Call the kernels once at import: a dispatcher's first call fills its type caches (~0.3 ms,
    ``drivers.kernels``), which must not happen inside a 1 ms cycle."""
    rays = np.array([[1.0, 0.0, -2.0, 0.0], [0.0, 1.0, -2.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    image = np.zeros((4, 4), dtype=np.uint8)
    shape = sphere_shape(0.1)
    for q in (shape, shape.copy()):
        q.flags.writeable = q is shape  # both signatures: shared shapes are read-only
        _render_object(rays, np.array([0.0, 0.0, 1.0]), q, image, np.uint8(1))
    conic_bounding_box((-1.0, 0.0, 2.0, -1.0, 2.0, -3.0))


_warm_up()
