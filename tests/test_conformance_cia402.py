"""The CiA 402 conformance suite: its catalogue and pure parts, and runs against the simulated drives.

The simulated drives (``sim_backends.cia402.DriveRack``) sit on python-can's in-process ``virtual``
bus, one fresh channel per test.  A run takes under two seconds: a 1 s trajectory at 200 Hz and 20 ms
heartbeats.  The drives run in this process, in Python: at 1 kHz a busy machine makes them, not the
suite, miss a cycle now and then (a few of a thousand TPDOs late), which would fail D7.2; at 200 Hz
they keep up even with two more such runs on the same two cores.  D7.2 lets 1 % of the TPDOs be
late: over 0.4 s (~160 TPDOs) one stall of the machine with two late ones failed a CI run; over 1 s
it takes five.  A healthy drive passes every
clause; a drive with an injected fault fails the clauses that judge what the fault breaks, and only
those.
"""

from __future__ import annotations

import contextlib
import math
import re
import subprocess
import sys
import uuid
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import canopen
import pytest

from drivers.errors import ConfigurationError
from runtime.conformance import cia402
from runtime.conformance.cia402 import (
    CyclicRun,
    SuiteOptions,
    drive_object_dictionary,
    estimate_delay,
    interpolation_period,
    main,
    parse_conformance_address,
    run_cia402_conformance,
)
from runtime.conformance.cia402_clauses import CLAUSES, SECTIONS, TIMING_CLAUSES, clause, section_clauses
from runtime.conformance.report import ConformanceReport, Status, format_table
from sim_backends.cia402 import AxisPhysics, DriveRack, FaultSettings, PowerState
from sim_backends.links.pty_server import spawn_device_process
from tests.conformance_policy import assert_drive_conforms, assert_drive_fails_exactly

REPO = Path(__file__).resolve().parents[1]
IDS = [c.id for c in CLAUSES]
OPTIONS = SuiteOptions(period_s=0.005, duration_s=1.0, heartbeat_ms=20)
FAST_ARGS = ["--period", "0.005", "--duration", "1.0", "--heartbeat-ms", "20"]
FAULT_CLAUSES = {"D5.7", "D8.1", "D8.2"}
# Follows a 200-count step within the suite's 10-count following error window: the drive never faults.
STIFF_AXIS = AxisPhysics(inertia_kg_m2=5e-5, torque_limit_nm=2.0, position_gain_per_s=500.0)


@pytest.fixture(autouse=True)
def quick_notifiers(monkeypatch: pytest.MonkeyPatch) -> None:
    """The rack's canopen notifier looks for its stop once per NOTIFIER_CYCLE (1 s): make it 50 ms."""
    monkeypatch.setattr(canopen.Network, "NOTIFIER_CYCLE", 0.05)


def _channel() -> str:
    return f"gazeloop-conformance-{uuid.uuid4().hex}"


@dataclass
class Run:
    """A suite run against one rack, and how the rack's drive 1 was left."""

    report: ConformanceReport
    state: PowerState
    nmt_state: str
    following_error_window: int


def _run(
    faults: FaultSettings | None = None,
    options: SuiteOptions = OPTIONS,
    physics: AxisPhysics | None = None,
    junit: Path | None = None,
) -> Run:
    channel = _channel()
    axes = {1: physics or AxisPhysics()}
    with DriveRack(
        axes, interface="virtual", channel=channel, faults={1: faults} if faults else None
    ) as rack:
        (report,) = run_cia402_conformance(
            f"can://virtual/{channel}?node=1", options=options, junit=None if junit is None else str(junit)
        )
        drive = rack[1]
        window = drive.node.sdo[0x6065].raw
        return Run(report, drive.state, drive.nmt_state, window)


def _assert_left_safe(run: Run) -> None:
    assert run.state is PowerState.SWITCH_ON_DISABLED
    assert run.nmt_state == "PRE-OPERATIONAL"
    assert run.following_error_window == 2000  # the EDS default, restored after the provoked fault
    assert run.report.properties["left in"].startswith("switch on disabled")


# ---------------------------------------------------------------- the catalogue and the pure parts


def test_catalogue_is_complete_and_every_clause_is_judged_by_the_suite() -> None:
    assert len(set(IDS)) == len(IDS)
    assert [c.id.split(".")[0] for c in CLAUSES] == sorted(c.id.split(".")[0] for c in CLAUSES)
    assert {int(c.id[1]) for c in CLAUSES} == set(SECTIONS)
    for c in CLAUSES:
        assert re.fullmatch(r"D\d\.\d", c.id) and c.title and c.text.endswith(".")
        assert clause(c.id) is c
    assert sum(len(section_clauses(s)) for s in SECTIONS) == len(CLAUSES)
    # the suite names exactly the catalogue's clauses: none left without a check, no typo
    sources = Path(cia402.__file__).parent.glob("*.py")  # the suite is a package, a module a step
    named = {c for f in sources for c in re.findall(r'"(D\d\.\d)"', f.read_text())}
    assert named == set(IDS)


def test_address_takes_several_nodes_and_passes_the_rest_to_python_can() -> None:
    address, nodes = parse_conformance_address("can://virtual/gz?node=1&bitrate=500000&node=0x0A")
    assert nodes == (1, 10)
    assert address.bus_kwargs() == {"interface": "virtual", "channel": "gz", "bitrate": 500000}
    _, nodes = parse_conformance_address("can://slcan//dev/pts/5?bitrate=1000000&node=3")
    assert nodes == (3,)


@pytest.mark.parametrize(
    ("address", "message"),
    [
        ("can://virtual/gz", "node=N"),
        ("can://virtual/gz?node=0", "outside 1..127"),
        ("can://virtual/gz?node=128", "outside 1..127"),
        ("can://virtual/gz?node=1&node=1", "twice"),
        ("can://virtual/gz?node=one", "integer"),
        ("can://virtual/gz?node=1&speed=3", "no option 'speed'"),
        ("can://nosuch/x?node=1", "unknown CAN interface"),
        ("serial:///dev/ttyACM0?node=1", "not a CAN address"),
    ],
)
def test_bad_addresses_are_refused(address: str, message: str) -> None:
    with pytest.raises(ConfigurationError, match=re.escape(message)):
        parse_conformance_address(address)


def test_interpolation_period_is_exact_or_refused() -> None:
    assert interpolation_period(0.001) == (1, -3)
    assert interpolation_period(0.0005) == (5, -4)
    assert interpolation_period(0.002) == (2, -3)
    assert interpolation_period(0.0125) == (125, -4)
    with pytest.raises(ConfigurationError, match="0x60C2"):
        interpolation_period(1 / 3000)


@pytest.mark.parametrize(
    "changes",
    [
        {"period_s": 0.0},
        {"period_s": 1 / 3000},
        {"duration_s": 0.005},
        {"amplitude_counts": 0},
        {"heartbeat_ms": 0},
        {"max_following_error_counts": -1},
        {"max_delay_cycles": 21},
    ],
)
def test_bad_options_are_refused(changes: dict) -> None:
    with pytest.raises(ConfigurationError, match="--"):
        SuiteOptions(**changes).validate()


def test_tpdos_are_matched_to_the_sync_they_answer() -> None:
    run = CyclicRun(1.0, sync_at=[0.0, 1.0, 2.0, 3.0])
    # the answer to SYNC 1 came after SYNC 2 was sent: it moves back; one before the run is dropped
    frames = [(-0.5, b"old"), (0.2, b"a"), (2.1, b"b"), (2.3, b"c"), (3.2, b"d")]
    assert [[d for _, d in f] for f in run.answers(frames)] == [[b"a"], [b"b"], [b"c"], [b"d"]]
    # a lost answer leaves its SYNC empty; nothing moves
    frames = [(0.2, b"a"), (2.2, b"c"), (3.2, b"d")]
    assert [[d for _, d in f] for f in run.answers(frames)] == [[b"a"], [], [b"c"], [b"d"]]
    # a host that caught up after a stall sent SYNCs 2-4 back to back, before any of their
    # answers came: one answer per SYNC, so they pair in order (arrival times would put all
    # three after SYNC 4)
    run = CyclicRun(1.0, sync_at=[0.0, 1.0, 2.0, 2.001, 2.002, 3.0])
    frames = [(0.2, b"a"), (1.2, b"b"), (2.01, b"c"), (2.011, b"d"), (2.012, b"e"), (3.2, b"f")]
    assert [[d for _, d in f] for f in run.answers(frames)] == [
        [b"a"],
        [b"b"],
        [b"c"],
        [b"d"],
        [b"e"],
        [b"f"],
    ]
    # answer 1 lost and the drive behind: answers 2-4 came in one burst after SYNC 4; they are the
    # answers to SYNCs 2-4 (SYNC 1 lost its answer), not one moved back and two extras on SYNC 4
    run = CyclicRun(1.0, sync_at=[0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    frames = [(0.2, b"a"), (4.1, b"c"), (4.2, b"d"), (4.3, b"e"), (5.2, b"f")]
    got = [[d for _, d in f] for f in run.answers(frames)]
    assert got == [[b"a"], [], [b"c"], [b"d"], [b"e"], [b"f"]]
    # a duplicated answer: the extra stays with the SYNC it came after
    run = CyclicRun(1.0, sync_at=[0.0, 1.0])
    frames = [(0.2, b"a"), (1.2, b"b"), (1.3, b"b2")]
    assert [[d for _, d in f] for f in run.answers(frames)] == [[b"a"], [b"b", b"b2"]]


def test_delay_estimate_finds_the_shift_between_setpoints_and_positions() -> None:
    targets = [round(1000 * (1 - math.cos(2 * math.pi * k / 50)) / 2) for k in range(50)]
    positions: list[int | None] = [0] * 5 + [None] * 62
    for k, target in enumerate(targets):
        positions[5 + k + 2] = target + 1  # two cycles late, one count short
    positions[20] = None  # a lost TPDO
    delay, errors = estimate_delay(targets, positions, start=5)
    assert delay == 2
    assert set(errors) == {-1} and len(errors) == len(targets) - 1


def test_object_dictionary_gives_canopen_four_pdo_channels_each_way() -> None:
    node = canopen.RemoteNode(1, drive_object_dictionary())
    assert sorted(node.tpdo.map) == sorted(node.rpdo.map) == [1, 2, 3, 4]
    for index in (0x1000, 0x1017, 0x1018, 0x6040, 0x6041, 0x6060, 0x6064, 0x607A, 0x607D, 0x60C2, 0x6502):
        assert index in node.object_dictionary


# ---------------------------------------------------------------- against the simulated drive


@pytest.fixture(scope="module")
def healthy(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Run, Path]]:
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(canopen.Network, "NOTIFIER_CYCLE", 0.05)
        junit = tmp_path_factory.mktemp("junit") / "cia402.xml"
        yield _run(junit=junit), junit


def test_healthy_drive_passes_every_clause(healthy: tuple[Run, Path]) -> None:
    run, _ = healthy
    report = run.report
    assert_drive_conforms(report)  # every clause says what it measured; the timing ones are judged
    assert "EMCY 0x8611 following error" in report.verdict("D8.1").measured
    # TPDOs carry the values sampled at their SYNC: a setpoint shows one cycle later
    assert "following error at delay 1" in report.verdict("D6.1").measured
    assert "latency p50" in report.verdict("D7.2").measured
    assert "0x1017 20 ms: 10 intervals, mean" in report.verdict("D1.2").measured
    assert report.properties["device type"] == "0x00020192"
    _assert_left_safe(run)


def test_table_has_a_row_per_clause_and_the_verdict(healthy: tuple[Run, Path]) -> None:
    report = healthy[0].report
    table = format_table(report)
    rows = [line.split()[0] for line in table.splitlines() if re.match(r"D\d\.\d ", line)]
    assert rows == IDS
    failed = len(report.failed_clauses())  # timing clauses only (test_healthy_drive_passes_every_clause)
    assert table.splitlines()[-1].startswith(f"{len(IDS) - failed} passed, {failed} failed")
    assert table.endswith("PASS" if failed == 0 else "FAIL")


def test_junit_has_one_passing_testcase_per_clause(healthy: tuple[Run, Path]) -> None:
    root = ET.parse(healthy[1]).getroot()
    assert root.tag == "testsuite" and root.get("name") == "cia402-conformance"
    cases = root.findall("testcase")
    assert [c.get("name", "").split()[0] for c in cases] == IDS
    failed = {c.get("name", "").split()[0] for c in cases if c.find("failure") is not None}
    assert failed <= TIMING_CLAUSES  # a loaded machine may make the simulated drive late, no more
    assert (root.get("tests"), root.get("failures"), root.get("errors"), root.get("skipped")) == (
        str(len(IDS)),
        str(len(failed)),
        "0",
        "0",
    )
    d62 = next(c for c in cases if c.get("name", "").startswith("D6.2 "))
    assert "cycles" in (d62.findtext("system-out") or "")


@pytest.mark.parametrize(
    ("faults", "changes", "failing"),
    [
        (FaultSettings(heartbeat_lost=True), {}, {"D1.2", "D1.3"}),
        (FaultSettings(tpdo_drop_probability=0.2, seed=1), {}, {"D4.3", "D7.1"}),
        # the simulated drive's positions follow at once; a TPDO a SYNC late shows as a delay of 1
        (FaultSettings(tpdo_delay_syncs=1), {"max_delay_cycles": 0}, {"D4.3", "D6.2"}),
    ],
    ids=["heartbeat lost", "TPDOs dropped", "TPDOs a SYNC late"],
)
def test_injected_fault_fails_exactly_its_clauses(
    faults: FaultSettings, changes: dict, failing: set[str]
) -> None:
    run = _run(faults, replace(OPTIONS, **changes))
    assert_drive_fails_exactly(run.report, failing)
    _assert_left_safe(run)


def test_drive_that_does_not_fault_makes_the_fault_clauses_not_testable() -> None:
    run = _run(physics=STIFF_AXIS)
    report = run.report
    assert_drive_conforms(report, not_testable=FAULT_CLAUSES)
    for cid in FAULT_CLAUSES:
        v = report.verdict(cid)
        assert v.status is Status.NOT_TESTABLE
        assert "without a fault" in v.reason
    _assert_left_safe(run)


def test_the_pantilt_simulator_behind_its_slcan_pty_passes_every_clause() -> None:
    # What a new user does: `gazeloop sim pantilt --slcan-pty` in one terminal, the suite in
    # another, through python-can's slcan driver and a real pty.  At the suite's fast options
    # (5 ms cycle); at 1 kHz D7.2 depends on this VM's scheduling (docs/benchmarks.md).
    argv = [sys.executable, "-m", "runtime.cli", "sim", "pantilt", "--slcan-pty", "--nodes", "1"]
    with spawn_device_process([*argv, "--stdin-eof-stops"], cwd=REPO) as sim:
        (report,) = run_cia402_conformance(
            f"can://slcan/{sim.path}?sleep_after_open=0&node=1", options=OPTIONS
        )
    assert_drive_conforms(report)
    assert report.properties["malformed lines dropped"] == "0"


def test_malformed_lines_from_the_adapter_are_dropped_counted_and_judge_no_clause(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The same through the command, with the adapter following every 20th frame by a malformed line.
    argv = [sys.executable, "-m", "runtime.cli", "sim", "pantilt", "--slcan-pty", "--nodes", "1"]
    junit = tmp_path / "garbage.xml"
    with spawn_device_process([*argv, "--malformed-every", "20", "--stdin-eof-stops"], cwd=REPO) as sim:
        address = f"can://slcan/{sim.path}?sleep_after_open=0&node=1"
        status = main([address, "--junit", str(junit), *FAST_ARGS])
    out = capsys.readouterr().out
    dropped = re.search(r"^  malformed lines dropped: (\d+) \(the last: .+\)$", out, re.MULTILINE)
    assert dropped is not None and int(dropped[1]) > 0, out
    assert "FATAL" not in out, out
    cases = ET.parse(junit).getroot().findall("testcase")
    failed = {c.get("name", "").split()[0] for c in cases if c.find("failure") is not None}
    # The injected lines come between intact frames: dropping them loses nothing, so no clause may
    # fail but those a stall of this (shared, 2-core) machine fails by itself, which judge when
    # heartbeats and TPDOs arrive (seen at a load average of 8: D1.2, D6.2, D7.1, D7.2).
    assert failed <= TIMING_CLAUSES, out
    assert status == (1 if failed else 0), out


def test_drive_that_goes_silent_mid_run_gives_a_report_and_is_left_alone() -> None:
    channel = _channel()
    with DriveRack([1], interface="virtual", channel=channel) as rack:
        drive = rack[1]

        def bus_off_once_enabled(drive_time_s: float, position_rad: float) -> None:
            if drive.nmt_state == "OPERATIONAL" and drive.state is PowerState.OPERATION_ENABLED:
                drive.update_faults(bus_off=True)

        drive.on_sync = bus_off_once_enabled
        (report,) = run_cia402_conformance(f"can://virtual/{channel}?node=1", options=OPTIONS)
    assert "stopped answering SDO" in report.fatal
    assert not report.passed
    assert [v.clause_id for v in report.verdicts()] == IDS  # still one verdict per clause
    assert report.verdict("D1.1").status is Status.PASS
    assert "failed" in report.properties["left in"]


def test_cli_tests_every_node_and_writes_one_junit_suite_per_node(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    channel, junit = _channel(), tmp_path / "two.xml"
    faults = {2: FaultSettings(heartbeat_lost=True)}
    with DriveRack([1, 2], interface="virtual", channel=channel, faults=faults):
        status = main([f"can://virtual/{channel}?node=1&node=2", "--junit", str(junit), *FAST_ARGS])
    out = capsys.readouterr().out
    assert status == 1, out  # node 2 fails
    assert "cia402-conformance.node1 against" in out and "cia402-conformance.node2 against" in out
    root = ET.parse(junit).getroot()
    assert root.tag == "testsuites"
    suites = root.findall("testsuite")
    assert [s.get("name") for s in suites] == ["cia402-conformance.node1", "cia402-conformance.node2"]
    assert all(len(s.findall("testcase")) == len(IDS) for s in suites)
    failed = [
        {c.get("name", "").split()[0] for c in s.findall("testcase") if c.find("failure") is not None}
        for s in suites
    ]
    # Node 2 fails its heartbeat clauses.  A stall of the machine can also fail a timing clause of
    # either node: late TPDOs (D7.2, two CI runs) or, once on a busy machine, a heartbeat of the
    # healthy node 1 late (D1.2 PASS counted 0).  Allowed here, where the subject is the CLI and its JUnit
    # file (whose failure counts must match its failed cases), not the drives' timing.
    assert failed[0] <= TIMING_CLAUSES, (failed, out)
    assert {"D1.2", "D1.3"} <= failed[1] <= {"D1.3"} | TIMING_CLAUSES, (failed, out)
    assert [s.get("failures") for s in suites] == [str(len(f)) for f in failed], (failed, out)
    assert out.count("D1.2    FAIL") == 1 + ("D1.2" in failed[0]), out  # the table says what JUnit says
    assert out.count("D1.2    PASS") == ("D1.2" not in failed[0]), out


def test_a_silent_node_is_exit_1_and_one_line_even_with_logging_on() -> None:
    # as the gazeloop command runs it: logging configured, so a stray library log line would show
    code = (
        "import logging, sys\n"
        "logging.basicConfig(level=logging.WARNING)\n"
        "from runtime.conformance.cia402 import main\n"
        f"sys.exit(main(['can://virtual/{_channel()}?node=5']))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=30, check=False
    )
    assert done.returncode == 1  # a well-formed address where nothing answers: runtime.exit_status
    assert done.stdout == ""
    assert done.stderr.count("\n") == 1, done.stderr
    assert done.stderr.startswith("gazeloop conformance: ") and "no CANopen node 5 answers" in done.stderr


@pytest.mark.parametrize(
    ("rack", "args", "status", "message"),
    [
        (True, ["can://virtual/{channel}?node=1"], 1, "no CANopen node 1 answers"),
        (False, ["can://virtual/{channel}"], 2, "node=N"),
        (False, ["can://virtual/{channel}?node=1", "--period", "0.0003333"], 2, "0x60C2"),
    ],
    ids=["bus-off drive", "no node", "bad period"],
)
def test_cli_exit_status_with_one_line(
    rack: bool, args: list[str], status: int, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    channel = _channel()
    argv = [a.format(channel=channel) for a in args]
    bus_off = {1: FaultSettings(bus_off=True)}
    with (
        DriveRack([1], interface="virtual", channel=channel, faults=bus_off)
        if rack
        else contextlib.nullcontext()
    ):
        got = main(argv)
    captured = capsys.readouterr()
    assert got == status  # runtime.exit_status: 1 a device that does not answer, 2 bad input
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("gazeloop conformance: ") and message in lines[0]
