"""The exact image of an ellipsoid in a pinhole camera: a conic in pixel coordinates.

Shared by the simulator's renderer (``sim_backends.render``, which fills it) and the
estimator's sensitivity study (``runtime.tracking.sensitivity``, which takes its moments):
it lives in ``drivers``, below both, like ``drivers.geometry``.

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
"""

from __future__ import annotations

import numpy as np
from numba import types
from numpy.typing import NDArray

from drivers.geometry import Pose
from drivers.kernels import kernel

Matrix = NDArray[np.float64]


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
    k, c00, c01, c02, c11, c12, c22, f0, f1, f2 = conic_terms(
        rays, np.ascontiguousarray(centre, dtype=float), np.ascontiguousarray(shape, dtype=float)
    )
    if k <= 0.0:
        return None
    conic = np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]])
    return conic, np.array((f0, f1, f2))


# ------------------------------------------------------------------------------------ the kernel
# See drivers.kernels.  Shapes shared between views are read-only arrays: both layouts compiled.
_SHAPES = (types.Array(types.float64, 2, "C"), types.Array(types.float64, 2, "C", readonly=True))


@kernel(
    [types.UniTuple(types.float64, 10)(types.float64[:, ::1], types.float64[::1], q) for q in _SHAPES],
)
def conic_terms(rays, centre, shape):
    """``(k, c00, c01, c02, c11, c12, c22, f0, f1, f2)`` of the ellipsoid ``(centre, shape)`` seen
    through ``rays`` (``ray_basis``): ``C``'s entries and ``f``, for ``k > 0``; ``k <= 0``: the
    camera is inside (the rest is then meaningless).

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


def _warm_up() -> None:
    """Call the kernel once at import in both signatures: a dispatcher's first call fills its type
    caches (~0.3 ms, ``drivers.kernels``), which must not happen inside a 1 ms cycle."""
    rays = np.array([[1.0, 0.0, -2.0, 0.0], [0.0, 1.0, -2.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    shape = np.eye(3) * 100.0
    for q in (shape, shape.copy()):
        q.flags.writeable = q is shape
        conic_terms(rays, np.array([0.0, 0.0, 1.0]), q)


_warm_up()
