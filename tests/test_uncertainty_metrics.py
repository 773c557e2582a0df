"""The run's covariance check (runtime.uncertainty_metrics) and what a default mock run reports."""

from __future__ import annotations

import pytest

from runtime.config import mock_rig
from runtime.session import RunOptions, run_rig
from runtime.uncertainty_metrics import EXPECTED_WITHIN_3SIGMA


def test_the_expected_share_is_the_chi_square_3_dof_value() -> None:
    assert pytest.approx(0.9707, abs=1e-4) == EXPECTED_WITHIN_3SIGMA


def test_a_default_run_reports_a_covariance_that_describes_its_errors() -> None:
    """A seeded 4 s run (40 covariances): the errors' NEES is near 3 and ~97 % lie inside the
    3-sigma ellipsoid, whose longest axis is the depth's (a 10 cm baseline at 0.8 m)."""
    summary = run_rig(mock_rig(), RunOptions(4.0, 3)).summary
    assert summary["covariances_compared"] >= 35
    assert 2.0 < summary["position_nees"] < 4.5
    assert summary["within_3sigma_pct"] > 90.0
    semi_axes = summary["position_3sigma_mm"]
    assert semi_axes[0] > 2.0 * semi_axes[1]  # depth
