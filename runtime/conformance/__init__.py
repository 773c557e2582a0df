"""Conformance suites: firmware checked against its specification, clause by clause, from the host.

* ``runtime.conformance.cpv``: the CPV vision board against
  ``firmware_protocol/SPEC.md`` (``run_cpv_conformance``, the
  ``gazeloop conformance`` command's ``main``);
* ``runtime.conformance.report``: the protocol-free report model, text
  table and JUnit XML, shared with later suites (a CAN drive's);
* ``runtime.conformance.pytest_plugin``: the same checks as pytest tests
  against a device given with ``--cpv-device``.
"""

from runtime.conformance.cpv import UNTESTABLE, main, run_cpv_conformance, run_link_conformance
from runtime.conformance.report import (
    Check,
    ClauseVerdict,
    ConformanceReport,
    Status,
    format_table,
    junit_tree,
    write_junit,
)

__all__ = [
    "UNTESTABLE",
    "Check",
    "ClauseVerdict",
    "ConformanceReport",
    "Status",
    "format_table",
    "junit_tree",
    "main",
    "run_cpv_conformance",
    "run_link_conformance",
    "write_junit",
]
