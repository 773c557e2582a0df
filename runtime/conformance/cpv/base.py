"""The state of one CPV suite run, and how its checks are recorded.

``SuiteBase`` holds the session, what the run learnt (``_Ctx``) and the report, and turns
observations into ``Check``s (``check``, ``not_testable``, ``_expect_nak``, ``_expect_ack``).  The
clause groups are mixins of it (``state_machine``, ``streaming``, ``probes``, ``masks``,
``raw_frames``, ``integrity``, ``clocksync``), composed by ``runner.CpvConformance``; a phase of one
group calls another group's helpers through ``self`` (``_start``, ``_configure_fields``, ...).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from firmware_protocol import CLAUSES, Message, MessageType, NakCode
from firmware_protocol.timesync import ClockFit, SyncSample
from runtime.conformance.cpv.session import _Exchange, _Session
from runtime.conformance.report import Check, ConformanceReport, Status

SUITE_NAME = "cpv-conformance"

#: clauses a host cannot test over the link, and why (shown in the table and the JUnit XML).
UNTESTABLE: dict[str, str] = {
    "C4.6": "the wedge geometry needs the image the sensor sees; MASKED timing is tested under C7.7",
    "C5.3": "a rule for later versions of the specification, not for a device",
    "C5.4": "binds the host (this suite sends only what CAPABILITIES allow)",
    "C6.1": "needs a device fresh from reset; the host cannot reset it over the link",
    "C6.3": "needs a device in AWAIT_HELLO, i.e. fresh from reset; the host cannot put it back there",
    "C6.13": "needs an internal failure (sensor, accumulator, memory) the host cannot cause",
    "C8.1": "binds the host (this suite opens with 0x00 and HELLO)",
    "C8.2": "binds the host (this suite resends unanswered commands 3 times after 100 ms)",
    "C8.3": "binds the host (gazeloop's decoder tests cover it)",
}

#: Clauses judged on the device's real-time behaviour: all of SPEC.md section 7, "Device timing"
#: (answer and reply times, frame rate and send lag, first frame and stop, heartbeat, mask and
#: reacquire timing, the clock, dropping rather than blocking), and C9.1/C9.2, judged on how truly
#: the device stamps a ping's reception and its pong's sending (the clock fit's residual against the
#: round trips).  A board that is late, or a simulator starved of CPU, fails these; every other
#: clause judges what the device does, not when.  ``benchmarks/conformance_timing.py`` measures how
#: often the simulated board meets each of these.
TIMING_CLAUSES: frozenset[str] = frozenset(
    [c.id for c in CLAUSES if c.id.split(".")[0] == "C7"] + ["C9.1", "C9.2"]
)

# ---------------------------------------------------------------- the suite


@dataclass
class _Ctx:
    """What the run learnt, for the checks judged at the end."""

    caps: Message | None = None
    rate_hz: int = 0
    window: dict[str, int] = field(default_factory=dict)
    fit: ClockFit | None = None
    samples: list[SyncSample] = field(default_factory=list)
    # rx index ranges of streaming segments: (START's ACK, STOP's ACK or the HELLO answer)
    stream_segments: list[tuple[int, int]] = field(default_factory=list)
    idle_segments: list[tuple[int, int]] = field(default_factory=list)
    clean_window: tuple[int, int] = (0, 0)
    damaged_sent: int = 0


class SuiteBase:
    """What every phase of ``CpvConformance`` works on: ``s`` (the session), ``ctx``, ``report``."""

    def __init__(self, link: Any, *, duration_s: float = 2.0, device: str = "") -> None:
        if duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        self.s = _Session(link)
        self.duration_s = float(duration_s)
        self.ctx = _Ctx()
        self.report = ConformanceReport(
            SUITE_NAME,
            device or getattr(link, "name", "?"),
            [(c.id, c.title) for c in CLAUSES],
            dict(UNTESTABLE),
        )

    # -- recording checks ---------------------------------------------------

    def check(
        self,
        name: str,
        clauses: Sequence[str],
        ok: bool,
        measured: str,
        problem: str = "",
        values: Mapping[str, float] | None = None,
    ) -> Check:
        """Record a judged check: PASS or FAIL, with what was measured and (failed) what was wrong.

        ``values``: the main figures of ``measured`` as numbers (``Check.values``); the timing checks
        name theirs so that the larger value is the worse one.  Judge only on evidence from the
        device: when there is none, call ``not_run`` (or ``enough``) instead, so an empty record
        never passes.
        """
        status = Status.PASS if ok else Status.FAIL
        problem = "" if ok else (problem or "failed")
        return self.report.add(
            Check(name, tuple(clauses), status, measured, problem, values=dict(values or {}))
        )

    def not_run(self, name: str, clauses: Sequence[str], reason: str) -> None:
        """Record a check that could not be judged (NOT_RUN): ``reason`` says what evidence was missing.

        Nothing is reported as measured: there was nothing to measure.
        """
        self.report.add(Check(name, tuple(clauses), Status.NOT_RUN, "", reason))

    def enough(self, name: str, clauses: Sequence[str], have: int, need: int, what: str) -> bool:
        """True when the device sent at least ``need`` of ``what`` (``have``); else NOT_RUN, saying so."""
        if have >= need:
            return True
        self.not_run(name, clauses, f"{have} {what} received, {need} needed")
        return False

    def not_testable(self, name: str, clauses: Sequence[str], reason: str) -> None:
        self.report.add(Check(name, tuple(clauses), Status.NOT_TESTABLE, reason, reason))

    def _expect_nak(
        self, name: str, clauses: Sequence[str], ex: _Exchange, code: NakCode, *, extra: str = ""
    ) -> bool:
        got = ex.answer.msg if ex.answer is not None else None
        if got is None:
            desc = "no answer"
        elif got.type is MessageType.NAK:
            got_code = got["code"]
            known = got_code in NakCode._value2member_map_
            desc = f"NAK {NakCode(got_code).name if known else got_code}"
        else:
            desc = got.name
        ok = got is not None and got.type is MessageType.NAK and got["code"] == code
        if ok and ex.sent.intact and got["offending_type"] != ex.sent.type_id:
            ok, desc = False, f"{desc} naming type {got['offending_type']:#04x}, sent {ex.sent.type_id:#04x}"
        lat = f" after {ex.latency_us / 1e3:.2f} ms" if ex.latency_us is not None else ""
        self.check(name, clauses, ok, f"{desc}{lat}{extra}", f"expected NAK {code.name}, got {desc}")
        return ok

    def _expect_ack(self, name: str, clauses: Sequence[str], ex: _Exchange) -> bool:
        got = ex.answer.msg if ex.answer is not None else None
        ok = got is not None and got.type is MessageType.ACK and got["acked_type"] == ex.sent.type_id
        if got is None:
            desc = "no answer"
        elif got.type is MessageType.NAK:
            code = got["code"]
            desc = f"NAK {NakCode(code).name if code in NakCode._value2member_map_ else code}"
        else:
            desc = got.name
        lat = f" after {ex.latency_us / 1e3:.2f} ms" if ex.latency_us is not None else ""
        self.check(name, clauses, ok, f"{desc}{lat}", f"expected ACK, got {desc}")
        return ok
