"""Exact rendering of ellipsoids into a thresholdable grey frame.

A pixel shows an ellipsoid iff ``p^T C p >= 0`` and ``f . p < 0``, with ``C`` and ``f`` its
exact image conic (``drivers.ellipsoid_image``, where the derivation is).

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

from drivers.ellipsoid_image import conic_terms, ray_basis
from drivers.geometry import CameraIntrinsics, Pose
from drivers.kernels import kernel

Matrix = NDArray[np.float64]

# Widen the analytic box by this much (px) so that rounding in the tangent
# solve can never cut off a pixel; pixels inside are tested exactly anyway.
_BOX_MARGIN_PX = 1e-6


def sphere_shape(radius: float) -> Matrix:
    """``Q`` of a sphere of ``radius`` (m): ``X^T Q X <= 1``."""
    return np.eye(3) / (radius * radius)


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
            terms = conic_terms(rays, centre, shape)
            _render_object(*terms, image, self.object_level)
        return image


# ------------------------------------------------------------------------------------ the kernels
# See drivers.kernels.  As numpy, one object cost ~30 calls' worth of call overhead, far more than
# its ~1000 pixels of arithmetic.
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


@kernel(types.void(*[types.float64] * 10, types.uint8[:, ::1], types.uint8))
def _render_object(k, c00, c01, c02, c11, c12, c22, f0, f1, f2, image, level):
    """Draw one ellipsoid, given as its ``conic_terms``, into ``image`` at ``level``."""
    height, width = image.shape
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
    renderer = FrameRenderer(CameraIntrinsics(1.0, 1.0, 0.0, 0.0, 0.0, 4, 4), 1, 0)
    renderer.render_rays(rays, [(np.array([0.0, 0.0, 1.0]), sphere_shape(0.1))])
    conic_bounding_box((-1.0, 0.0, 2.0, -1.0, 2.0, -3.0))


_warm_up()
