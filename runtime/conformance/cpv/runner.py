"""``CpvConformance``: the phases in order, then the checks judged on the whole record; and the entry
points that run it on an open link or an address."""

from __future__ import annotations

import time
from typing import Any

from runtime.conformance.cpv.clocksync import ClockSyncChecks
from runtime.conformance.cpv.integrity import RecordChecks
from runtime.conformance.cpv.masks import MaskChecks
from runtime.conformance.cpv.probes import RefusedFrameChecks
from runtime.conformance.cpv.raw_frames import RawFrameChecks
from runtime.conformance.cpv.session import SuiteAbort
from runtime.conformance.cpv.state_machine import StateMachineChecks
from runtime.conformance.cpv.streaming import StreamingChecks
from runtime.conformance.report import Check, ConformanceReport, Status, write_junit

# ---------------------------------------------------------------- the suite


class CpvConformance(
    StateMachineChecks,
    StreamingChecks,
    RefusedFrameChecks,
    MaskChecks,
    RawFrameChecks,
    RecordChecks,
    ClockSyncChecks,
):
    """One run of the suite on an open link; ``run()`` fills and returns ``report``."""

    # -- the run ------------------------------------------------------------

    def run(self) -> ConformanceReport:
        """Run every phase, then the checks judged on the whole record.  Never raises for a bad device."""
        t0 = time.monotonic()
        phases = (
            self._handshake,
            self._idle_probes,
            self._configure_probes,
            self._stream,
            self._stream_probes,
            self._stop_start,
            self._mask,
            self._raw,
        )
        try:
            for phase in phases:
                phase()
        except SuiteAbort as err:
            self.report.fatal = str(err)
        except ConnectionError as err:  # drivers.errors.LinkBrokenError and friends
            self.report.fatal = f"link broke: {err}"
        except Exception as err:  # a suite bug: still a report, with the reason, never a traceback
            self.report.fatal = f"internal error in the suite: {type(err).__name__}: {err}"
        try:
            self._judge_record()
        except Exception as err:  # a judging bug must still leave a report
            self.report.add(
                Check("record analysis", ("C3.3",), Status.ERROR, "", f"{type(err).__name__}: {err}")
            )
        self.report.duration_s = time.monotonic() - t0
        return self.report

    # -- judged on the whole record -------------------------------------------

    def _judge_record(self) -> None:
        """Every check judged on the record; each one with too little evidence is NOT_RUN, saying why."""
        self._judge_integrity()
        self._judge_sequence()
        self._judge_time()
        self._judge_answers()
        self._judge_timesync()
        if self.ctx.caps is not None and self.ctx.clean_window[1] > 0:
            self._judge_rate()
            self._judge_features()
            self._judge_heartbeat()


# ---------------------------------------------------------------- entry points


def run_link_conformance(
    link: Any, *, duration_s: float = 2.0, junit: str | None = None, device: str = ""
) -> ConformanceReport:
    """Run the suite on an already open ``ByteLink`` (the caller closes it); see ``run_cpv_conformance``."""
    report = CpvConformance(link, duration_s=duration_s, device=device).run()
    if junit is not None:
        write_junit(report, junit)
    return report


def run_cpv_conformance(
    address: str,
    *,
    usb_backend: object | None = None,
    duration_s: float = 2.0,
    junit: str | None = None,
) -> ConformanceReport:
    """Open ``address`` (``serial://...``, ``usb://VID:PID[/SERIAL]``), run every host-testable clause.

    ``duration_s`` is the length of the clean streaming window on which the
    frame rate, jitter and clock fit are measured (the whole run takes about
    1.5 s more, plus up to 1 s waiting for the first idle heartbeat).
    Writes JUnit XML to ``junit`` if given.  Raises what ``open_link``
    raises when the address is malformed or nothing is there
    (``drivers.errors.ConfigurationError``, ``DeviceNotFoundError``,
    ``BackendUnavailableError``); a device that misbehaves, stops answering or
    vanishes mid-run gives a report, never an exception.
    """
    from drivers.cpv_link import open_link

    link = open_link(address, usb_backend=usb_backend)
    try:
        return run_link_conformance(link, duration_s=duration_s, junit=junit, device=address)
    finally:
        link.close()
