"""One pytest test per SPEC.md clause against ``--cpv-device`` (collected by ``pytest_plugin``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from runtime.conformance.pytest_plugin import check_clause
from runtime.conformance.report import ConformanceReport


def test_cpv_clause(
    cpv_clause: str, cpv_report: ConformanceReport, record_property: Callable[..., Any]
) -> None:
    """The clause's verdict: pass, fail with the measured values, or skip with the reason."""
    check_clause(cpv_report, cpv_clause, record_property)
