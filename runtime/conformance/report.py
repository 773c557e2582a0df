"""Results of a conformance run: checks, per-clause verdicts, a text table and JUnit XML.

Generic on purpose: nothing here knows the CPV protocol, so another suite
(a CAN servo drive's) builds the same report from its own clause list.

Model.  A suite runs *checks*; each check names the clause id(s) it tests,
passes or fails, and records what it measured (``"period 1000.3 us, jitter
p99 41 us"``).  A clause's verdict is derived from every check that names
it: FAIL if any failed, ERROR if any could not complete (the link broke,
the device stopped answering), PASS if all that were judged passed, NOT_RUN
if no check got to it (an earlier failure made it impossible) or none had
the evidence to judge it, and NOT_TESTABLE if the suite declared it cannot
be tested from the host, with the reason.  A check that could not be judged
is NOT_RUN with the reason as its message and nothing as measured.  Every clause
of the catalogue gets exactly one verdict: none is silently left out.
"""

from __future__ import annotations

import enum
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from os import PathLike


class Status(enum.Enum):
    """A check's or a clause's outcome.  ``failed`` is true for FAIL and ERROR."""

    PASS = "pass"
    FAIL = "fail"
    ERROR = "error"
    NOT_RUN = "not run"
    NOT_TESTABLE = "not testable from host"

    @property
    def failed(self) -> bool:
        return self in (Status.FAIL, Status.ERROR)


@dataclass
class Check:
    """One check: the clauses it tests, its outcome, what it measured and why it failed.

    ``measured`` is a short human line of values (always filled, pass or
    fail); ``message`` says what was wrong (empty when it passed).
    ``values`` holds the main figures of ``measured`` as numbers, for tools
    that compare runs (name -> value, the unit in the name: ``"max_ms"``);
    a check may leave it empty.
    """

    name: str
    clause_ids: tuple[str, ...]
    status: Status
    measured: str = ""
    message: str = ""
    duration_s: float = 0.0
    values: dict[str, float] = field(default_factory=dict)


@dataclass
class ClauseVerdict:
    """The verdict of one clause, from the checks that name it (see the module docstring)."""

    clause_id: str
    title: str
    status: Status
    checks: list[Check] = field(default_factory=list)
    reason: str = ""  # for NOT_TESTABLE / NOT_RUN

    @property
    def measured(self) -> str:
        """The measured values of its checks, joined."""
        return "; ".join(c.measured for c in self.checks if c.measured)

    @property
    def message(self) -> str:
        """Why it failed (the failing checks' messages), or the reason it was not tested."""
        text = "; ".join(f"{c.name}: {c.message}" for c in self.checks if c.status.failed and c.message)
        return text or self.reason


@dataclass
class ConformanceReport:
    """A whole run: what was tested (``suite``, ``device``), the checks, and the clause catalogue.

    ``clauses`` is the catalogue as ``(id, title)`` in order; ``untestable``
    maps clause ids that cannot be tested from the host to the reason.
    ``properties`` holds facts about the device (firmware name, rates) for
    the table header and the JUnit properties.  ``fatal`` is set when the
    run could not start or was cut short (the device vanished).
    """

    suite: str
    device: str
    clauses: Sequence[tuple[str, str]]
    untestable: dict[str, str] = field(default_factory=dict)
    checks: list[Check] = field(default_factory=list)
    properties: dict[str, str] = field(default_factory=dict)
    fatal: str = ""
    started: float = field(default_factory=time.time)
    duration_s: float = 0.0

    def add(self, check: Check) -> Check:
        """Record ``check`` (its clause ids must be in the catalogue: a typo is a bug, so ValueError)."""
        known = {cid for cid, _ in self.clauses}
        unknown = [c for c in check.clause_ids if c not in known]
        if unknown:
            raise ValueError(f"check {check.name!r} names unknown clause(s) {unknown}")
        self.checks.append(check)
        return check

    def verdicts(self) -> list[ClauseVerdict]:
        """One verdict per catalogue clause, in catalogue order."""
        out = []
        for cid, title in self.clauses:
            checks = [c for c in self.checks if cid in c.clause_ids]
            if cid in self.untestable and not checks:
                out.append(ClauseVerdict(cid, title, Status.NOT_TESTABLE, [], self.untestable[cid]))
                continue
            if not checks:
                reason = self.fatal or "no check reached this clause"
                out.append(ClauseVerdict(cid, title, Status.NOT_RUN, [], f"not run: {reason}"))
                continue
            statuses = {c.status for c in checks}
            if Status.FAIL in statuses:
                status = Status.FAIL
            elif Status.ERROR in statuses:
                status = Status.ERROR
            elif statuses == {Status.NOT_RUN}:
                status = Status.NOT_RUN
            elif statuses <= {Status.NOT_TESTABLE, Status.NOT_RUN}:
                status = Status.NOT_TESTABLE
            else:
                status = Status.PASS
            reason = "; ".join(
                c.message or c.measured for c in checks if c.status in (Status.NOT_RUN, Status.NOT_TESTABLE)
            )
            out.append(ClauseVerdict(cid, title, status, checks, reason))
        return out

    def verdict(self, clause_id: str) -> ClauseVerdict:
        """The verdict of one clause (KeyError if it is not in the catalogue)."""
        for v in self.verdicts():
            if v.clause_id == clause_id:
                return v
        raise KeyError(clause_id)

    def failed_clauses(self) -> list[str]:
        """Ids of the clauses whose verdict is FAIL or ERROR."""
        return [v.clause_id for v in self.verdicts() if v.status.failed]

    @property
    def passed(self) -> bool:
        """True when the run completed and no clause failed or errored.

        A NOT_RUN clause is not a pass (no check had the evidence to judge
        it: the table says what was missing), but by itself it does not fail
        the run: it follows a failure or a fatal error, or evidence the run
        could not gather (every answer needed a resend, say).  NOT_TESTABLE
        ones do not count.
        """
        return not self.fatal and not self.failed_clauses()

    def counts(self) -> dict[Status, int]:
        """How many clauses got each verdict."""
        out = dict.fromkeys(Status, 0)
        for v in self.verdicts():
            out[v.status] += 1
        return out


def _clip(text: str, width: int) -> str:
    return text if len(text) <= width else text[: width - 1] + "…"


def format_table(report: ConformanceReport, *, width: int = 100) -> str:
    """A plain-text table: one row per clause (id, verdict, title, measured values / reason).

    Failing clauses get an indented line with the failure message.  Ends
    with a summary line.  ``width`` bounds the measured-values column.
    """
    lines = [f"{report.suite} against {report.device}"]
    for key, value in report.properties.items():
        lines.append(f"  {key}: {value}")
    if report.fatal:
        lines.append(f"  FATAL: {report.fatal}")
    rows = []
    for v in report.verdicts():
        detail = v.measured if v.status in (Status.PASS, Status.FAIL, Status.ERROR) else v.reason
        rows.append((v.clause_id, v.status.value.upper(), v, detail))
    id_w = max([len("clause")] + [len(r[0]) for r in rows])
    st_w = max([len("result")] + [len(r[1]) for r in rows])
    title_w = min(34, max([len("title")] + [len(r[2].title) for r in rows]))
    lines.append("")
    lines.append(f"{'clause':<{id_w}}  {'result':<{st_w}}  {'title':<{title_w}}  measured")
    lines.append(f"{'-' * id_w}  {'-' * st_w}  {'-' * title_w}  {'-' * 8}")
    for cid, st, v, detail in rows:
        lines.append(
            f"{cid:<{id_w}}  {st:<{st_w}}  {_clip(v.title, title_w):<{title_w}}  {_clip(detail, width)}"
        )
        if v.status.failed and v.message:
            lines.append(f"{'':<{id_w}}  {'':<{st_w}}  -> {v.message}")
    c = report.counts()
    lines.append("")
    lines.append(
        f"{c[Status.PASS]} passed, {c[Status.FAIL]} failed, {c[Status.ERROR]} errors, "
        f"{c[Status.NOT_RUN]} not run, {c[Status.NOT_TESTABLE]} not testable from host "
        f"({len(report.verdicts())} clauses, {report.duration_s:.1f} s): "
        f"{'PASS' if report.passed else 'FAIL'}"
    )
    return "\n".join(lines)


def junit_tree(report: ConformanceReport) -> ET.ElementTree:
    """The JUnit XML document of ``report``: one <testsuite>, one <testcase> per clause.

    FAIL -> <failure>, ERROR -> <error>, NOT_RUN / NOT_TESTABLE -> <skipped>,
    each with the measured values and the message; every testcase also
    carries its measured values in <system-out>.  A fatal error of the run
    is an extra <error> testcase named "run", so CI sees it even when no
    clause could be reached.
    """
    verdicts = report.verdicts()
    counts = report.counts()
    suite = ET.Element(
        "testsuite",
        {
            "name": report.suite,
            "tests": str(len(verdicts) + (1 if report.fatal else 0)),
            "failures": str(counts[Status.FAIL]),
            "errors": str(counts[Status.ERROR] + (1 if report.fatal else 0)),
            "skipped": str(counts[Status.NOT_RUN] + counts[Status.NOT_TESTABLE]),
            "time": f"{report.duration_s:.3f}",
            "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(report.started)),
            "hostname": report.device,
        },
    )
    props = ET.SubElement(suite, "properties")
    for key, value in {"device": report.device, **report.properties}.items():
        ET.SubElement(props, "property", {"name": key, "value": value})
    for v in verdicts:
        case = ET.SubElement(
            suite,
            "testcase",
            {
                "classname": report.suite,
                "name": f"{v.clause_id} {v.title}",
                "time": f"{sum(c.duration_s for c in v.checks):.3f}",
            },
        )
        body = "\n".join(f"[{c.status.value}] {c.name}: {c.measured}" for c in v.checks)
        if v.status is Status.FAIL:
            ET.SubElement(case, "failure", {"message": v.message, "type": "ConformanceFailure"}).text = body
        elif v.status is Status.ERROR:
            ET.SubElement(case, "error", {"message": v.message, "type": "ConformanceError"}).text = body
        elif v.status in (Status.NOT_RUN, Status.NOT_TESTABLE):
            ET.SubElement(case, "skipped", {"message": v.reason or v.status.value})
        if body:
            ET.SubElement(case, "system-out").text = body
    if report.fatal:
        case = ET.SubElement(suite, "testcase", {"classname": report.suite, "name": "run"})
        ET.SubElement(case, "error", {"message": report.fatal, "type": "ConformanceRunError"})
    ET.indent(suite)
    return ET.ElementTree(suite)


def write_junit(report: ConformanceReport, path: str | PathLike[str]) -> None:
    """Write ``report`` as JUnit XML (see ``junit_tree``) to ``path``, UTF-8 with a declaration."""
    junit_tree(report).write(path, encoding="utf-8", xml_declaration=True)


def clause_catalogue(items: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """``items`` as a list of ``(id, title)`` (a helper for suites that keep their clauses elsewhere)."""
    return [(str(i), str(t)) for i, t in items]
