"""How the tests that run the CPV suite against a live simulated board judge what it reports.

The simulated board's logic must pass every host-testable clause, and an injected fault must fail
exactly its clauses.  Its real-time behaviour (``TIMING_CLAUSES``: SPEC.md section 7 and the
time-sync clauses) is not asserted here: a simulator starved of CPU by a busy machine really is
late, and ``benchmarks/conformance_timing.py`` measures how often it meets each of those clauses.
They must still be judged: PASS or FAIL with what was measured, NOT_RUN only with its reason, never
ERROR; and a fault that is itself a timing fault (a slow link, a drifting clock) must still fail its
clause.  The timing checks' own logic is tested on hand-made records in
tests/test_conformance_evidence.py.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

from firmware_protocol import CLAUSES
from runtime.conformance import UNTESTABLE, ClauseVerdict, ConformanceReport, Status, format_table
from runtime.conformance.cpv import TIMING_CLAUSES


def _assert_judged(v: ClauseVerdict, table: str) -> None:
    """A timing clause's verdict: a judgement with its measurement, or NOT_RUN saying why."""
    assert v.status is not Status.ERROR, (v.clause_id, table)
    if v.status in (Status.PASS, Status.FAIL):
        assert v.measured, (v.clause_id, table)
    else:
        assert v.status is Status.NOT_RUN and v.reason, (v.clause_id, table)


def assert_sim_conforms(report: ConformanceReport) -> None:
    """Every clause has its verdict, in catalogue order: the untestable ones say why, the timing ones
    are judged, and every other one passed on what it measured."""
    table = format_table(report)
    assert not report.fatal, table
    verdicts = report.verdicts()
    assert [v.clause_id for v in verdicts] == [c.id for c in CLAUSES], table
    for v in verdicts:
        if v.clause_id in UNTESTABLE:
            assert v.status is Status.NOT_TESTABLE and v.reason, (v.clause_id, table)
        elif v.clause_id in TIMING_CLAUSES:
            _assert_judged(v, table)
        else:
            assert v.status is Status.PASS and v.measured, (v.clause_id, table)


def assert_fails_exactly(report: ConformanceReport, expected: set[str]) -> None:
    """The run fails every clause of ``expected`` and, of the others, only timing clauses (judged)."""
    table = format_table(report)
    assert not report.fatal, table
    failed = set(report.failed_clauses())
    assert expected <= failed, table
    assert failed - TIMING_CLAUSES == expected - TIMING_CLAUSES, table
    for v in report.verdicts():
        if v.clause_id in TIMING_CLAUSES:
            _assert_judged(v, table)


def junit_outcomes(root: ET.Element) -> dict[str, tuple[str, str]]:
    """Clause id -> (outcome, message) of each testcase of a JUnit report: "passed", "failure",
    "error" or "skipped".  The clause id is the first ``C<section>.<n>`` in the testcase's name
    (the suite's ``C7.4 Frame rate``, the pytest plugin's ``test_cpv_clause[C7.4]``)."""
    out = {}
    for case in root.iter("testcase"):
        found = re.search(r"C\d+\.\d+", case.get("name", ""))
        assert found, ET.tostring(case, encoding="unicode")
        outcome, message = "passed", ""
        for kind in ("failure", "error", "skipped"):
            element = case.find(kind)
            if element is not None:
                outcome, message = kind, element.get("message", "")
        out[found.group()] = (outcome, message)
    return out


def assert_junit_conforms(root: ET.Element) -> None:
    """``assert_sim_conforms`` on a JUnit report: a testcase per clause, the untestable skipped, the
    timing ones passed, failed with a message or skipped with one, never an error, all others passed."""
    text = ET.tostring(root, encoding="unicode")
    outcomes = junit_outcomes(root)
    assert list(outcomes) == [c.id for c in CLAUSES], text
    for cid, (outcome, message) in outcomes.items():
        if cid in UNTESTABLE:
            assert outcome == "skipped" and message, (cid, text)
        elif cid in TIMING_CLAUSES:
            assert outcome in ("passed", "failure", "skipped"), (cid, text)
            assert outcome == "passed" or message, (cid, text)
        else:
            assert outcome == "passed", (cid, text)
