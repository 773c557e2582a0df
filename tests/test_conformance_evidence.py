"""A CPV clause passes only on evidence from the device.

Against a pty that sends back every byte the host writes (no device at all) and against one that
sends nothing, no clause may pass, nothing may be reported as measured that was not, and the run
must end by its own timeouts.  The host's own frames coming back are a C3.2 violation (a
host-to-device type from the device), never evidence for another clause.  The record checks are
also judged on small hand-made records: one frame is no sequence, frames without two consecutive
ids give no jitter, and a window under 0.5 s gives no 1-s mean.
"""

from __future__ import annotations

import re
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest

from firmware_protocol import MessageType, encode, message
from runtime.conformance import ConformanceReport, Status, format_table, run_cpv_conformance
from sim_backends.links import EchoDevice, ScriptedDevice
from sim_backends.links.device import DeviceFactory
from sim_backends.links.pty_server import PtyServer
from tests.cpv_records import WINDOW, suite_with

#: a hang guard, not a timing assertion: the suite's own timeouts end such a run within a second.
DEADLINE_S = 120.0


def _run_on_pty(factory: DeviceFactory) -> ConformanceReport:
    """The suite against ``factory`` served on a pty, in a worker thread that must finish by the deadline."""
    with PtyServer(factory) as server, ThreadPoolExecutor(max_workers=1) as pool:
        future = pool.submit(run_cpv_conformance, f"serial://{server.path}", duration_s=1.0)
        return future.result(timeout=DEADLINE_S)


def _assert_no_pass_and_nothing_invented(report: ConformanceReport) -> None:
    table = format_table(report)
    passed = [v.clause_id for v in report.verdicts() if v.status is Status.PASS]
    assert not passed, table
    for check in report.checks:
        if check.status is Status.NOT_RUN:
            assert check.message and not check.measured, (check, table)
    for v in report.verdicts():
        assert v.status is Status.NOT_TESTABLE or v.message, (v.clause_id, table)
    assert not re.search(r"\bnan\b", table), table
    assert not report.passed


def test_an_echoing_link_passes_no_clause() -> None:
    report = _run_on_pty(EchoDevice)
    table = format_table(report)
    _assert_no_pass_and_nothing_invented(report)
    # The host's HELLO came back: a host-to-device type from the device, and the run says so.
    assert set(report.failed_clauses()) == {"C3.2", "C6.2", "C7.1"}, table
    assert "HELLO" in report.verdict("C3.2").message, table
    assert "echo" in report.fatal, table
    # No CAPABILITIES arrived, so the version byte is not judged against a default version.
    assert report.verdict("C3.1").status is Status.NOT_RUN, table
    assert "CAPABILITIES says" not in table
    for cid in ("C1.1", "C1.2", "C2.1", "C2.2", "C2.4", "C3.3", "C3.4", "C4.1", "C6.9", "C6.10", "C7.8"):
        assert report.verdict(cid).status is Status.NOT_RUN, (cid, table)


def test_a_silent_link_passes_no_clause() -> None:
    report = _run_on_pty(ScriptedDevice)
    table = format_table(report)
    _assert_no_pass_and_nothing_invented(report)
    assert set(report.failed_clauses()) == {"C6.2", "C7.1"}, table
    assert "does not answer HELLO" in report.fatal, table


# ---------------------------------------------------------------- hand-made records


CAPS: dict[str, Any] = {
    "protocol_major": 1,
    "protocol_minor": 0,
    "sensor_width": 64,
    "sensor_height": 48,
    "pixel_format": 0,
    "max_frame_rate_hz": 250,
    "max_windows": 1,
    "moment_bytes": 4,
    "features": 0,
    "firmware_major": 1,
    "firmware_minor": 0,
    "firmware_patch": 0,
    "firmware_name": "record",
    "board_serial": "0",
}


def _caps(seq: int) -> Any:
    return message(MessageType.CAPABILITIES, seq=seq, device_time_us=5 + seq, **CAPS)


def test_one_frame_is_no_sequence_and_no_time_order() -> None:
    caps = _caps(7)
    suite = suite_with(caps)
    suite.ctx.caps = caps
    suite._judge_record()
    report = suite.report
    table = format_table(report)
    # One frame is evidence for its own encoding and version...
    for cid in ("C1.1", "C1.2", "C3.1", "C3.2", "C4.1"):
        assert report.verdict(cid).status is Status.PASS, (cid, table)
    # ...but not for the seq or time steps between frames, which need two.
    for cid in ("C3.3", "C3.4"):
        verdict = report.verdict(cid)
        assert verdict.status is Status.NOT_RUN and "2 needed" in verdict.reason, (cid, table)


def test_a_frame_cut_by_the_session_start_is_not_judged_the_next_is() -> None:
    cut, whole = _caps(1), _caps(2)
    suite = suite_with(whole)
    suite.s.raw[:0] = encode(cut)[9:]  # the tail of a frame the device was sending when the record began
    suite.s.raw += encode(cut)[:20]  # and a frame still arriving when it ended
    suite._judge_layout()
    verdict = suite.report.verdict("C1.2")
    assert verdict.status is Status.PASS and verdict.measured.startswith("1 intact"), verdict


def test_frame_rate_reports_only_what_it_measured() -> None:
    # Every other frame id (the device dropped the rest) over 72 ms: no interval between consecutive
    # ids to take a jitter from, and no half second for a 1-s mean.
    frames = [
        message(
            MessageType.FEATURE_FRAME,
            seq=i,
            device_time_us=8000 * i + 100,
            frame_id=2 * i,
            exposure_time_us=8000 * i,
            windows=[WINDOW],
        )
        for i in range(10)
    ]
    suite = suite_with(*frames)
    suite.ctx.rate_hz = 250
    suite.ctx.clean_window = (0, len(frames))
    suite._judge_rate()
    verdict = suite.report.verdict("C7.4")
    assert verdict.status is Status.FAIL  # half the frames dropped
    assert "jitter not measured" in verdict.measured and not re.search(r"\bnan\b", verdict.measured)
    assert "worst 1-s mean" not in verdict.measured  # it is not the nominal period by default
    assert "period mean 4000.0 us" in verdict.measured


@pytest.mark.parametrize("pings", [0, 3])
def test_time_sync_without_samples_is_not_run(pings: int) -> None:
    suite = suite_with()
    for k in range(pings):
        suite.s.pings[1000 + k] = 0  # pings sent, no pong came
    suite._judge_timesync()
    report = suite.report
    assert report.verdict("C6.9").status is (Status.FAIL if pings else Status.NOT_RUN)
    for cid in ("C7.3", "C9.1", "C9.2"):
        assert report.verdict(cid).status is Status.NOT_RUN, format_table(report)
    assert all(not c.measured for c in report.checks if c.status is Status.NOT_RUN)


def test_c7_7_counts_from_frames_exposed_more_than_a_period_after_the_reception() -> None:
    """C7.7 (1.1 text): a frame whose exposure_time_us is more than one period after the reception was
    exposed entirely after it, whatever the exposure's length; one only half a period after may not be."""
    from runtime.conformance.cpv.masks import exposed_after

    period = 1000.0
    assert exposed_after(10_000 + 1001, 10_000, period)
    assert not exposed_after(10_000 + 1000, 10_000, period)
    assert not exposed_after(10_000 + 750, 10_000, period)  # the 1.0 suite counted this one
