"""The CPV conformance suite against the simulated board on every transport, its report and its CLI.

The simulated firmware (``sim_backends.cpv_firmware``) must pass every host-testable clause over
a pty served from a child process, over TCP (``serial://socket://``) and over the in-process
simulated USB device, except that its real-time behaviour (``TIMING_CLAUSES``) is only required to
be judged: a simulator starved of CPU by a busy machine really does miss its timing (see
tests/conformance_policy.py; benchmarks/conformance_timing.py measures it).  Runs are short
(``duration_s`` 1 s at 250 Hz: about 3 s each).
"""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from firmware_protocol import CLAUSES
from runtime.conformance import (
    UNTESTABLE,
    Check,
    ConformanceReport,
    Status,
    format_table,
    main,
    run_cpv_conformance,
    write_junit,
)
from sim_backends.links.pty_server import spawn_pty_device
from tests.conformance_policy import assert_junit_conforms, assert_sim_conforms, junit_outcomes

REPO = Path(__file__).resolve().parents[1]
SIM = "sim_backends.cpv_firmware:make_device"
SIM_ARGS = ("frame_rate=250", "seed=3")
DURATION = 1.0


@pytest.fixture(scope="module")
def pty_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[ConformanceReport, Path]:
    junit = tmp_path_factory.mktemp("junit") / "cpv.xml"
    with spawn_pty_device(SIM, *SIM_ARGS, cwd=REPO) as dev:
        report = run_cpv_conformance(f"serial://{dev.path}", duration_s=DURATION, junit=str(junit))
    return report, junit


def test_sim_passes_every_clause_over_pty(pty_report: tuple[ConformanceReport, Path]) -> None:
    report, _ = pty_report
    assert_sim_conforms(report)
    assert "250 Hz" in report.verdict("C7.4").measured
    assert "jitter p99" in report.verdict("C7.4").measured
    assert "drift" in report.verdict("C9.2").measured


def test_junit_xml_has_one_testcase_per_clause(pty_report: tuple[ConformanceReport, Path]) -> None:
    report, junit = pty_report
    root = ET.parse(junit).getroot()
    assert root.tag == "testsuite"
    cases = root.findall("testcase")
    assert len(cases) == len(CLAUSES) == int(root.get("tests", "-1"))
    assert_junit_conforms(root)
    counts = report.counts()
    assert root.get("failures") == str(counts[Status.FAIL]) and root.get("errors") == "0"
    assert int(root.get("skipped", "-1")) == counts[Status.NOT_RUN] + counts[Status.NOT_TESTABLE]
    assert [c.get("name", "").split()[0] for c in cases] == [c.id for c in CLAUSES]
    skipped = {cid for cid, (outcome, _) in junit_outcomes(root).items() if outcome == "skipped"}
    assert set(UNTESTABLE) <= skipped
    rate = next(c for c in cases if c.get("name", "").startswith("C7.4 "))
    assert "period mean" in (rate.findtext("system-out") or "")


def test_sim_passes_over_usb() -> None:
    from sim_backends.cpv_firmware import make_device
    from sim_backends.links.usb import SimUsbBackend, SimUsbDevice

    device = SimUsbDevice(lambda: make_device(*SIM_ARGS), vid=0x1209, pid=0x0001, serial="CONF1")
    backend = SimUsbBackend([device])
    try:
        report = run_cpv_conformance("usb://1209:0001/CONF1", usb_backend=backend, duration_s=DURATION)
    finally:
        device.close()
    assert_sim_conforms(report)


def test_failure_table_and_junit_carry_the_measurements(tmp_path: Path) -> None:
    report = ConformanceReport(
        "demo", "x://y", [("C1", "One"), ("C2", "Two"), ("C3", "Three")], {"C3": "why"}
    )
    report.add(Check("rate", ("C1",), Status.PASS, "period 1000.3 us"))
    report.add(Check("mask", ("C2",), Status.FAIL, "first MASKED frame None", "never MASKED"))
    with pytest.raises(ValueError, match="unknown clause"):
        report.add(Check("typo", ("C9",), Status.PASS))
    assert not report.passed and report.failed_clauses() == ["C2"]
    table = format_table(report)
    assert "period 1000.3 us" in table and "never MASKED" in table and "why" in table
    path = tmp_path / "r.xml"
    write_junit(report, path)
    root = ET.parse(path).getroot()
    assert (root.get("tests"), root.get("failures"), root.get("skipped")) == ("3", "1", "1")
    failure = root.find("testcase[@name='C2 Two']/failure")
    assert failure is not None and "never MASKED" in failure.get("message", "")
    assert "first MASKED frame None" in (failure.text or "")


def test_cli_against_sim_prints_table_and_writes_junit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    junit = tmp_path / "out.xml"
    with spawn_pty_device(SIM, *SIM_ARGS, cwd=REPO) as dev:
        code = main([f"serial://{dev.path}", "--junit", str(junit), "--duration", str(DURATION)])
    out = capsys.readouterr().out
    root = ET.parse(junit).getroot()
    assert_junit_conforms(root)
    failed = [cid for cid, (outcome, _) in junit_outcomes(root).items() if outcome == "failure"]
    assert code == (1 if failed else 0), out  # the exit status says whether any clause failed
    assert "C7.4" in out and "PASS" in out and "not testable from host" in out.lower()


# The plugin is loaded through the package's pytest11 entry point, as it is for a user.


def test_pytest_plugin_one_test_per_clause(tmp_path: Path) -> None:
    junit = tmp_path / "plugin.xml"
    with spawn_pty_device(SIM, *SIM_ARGS, cwd=REPO) as dev:
        proc = subprocess.run(
            [
                sys.executable, "-m", "pytest", "-q",
                "--cpv-device", f"serial://{dev.path}", "--cpv-duration", str(DURATION), "-rs",
                "-o", "addopts=", "-p", "no:cacheprovider", f"--junitxml={junit}",
            ],
            cwd=REPO, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    out = proc.stdout + proc.stderr
    assert junit.exists(), out
    root = ET.parse(junit).getroot()
    assert_junit_conforms(root)
    outcomes = [outcome for outcome, _ in junit_outcomes(root).values()]
    assert proc.returncode == (1 if "failure" in outcomes else 0), out
    counts = {kind: outcomes.count(kind) for kind in ("passed", "failure", "skipped")}
    summary = f"{counts['passed']} passed, {counts['skipped']} skipped"
    if counts["failure"]:
        summary = f"{counts['failure']} failed, {summary}"
    assert summary in out, out
    assert "not testable from host" in out


def test_pytest_plugin_without_device_skips_visibly() -> None:
    proc = subprocess.run(
        [
            sys.executable, "-m", "pytest", "-q", "-rs",
            "-o", "addopts=", "-p", "no:cacheprovider", str(REPO / "runtime/conformance/cpv_clause_tests.py"),
        ],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert f"{len(CLAUSES)} skipped" in out and "no CPV device given" in out


def test_a_damaged_frames_nak_landing_on_a_sent_seq_is_not_that_frames_answer() -> None:
    """A damaged frame's NAK names whatever bytes stood at its seq (C6.11); when they happen to
    be the seq of a frame the suite sent, its damage code and foreign type tell it apart."""
    from firmware_protocol import MessageType, NakCode, message
    from runtime.conformance.cpv.integrity import _damage_hint_for_another

    def nak(code: NakCode, type_id: int):
        return message("NAK", seq=1, device_time_us=0, offending_seq=7, offending_type=type_id, code=code)

    ping = int(MessageType.TIME_PING)
    assert _damage_hint_for_another(nak(NakCode.BAD_CRC, 0x00), ping)
    assert not _damage_hint_for_another(nak(NakCode.BAD_CRC, ping), ping)  # names the frame: its answer
    assert not _damage_hint_for_another(nak(NakCode.BAD_STATE, 0x00), ping)  # not a damage code
