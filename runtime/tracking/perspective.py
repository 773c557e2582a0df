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

``corrected_estimate`` takes the first estimate, predicts that offset in each view, subtracts
it from the measured centroids and solves once more: one fixed-point step, which leaves an
error of second order in the offset (a few micro-pixels here).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from runtime.tracking.ellipse import Ellipse
from runtime.tracking.spheroid import SpheroidEstimate, estimate_spheroid

Matrix = NDArray[np.float64]


def centroid_offset(
    centre: tuple[float, float, float], axis: tuple[float, float, float], semi_axes: tuple[float, float]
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
    e1: Ellipse, e2: Ellipse, r_b: Matrix, t_b: Matrix, first: SpheroidEstimate
) -> SpheroidEstimate | None:
    """The estimate from centroids corrected by ``first``'s predicted perspective offsets.

    ``e1``, ``e2``, ``r_b``, ``t_b`` as for ``estimate_spheroid``, which ``first`` came from.
    None when the corrected pair has no solution (then keep ``first``).
    """
    centre1 = first.position_cam1
    axis1 = first.axis_cam1
    centre2 = r_b @ centre1 + t_b
    axis2 = r_b @ axis1
    du1, dv1 = centroid_offset(tuple(centre1.tolist()), tuple(axis1.tolist()), first.semi_axes)
    du2, dv2 = centroid_offset(tuple(centre2.tolist()), tuple(axis2.tolist()), first.semi_axes)
    return estimate_spheroid(
        e1._replace(u=e1.u - du1, v=e1.v - dv1), e2._replace(u=e2.u - du2, v=e2.v - dv2), r_b, t_b
    )
