"""Perspective correction of the two-view estimate: the image centroid is not the centre's image.

The spheroid step (``runtime.tracking.spheroid``) triangulates the two image centroids as if
they were the images of the target's centre.  Under perspective they are not: the near half
of a tilted spheroid is magnified more than the far half, so the image ellipse's centre lies
off the projected centre by a fraction of a pixel, in the same direction in both views, and
the depth comes out biased (+0.6 % in the mock rig; a 0.1 px shift of 25 px of disparity).

The exact image of an ellipsoid is an ellipse whose centre follows from the dual conic.  With
the ellipsoid ``(x - c)^T S (x - c) <= 1`` in a camera frame, its dual quadric projects through
``[I | 0]`` (normalised coordinates, f = 1) to the dual conic ``C* = c c^T - S^-1``; the
image ellipse's centre is ``(C*_13, C*_23) / C*_33`` and the centre's image ``(c_1, c_2) / c_3``.
For a spheroid with unit axis ``a``, ``S^-1 = b_s^2 I + (a_s^2 - b_s^2) a a^T``.

``corrected_estimate`` takes a centre and shape, predicts that offset in each view, subtracts
it from the measured centroids and solves once more: one fixed-point step.
``self_corrected_estimate`` does it with the pair's own first estimate, so the result is a
function of the two views' moments alone; ``corrected_covariance_steps`` propagates the moments'
covariance through that whole function (forward differences: the correction has no
closed-form Jacobian worth its code).
"""

from __future__ import annotations

import math
from collections.abc import Generator, Sequence

import numpy as np
from numpy.typing import NDArray

from drivers.geometry import Pose
from drivers.types import Moments
from runtime.tracking.ellipse import Ellipse, ellipse_from_moments, normalise_ellipse
from runtime.tracking.spheroid import SpheroidEstimate, estimate_spheroid
from runtime.tracking.uncertainty import EstimateCovariance, ellipse_jacobian, parameter_change, parameters_of

Matrix = NDArray[np.float64]


def centroid_offset(
    centre: Sequence[float], axis: Sequence[float], semi_axes: tuple[float, float]
) -> tuple[float, float]:
    """Image-ellipse centre minus the centre's image, normalised coordinates, for a spheroid at
    ``centre`` (camera frame, m, in front of the camera) with unit ``axis`` and ``(a_s, b_s)``."""
    cx, cy, cz = centre
    ax, ay, az = axis
    a_s, b_s = semi_axes
    b2, d = b_s * b_s, a_s * a_s - b_s * b_s
    # C* = c c^T - S^-1, only the third column is needed
    c13 = cx * cz - d * ax * az
    c23 = cy * cz - d * ay * az
    c33 = cz * cz - b2 - d * az * az
    return c13 / c33 - cx / cz, c23 / c33 - cy / cz


def corrected_estimate(
    e1: Ellipse,
    e2: Ellipse,
    r_b: Matrix,
    t_b: Matrix,
    centre_cam1: Matrix,
    axis_cam1: Matrix,
    semi_axes: tuple[float, float],
) -> SpheroidEstimate | None:
    """The estimate from centroids corrected by the perspective offsets of a spheroid at
    ``centre_cam1`` with ``axis_cam1`` and ``semi_axes`` (camera-1 frame, m).

    ``e1``, ``e2``, ``r_b``, ``t_b`` as for ``estimate_spheroid``.  None when the corrected
    pair has no solution (then keep the first estimate).
    """
    # Plain floats and direct constructors: this runs for every estimate, and on 3-vectors a
    # numpy call or a NamedTuple._replace costs more than the arithmetic.
    rows = r_b.tolist()
    c1, a1 = centre_cam1.tolist(), axis_cam1.tolist()
    t = t_b.tolist()
    c2 = [r0 * c1[0] + r1 * c1[1] + r2 * c1[2] + tk for (r0, r1, r2), tk in zip(rows, t, strict=True)]
    a2 = [r0 * a1[0] + r1 * a1[1] + r2 * a1[2] for r0, r1, r2 in rows]
    du1, dv1 = centroid_offset(c1, a1, semi_axes)
    du2, dv2 = centroid_offset(c2, a2, semi_axes)
    moved1 = Ellipse(e1.u - du1, e1.v - dv1, e1.a, e1.b, e1.theta, e1.area, e1.oriented)
    moved2 = Ellipse(e2.u - du2, e2.v - dv2, e2.a, e2.b, e2.theta, e2.area, e2.oriented)
    return estimate_spheroid(moved1, moved2, rows, t)


def self_corrected_estimate(e1: Ellipse, e2: Ellipse, r_b: Matrix, t_b: Matrix) -> SpheroidEstimate | None:
    """``estimate_spheroid``, then ``corrected_estimate`` with that first estimate's own centre and
    shape; None when the pair has no solution (the corrected one falls back to the first)."""
    first = estimate_spheroid(e1, e2, r_b, t_b)
    if first is None:
        return None
    corrected = corrected_estimate(e1, e2, r_b, t_b, first.position_cam1, first.axis_cam1, first.semi_axes)
    return first if corrected is None else corrected


#: Forward-difference step of each ellipse parameter, as a fraction of its standard deviation.
STEP_SIGMA = 1e-3


def corrected_covariance_steps(
    m1: Moments,
    m2: Moments,
    cov1: Matrix,
    cov2: Matrix,
    k_inv1: Sequence[Sequence[float]],
    k_inv2: Sequence[Sequence[float]],
    r_b: Matrix,
    t_b: Matrix,
    pose1: Pose,
) -> Generator[None, None, EstimateCovariance | None]:
    """The first-order covariance of ``self_corrected_estimate`` from both views' raw moments, in
    twelve slices of a few tens of microseconds: a generator that yields after the moment ->
    ellipse Jacobians, after the base solve and after each Jacobian column and returns the
    result (``run_to_end`` runs it at once).  The loop advances it once a cycle, so the
    covariance never takes a cycle's budget at once.

    Arguments as ``uncertainty.estimate_covariance`` (whose result type this is).  The chain is
    moments -> normalised ellipses (the analytic ``uncertainty.ellipse_jacobian``) -> corrected
    estimate (forward differences in the ten ellipse parameters, step ``STEP_SIGMA`` of each
    one's standard deviation; angle differences modulo pi, an axis being a line): ten extra
    solves instead of 24 for central differences in the twelve moments.  None where first
    order has no answer (a round or line-like image) or a perturbed pair has no solution.
    """
    raw1, raw2 = ellipse_from_moments(m1), ellipse_from_moments(m2)
    jac1, jac2 = ellipse_jacobian(m1, k_inv1), ellipse_jacobian(m2, k_inv2)
    if raw1 is None or raw2 is None or jac1 is None or jac2 is None:
        return None
    ellipses = [normalise_ellipse(raw1, k_inv1), normalise_ellipse(raw2, k_inv2)]
    to_ellipses = np.zeros((10, 12))
    to_ellipses[:5, :6], to_ellipses[5:, 6:] = jac1, jac2
    cov_in = np.zeros((12, 12))
    cov_in[:6, :6], cov_in[6:, 6:] = cov1, cov2
    ellipse_cov = to_ellipses @ cov_in @ to_ellipses.T
    yield
    centre = self_corrected_estimate(ellipses[0], ellipses[1], r_b, t_b)
    if centre is None:
        return None
    base = parameters_of(centre)
    from_ellipses = np.empty((11, 10))
    yield
    for k in range(10):
        view, field = divmod(k, 5)
        h = STEP_SIGMA * math.sqrt(max(ellipse_cov[k, k], 0.0)) or 1e-12
        moved = list(ellipses)
        e = moved[view]
        moved[view] = e._replace(**{_ELLIPSE_FIELDS[field]: getattr(e, _ELLIPSE_FIELDS[field]) + h})
        step = self_corrected_estimate(moved[0], moved[1], r_b, t_b)
        if step is None:
            return None
        from_ellipses[:, k] = parameter_change(step, base) / h
        yield
    parameters = from_ellipses @ ellipse_cov @ from_ellipses.T
    rotation = pose1.rotation
    return EstimateCovariance(
        rotation @ parameters[:3, :3] @ rotation.T, parameters, from_ellipses @ to_ellipses, centre
    )


def run_to_end(steps: Generator[None, None, EstimateCovariance | None]) -> EstimateCovariance | None:
    """Advance a stepwise computation to its end; its return value."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


# The normalised ellipse's parameters, in ``uncertainty.ellipse_jacobian``'s row order.
_ELLIPSE_FIELDS = ("u", "v", "a", "b", "theta")
