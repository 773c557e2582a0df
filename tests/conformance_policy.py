"""How the tests that run a conformance suite against a live simulated device judge its report.

The simulated device's logic must pass every host-testable clause, and an injected fault must fail
exactly its clauses.  Its real-time behaviour (the suite's ``TIMING_CLAUSES``: for a CPV board
SPEC.md section 7 and the time-sync clauses; for a CiA 402 drive the heartbeat period and when
its TPDOs arrive) is not asserted here: a simulator starved of CPU by a busy machine really is
late, and ``benchmarks/conformance_timing.py`` measures how often the CPV board meets each of
those clauses.  They must still be judged: PASS or FAIL with what was measured, NOT_RUN only with
its reason, never ERROR; and a fault that is itself a timing fault (a slow link, a drifting clock,
TPDOs dropped) must still fail its clause.  The timing checks' own logic is tested on hand-made
records in tests/test_conformance_timing_checks.py.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

from firmware_protocol import CLAUSES
from runtime.conformance import UNTESTABLE, ClauseVerdict, ConformanceReport, Status, format_table
from runtime.conformance.cia402_clauses import CLAUSES as DRIVE_CLAUSES
from runtime.conformance.cia402_clauses import TIMING_CLAUSES as DRIVE_TIMING_CLAUSES
from runtime.conformance.cpv import TIMING_CLAUSES


def _assert_judged(v: ClauseVerdict, table: str) -> None:
    """A timing clause's verdict: a judgement with its measurement, or NOT_RUN saying why."""
    assert v.status is not Status.ERROR, (v.clause_id, table)
    if v.status in (Status.PASS, Status.FAIL):
        assert v.measured, (v.clause_id, table)
    else:
        assert v.status is Status.NOT_RUN and v.reason, (v.clause_id, table)


def _assert_conforms(
    report: ConformanceReport, ids: list[str], untestable: set[str], timing: frozenset[str]
) -> None:
    table = format_table(report)
    assert not report.fatal, table
    verdicts = report.verdicts()
    assert [v.clause_id for v in verdicts] == ids, table
    for v in verdicts:
        if v.clause_id in untestable:
            assert v.status is Status.NOT_TESTABLE and v.reason, (v.clause_id, table)
        elif v.clause_id in timing:
            _assert_judged(v, table)
        else:
            assert v.status is Status.PASS and v.measured, (v.clause_id, table)


def _assert_fails_exactly(report: ConformanceReport, expected: set[str], timing: frozenset[str]) -> None:
    table = format_table(report)
    assert not report.fatal, table
    failed = set(report.failed_clauses())
    assert expected <= failed, table
    assert failed - timing == expected - timing, table
    for v in report.verdicts():
        if v.clause_id in timing:
            _assert_judged(v, table)


def assert_sim_conforms(report: ConformanceReport) -> None:
    """Every CPV clause has its verdict, in catalogue order: the untestable ones say why, the timing
    ones are judged, and every other one passed on what it measured."""
    _assert_conforms(report, [c.id for c in CLAUSES], set(UNTESTABLE), TIMING_CLAUSES)


def assert_fails_exactly(report: ConformanceReport, expected: set[str]) -> None:
    """The CPV run fails every clause of ``expected`` and, of the others, only timing clauses (judged)."""
    _assert_fails_exactly(report, expected, TIMING_CLAUSES)


def assert_drive_conforms(report: ConformanceReport, not_testable: set[str] = frozenset()) -> None:
    """``assert_sim_conforms`` for a CiA 402 drive; ``not_testable``: the clauses this run cannot test
    (the fault clauses, for a drive that does not fault)."""
    _assert_conforms(report, [c.id for c in DRIVE_CLAUSES], set(not_testable), DRIVE_TIMING_CLAUSES)


def assert_drive_fails_exactly(report: ConformanceReport, expected: set[str]) -> None:
    """``assert_fails_exactly`` for a CiA 402 drive."""
    _assert_fails_exactly(report, expected, DRIVE_TIMING_CLAUSES)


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
