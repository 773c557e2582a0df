"""How well the estimates' covariances describe their errors, against a simulator's ground truth.

For every covariance the tracker computes (``tracking.covariance_every``), the position
error ``e = estimate - truth`` is scaled by the covariance: ``d^2 = e^T Sigma^-1 e``.  For a
correct Gaussian model ``d^2`` follows chi-square with 3 degrees of freedom: its mean (the
NEES) is 3 and 97.1 % of the errors lie inside the 3-sigma ellipsoid (``d <= 3``).  The summary
reports both beside those expectations, and the 3-sigma ellipsoid's semi-axes (median over
the run, mm), the "how much to trust this position" figure.

The covariance is first order in the moments' noise only: a bias of the model (weak
perspective beyond the centroid correction, an obstacle in the window) is an error it does
not predict, and shows here as a NEES above 3.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from drivers.interfaces import GroundTruthSource
from runtime.covariance_work import Uncertainty
from runtime.scheduler import Cycle
from runtime.tracking.uncertainty import error_ellipsoid


def _chi2_3dof_cdf(x: float) -> float:
    """P(chi-square with 3 dof <= x), closed form: erf(sqrt(x/2)) - sqrt(2x/pi) exp(-x/2)."""
    return math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)


#: The share of errors a correct covariance puts inside its 3-sigma ellipsoid: 0.9707.
EXPECTED_WITHIN_3SIGMA = _chi2_3dof_cdf(9.0)


class UncertaintyMetrics:
    """Mahalanobis distances of the position errors; ``record`` per cycle, ``summary`` at the end."""

    def __init__(self, truth: GroundTruthSource) -> None:
        self.truth = truth
        self._errors: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []  # (error, covariance)
        self._last: Uncertainty | None = None

    def record(self, cycle: Cycle) -> None:
        estimate = cycle.estimate
        # once per covariance, against the estimate it was computed for: the later estimates
        # carry it on, and judging them by it too would cost a solve every cycle for nothing new
        if estimate is None or estimate.uncertainty is None or estimate.uncertainty is self._last:
            return
        uncertainty = self._last = estimate.uncertainty
        error = np.subtract(uncertainty.position, self.truth.target_truth(uncertainty.time).position)
        # the solves wait for the summary: cold LAPACK calls cost ~0.2 ms, too much inside a cycle
        self._errors.append((error, uncertainty.covariance.position))

    def summary(self) -> dict[str, object]:
        d2s, semi_axes_mm = [], []
        for error, cov in self._errors:
            try:
                d2s.append(float(error @ np.linalg.solve(cov, error)))
            except np.linalg.LinAlgError:
                continue  # a singular covariance predicts nothing about this error
            semi_axes_mm.append(1000.0 * error_ellipsoid(cov, 3.0)[0])
        n = len(d2s)
        if n == 0:
            return dict.fromkeys(("position_3sigma_mm", "position_nees", "within_3sigma_pct"))
        d2 = np.asarray(d2s)
        return {
            "position_3sigma_mm": [round(float(x), 3) for x in np.median(semi_axes_mm, axis=0)],
            "position_nees": round(float(d2.mean()), 3),
            "within_3sigma_pct": round(100.0 * float(np.mean(d2 <= 9.0)), 2),
            "within_3sigma_expected_pct": round(100.0 * EXPECTED_WITHIN_3SIGMA, 2),
            "covariances_compared": n,
        }
