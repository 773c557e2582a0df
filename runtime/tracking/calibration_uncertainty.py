"""The part of an estimate's covariance that comes from the rig's calibration, not the pixels.

A calibrated rig knows each camera's intrinsics to ``intrinsics_sigma`` (fx, fy, cx, cy, from
``cv2.calibrateCameraExtended``) and the two cameras' relative pose to ``stereo_sigma`` (a
bootstrap over the stereo pairs: the rotation vector of the error in camera 2's frame, and
the translation).  Taken as independent, each source ``k`` adds ``J_k J_k^T sigma_k^2`` to
the covariance of the estimate's parameters, ``J_k sigma_k`` being the change of the
estimate when that one calibration value moves by its sigma (a one-sided difference: first
order, and the changes are small against the values).  The intrinsics move the normalised
ellipses; the stereo pose moves ``R_b = Rot(delta) R_b`` and ``T_b + delta``.

A calibration error is one draw for a whole run, not noise that averages: a run's errors
then share one offset, which this covariance describes in size but not in sign.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator, Mapping
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers.geometry import CameraIntrinsics
from runtime.tracking.ellipse import Ellipse, normalise_ellipse
from runtime.tracking.spheroid import SpheroidEstimate
from runtime.tracking.uncertainty import parameter_change, parameters_of

Matrix = NDArray[np.float64]
Estimator = Callable[[Ellipse, Ellipse, Matrix, Matrix], SpheroidEstimate | None]


class CalibrationSigma(NamedTuple):
    """1-sigma of the calibrated values the tracker uses; None where nothing was calibrated."""

    intrinsics: tuple[Mapping[str, float] | None, Mapping[str, float] | None]  # fx, fy, cx, cy, px
    stereo: Mapping[str, float] | None  # rx, ry, rz (rad), tx, ty, tz (m)

    def any(self) -> bool:
        return any(s is not None for s in (*self.intrinsics, self.stereo))


def _rotation(vector: tuple[float, float, float]) -> Matrix:
    """Rodrigues' rotation of a small rotation vector (rad)."""
    angle = math.sqrt(sum(v * v for v in vector))
    if angle == 0.0:
        return np.eye(3)
    k = np.asarray(vector) / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def calibration_covariance_steps(
    pixels: tuple[Ellipse, Ellipse],
    intrinsics: tuple[CameraIntrinsics, CameraIntrinsics],
    r_b: Matrix,
    t_b: Matrix,
    sigma: CalibrationSigma,
    estimator: Estimator,
) -> Generator[None, None, Matrix | None]:
    """The 11 x 11 calibration covariance of the parameters, one calibration value a slice.

    ``pixels``: both views' ellipses in pixels; ``estimator``: the function the tracker uses
    (``estimate_spheroid`` or ``perspective.self_corrected_estimate``).  None when a moved
    calibration leaves the pair without a solution.
    """
    k_inv = [k.inverse_matrix().tolist() for k in intrinsics]
    ellipses = [normalise_ellipse(p, ki) for p, ki in zip(pixels, k_inv, strict=True)]
    base_estimate = estimator(ellipses[0], ellipses[1], r_b, t_b)
    if base_estimate is None:
        return None
    base = parameters_of(base_estimate)
    total = np.zeros((11, 11))
    for view, values in enumerate(sigma.intrinsics):
        for name, value in (values or {}).items():
            moved_k = intrinsics[view]._replace(**{name: getattr(intrinsics[view], name) + value})
            moved = list(ellipses)
            moved[view] = normalise_ellipse(pixels[view], moved_k.inverse_matrix().tolist())
            step = estimator(moved[0], moved[1], r_b, t_b)
            if step is None:
                return None
            d = parameter_change(step, base)
            total += np.outer(d, d)
            yield
    for name, value in (sigma.stereo or {}).items():
        axis = "xyz".index(name[1])
        unit = [0.0, 0.0, 0.0]
        unit[axis] = value
        if name[0] == "r":
            step = estimator(ellipses[0], ellipses[1], _rotation(tuple(unit)) @ r_b, t_b)
        else:
            step = estimator(ellipses[0], ellipses[1], r_b, t_b + np.asarray(unit))
        if step is None:
            return None
        d = parameter_change(step, base)
        total += np.outer(d, d)
        yield
    return total
