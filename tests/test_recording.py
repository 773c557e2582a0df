"""Recording a run to MCAP and reading it back: outside readers, replay bit for bit, crashes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import canopen
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from runtime.cli import main
from runtime.config import dump_rig, mock_rig
from runtime.recording.info import recording_info
from runtime.recording.reader import Recording
from runtime.recording.recover import recover
from tests.rig_processes import ROOT, realtime_rig

VIEWS = ("left", "right")
PER_CYCLE = [
    *(f"/gazeloop/{v}/{what}" for v in VIEWS for what in ("frame", "head", "request")),
    "/gazeloop/joint_states",
    "/gazeloop/joint_setpoints",
    "/gazeloop/timing",
]


def _run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    main(list(argv))
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def mock_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A 1 s recording of the mock rig, and the run's summary."""
    path = tmp_path_factory.mktemp("rec") / "mock.mcap"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "runtime.cli",
            "run",
            "--mock",
            "--duration",
            "1",
            "--record",
            str(path),
            "--json",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    return path, json.loads(proc.stdout)


def test_a_recording_holds_every_cycle_on_every_channel(mock_recording: tuple[Path, dict]) -> None:
    path, summary = mock_recording
    assert summary["recording"]["error"] is None and summary["recording"]["dropped_cycles"] == 0
    with Recording(path) as recording:
        counts = recording.message_counts()
        assert all(counts[t] == summary["cycles"] for t in PER_CYCLE), counts
        estimates = summary["counters"]["tracking"]["estimates"]
        assert counts["/gazeloop/estimate"] == counts["/gazeloop/target_pose"] == estimates
        assert counts["/gazeloop/truth"] >= summary["estimates_compared"]  # every answer the metrics got
        assert counts["/diagnostics"] == 2  # every second from the first cycle, and the final counts
        assert summary["recording"]["messages"] == sum(counts.values())
        recorded = recording.recorded_summary()
        assert recorded is not None and recorded["digest"] == summary["digest"]
        assert recorded["recording"] == {"cycles": 1000, "dropped_cycles": 0}
        assert recording.metadata["run"]["seed"] == "0" and "foxglove-sdk" in recording.metadata["versions"]
        assert dump_rig(mock_rig()) == recording.attachments()["rig.toml"].decode()


def test_outside_readers_decode_every_message_from_the_schemas_in_the_file(
    mock_recording: tuple[Path, dict],
) -> None:
    path, summary = mock_recording
    with open(path, "rb") as f:
        reader = make_reader(f)
        schemas = {s.name: s for s in reader.get_summary().schemas.values()}
        assert all(s.encoding == "ros2msg" for s in schemas.values())
        assert {"sensor_msgs/msg/JointState", "geometry_msgs/msg/PoseWithCovarianceStamped"} <= set(schemas)
        n_mcap = sum(1 for _ in reader.iter_messages())
    decoded = {}  # the last message of each topic
    n_rosbags = 0
    with AnyReader([path]) as bag:  # rosbags builds its types from the file's own schemas
        for connection, _, raw in bag.messages():
            decoded[connection.topic] = bag.deserialize(raw, connection.msgtype)
            n_rosbags += 1
    assert n_mcap == n_rosbags == summary["recording"]["messages"]
    joints = decoded["/gazeloop/joint_states"]
    assert list(joints.name) == ["left_pan", "left_tilt", "right_pan", "right_tilt"]
    frame = decoded["/gazeloop/left/frame"]
    assert frame.present and frame.windows[0].m00 > 0 and frame.header.frame_id == "left_camera"
    estimate = decoded["/gazeloop/estimate"]
    assert estimate.has_covariance and len(estimate.position_covariance) == 9
    assert decoded["/gazeloop/target_pose"].header.frame_id == "rig"


def test_replay_gives_the_recorded_digest_and_figures(mock_recording: tuple[Path, dict], capsys) -> None:
    path, summary = mock_recording
    replayed = _run_json(capsys, "replay", str(path), "--json")
    assert replayed["ok"] and replayed["digest"] == summary["digest"]
    assert replayed["replay"]["digest_matches"] and replayed["cycles"] == summary["cycles"]
    for key in ("position_rms_error_m", "gaze_rms_error_px", "position_nees"):
        assert replayed[key] == summary[key], key  # the recorded truth, given back exactly
    assert replayed["replay"]["estimates"]["compared"] == summary["counters"]["tracking"]["estimates"]
    assert replayed["replay"]["estimates"]["position_m_max"] == 0.0


def test_replay_with_a_changed_rig_says_how_the_estimates_moved(
    mock_recording: tuple[Path, dict], tmp_path: Path, capsys
) -> None:
    path, summary = mock_recording
    text = dump_rig(mock_rig()).replace("perspective_correction = true", "perspective_correction = false")
    assert text != dump_rig(mock_rig())
    rig = tmp_path / "retuned.toml"
    rig.write_text(text)
    replayed = _run_json(capsys, "replay", str(path), "--rig", str(rig), "--json")
    info = replayed["replay"]
    assert info["changed_settings"] == ["tracking.perspective_correction: True -> False"]
    assert replayed["digest"] != summary["digest"] and not info["digest_matches"] and replayed["ok"]
    assert info["estimates"]["compared"] > 900 and info["estimates"]["position_m_rms"] > 1e-5


def test_a_rig_that_cannot_replay_the_recording_is_refused(
    mock_recording: tuple[Path, dict], tmp_path: Path, capsys
) -> None:
    path, _ = mock_recording
    rig = tmp_path / "fast.toml"
    rig.write_text(dump_rig(mock_rig()).replace("rate_hz = 1000.0", "rate_hz = 500.0"))
    assert main(["replay", str(path), "--rig", str(rig)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("the recording ran at 1000 Hz: a replay needs the same rate") and "\n" not in err


@pytest.mark.parametrize(
    ("content", "says"),
    [
        (b"", "not an MCAP recording"),
        (b"not an mcap file at all", "not an MCAP recording"),
        (b"\x89MCAP0\r\n", "the recording was not finished"),
        (b"\x89MCAP0\r\n" + bytes(range(256)) * 4, "the recording was not finished"),
    ],
)
def test_what_is_not_a_recording_gets_one_line(tmp_path: Path, capsys, content: bytes, says: str) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    for argv in (["replay", str(bad)], ["record", "info", str(bad)]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"gazeloop: error: {bad}: {says}") and "\n" not in err, err


def test_record_info_says_what_the_file_holds(mock_recording: tuple[Path, dict], capsys) -> None:
    path, summary = mock_recording
    info = _run_json(capsys, "record", "info", str(path), "--json")
    assert info["cycles"] == 1000 and info["digest"] == summary["digest"] and info["dropped_cycles"] == 0
    assert info["channels"]["/gazeloop/left/frame"] == {
        "type": "gazeloop_msgs/msg/FeatureFrame",
        "messages": 1000,
    }
    assert main(["record", "info", str(path)]) == 0
    assert f"digest   {summary['digest']}" in capsys.readouterr().out


def test_a_realtime_run_with_pty_boards_replays_bit_for_bit(tmp_path: Path, capsys) -> None:
    rig = realtime_rig(tmp_path, boards="sim+pty")
    rig.write_text(rig.read_text().replace("spin_us = 1000.0", "spin_us = 200.0"))  # the readers need the GIL
    path = tmp_path / "pty.mcap"
    summary = _run_json(capsys, "run", str(rig), "--duration", "2", "--record", str(path), "--json")
    assert summary["cycles"] > 200 and summary["recording"]["error"] is None
    replayed = _run_json(capsys, "replay", str(path), "--json")
    assert replayed["digest"] == summary["digest"] and replayed["replay"]["digest_matches"]
    # the recorded run's skipped cycles are skipped again
    assert replayed["cycles"] == summary["cycles"] and replayed["skipped_cycles"] == summary["skipped_cycles"]


def test_a_realtime_run_with_can_heads_replays_bit_for_bit(
    tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(canopen.Network, "NOTIFIER_CYCLE", 0.05)  # a quick close
    rig_text = dump_rig(mock_rig()).replace('clock = "virtual"', 'clock = "realtime"')
    for view in VIEWS:
        rig_text = rig_text.replace(f'head = "sim://head/{view}"', f'head = "sim+can://head/{view}"')
    rig = tmp_path / "can.toml"
    rig.write_text(rig_text)
    path = tmp_path / "can.mcap"
    summary = _run_json(capsys, "run", str(rig), "--duration", "2", "--record", str(path), "--json")
    assert summary["cycles"] > 200 and summary["recording"]["error"] is None, summary["error"]
    replayed = _run_json(capsys, "replay", str(path), "--json")
    assert replayed["digest"] == summary["digest"] and replayed["replay"]["digest_matches"]


_KILLER = """
import os, signal, sys, time
from dataclasses import replace
from pathlib import Path
from runtime.config import mock_rig
from runtime.session import RunOptions, run_rig

def drained(deadline_s=120.0):
    # until no pipe this process writes holds unread bytes (FIONREAD), however slow the writer
    import fcntl, struct, termios
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        waiting = 0
        for fd in os.listdir("/proc/self/fd"):
            try:
                if os.readlink(f"/proc/self/fd/{{fd}}").startswith("pipe:"):
                    waiting += struct.unpack("i", fcntl.ioctl(int(fd), termios.FIONREAD, bytes(4)))[0]
            except OSError:
                pass
        if not waiting:
            return
        time.sleep(0.05)

class Killer:
    ran = 0

    def record(self, cycle):
        self.ran += 1
        if cycle.index >= {at}:  # the first cycle from {at} on (a real-time run may skip one)
            Path(sys.argv[1] + ".ran").write_text(str(self.ran))
            drained()  # the writer takes what was sent before the lights go out
            time.sleep(0.3)
            os.killpg(0, signal.SIGKILL) if {group} else os.kill(os.getpid(), signal.SIGKILL)

rig = mock_rig()
rig = replace(rig, loop=replace(rig.loop, clock="realtime"))
run_rig(rig, RunOptions(duration_s=10, record=Path(sys.argv[1])), recorders=[Killer()])
"""


def _killed_run(path: Path, *, at: int, group: bool) -> int:
    """A real-time mock run recording to ``path``, killed at cycle ``at``; the cycles it ran."""
    proc = subprocess.run(
        [sys.executable, "-c", _KILLER.format(at=at, group=group), str(path)],
        cwd=ROOT,
        start_new_session=True,  # its own process group, for killpg
        capture_output=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    return int(Path(f"{path}.ran").read_text())


def test_a_recording_killed_with_sigkill_is_recovered_but_for_its_last_100_ms(tmp_path: Path, capsys) -> None:
    path = tmp_path / "killed.mcap"
    ran = _killed_run(path, at=1500, group=True)  # the loop and the writer die together
    assert main(["record", "info", str(path)]) == 2
    assert "gazeloop record recover" in capsys.readouterr().err
    fixed = tmp_path / "fixed.mcap"
    assert main(["record", "recover", str(path), "-o", str(fixed)]) == 0
    assert " messages on " in capsys.readouterr().out
    kept = recording_info(fixed)
    assert ran - 100 <= kept["cycles"] < ran and not kept["finished"]  # 100 cycles: 100 ms at 1 kHz
    with AnyReader([fixed]) as bag:
        assert sum(1 for _ in bag.messages()) == sum(c["messages"] for c in kept["channels"].values())
    assert recover(fixed, tmp_path / "again.mcap")["stopped_at"] is None  # a finished file has no damage


def test_the_writer_finishes_the_file_when_the_run_dies_alone(tmp_path: Path) -> None:
    path = tmp_path / "orphan.mcap"
    ran = _killed_run(path, at=800, group=False)  # only the loop's process: the writer sees its input end
    with Recording(path) as recording:  # finished and indexed without repair
        assert recording.recorded_summary() is None
        # all but the loop's unsent cycles: at most 10, and the one it was killed in
        assert ran - 11 <= recording.message_counts()["/gazeloop/timing"] < ran


def test_a_writer_that_stops_reading_costs_cycles_counted_never_a_wait(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    from runtime.recording import tap

    monkeypatch.setattr(tap, "MAX_PENDING_BYTES", 64 * 1024)
    monkeypatch.setattr(tap, "WRITER_EXIT_S", 2.0)
    stuck = [sys.executable, "-c", "import time; print('ready', flush=True); time.sleep(60)"]
    monkeypatch.setattr(
        tap,
        "_start_writer",
        lambda path, live, publish, views, cpu: subprocess.Popen(
            stuck, stdin=subprocess.PIPE, stdout=subprocess.PIPE
        ),
    )
    summary = _run_json(
        capsys, "run", "--mock", "--duration", "3", "--record", str(tmp_path / "x.mcap"), "--json"
    )
    recording = summary["recording"]
    assert recording["dropped_cycles"] > 0 and recording["cycles"] + recording["dropped_cycles"] == 3000
    assert recording["error"].startswith("the writer did not")
    assert summary["ok"]  # the run itself went well: the recording says what it lost


def test_a_run_recorded_from_the_rig_file(tmp_path: Path, capsys) -> None:
    rig = tmp_path / "rig.toml"
    text = dump_rig(mock_rig())
    assert text.count('path = ""') == 1
    rig.write_text(text.replace('path = ""', 'path = "runs.mcap"'))
    summary = _run_json(capsys, "run", str(rig), "--duration", "0.2", "--json")
    assert summary["recording"]["path"] == str(tmp_path / "runs.mcap")  # relative to the rig file
    assert recording_info(tmp_path / "runs.mcap")["cycles"] == 200
    os.remove(tmp_path / "runs.mcap")


def test_log_records_from_any_thread_are_recorded_as_events(tmp_path: Path) -> None:
    import logging
    import threading

    from runtime.recording.schemas import typestore
    from runtime.session import RunOptions, run_rig

    class Talker:
        def record(self, cycle) -> None:
            if cycle.index == 100:
                logging.getLogger("gazeloop.test").warning("loop thread speaking")
            if cycle.index == 200:  # a driver's reader thread, as a reconnect is logged; INFO, as an EMCY
                thread = threading.Thread(
                    target=logging.getLogger("gazeloop.test").info, args=("EMCY 0x8611",)
                )
                thread.start()
                thread.join()

    path = tmp_path / "events.mcap"
    run_rig(mock_rig(), RunOptions(duration_s=0.5, record=path), recorders=[Talker()])
    store = typestore()
    with Recording(path) as recording:
        events = [
            store.deserialize_cdr(data, "rcl_interfaces/msg/Log")
            for _, _, data in recording.messages(["/gazeloop/events"])
        ]
    assert [(e.level, e.name, e.msg) for e in events] == [
        (30, "gazeloop.test", "loop thread speaking"),
        (20, "gazeloop.test", "EMCY 0x8611"),
    ]
    assert logging.getLogger("gazeloop").level == logging.NOTSET  # as it was before the run


def test_the_replay_clock_skips_what_the_recorded_run_skipped_its_last_cycles_included() -> None:
    from runtime.replay import ReplayClock
    from runtime.scheduler import Scheduler

    recorded = [0, 1, 2, 5, 6]  # 3, 4 skipped after a stall; 7 and 8 at the end

    class Inputs:  # what CycleInputs tells the clock: the next cycle the recording holds
        def __init__(self) -> None:
            self.loaded = -1

        def next_index(self) -> int | None:
            return next((i for i in recorded if i > self.loaded), None)

    inputs = Inputs()

    class Load:  # as a replay device's read does, cycle by cycle
        def record(self, cycle) -> None:
            inputs.loaded = cycle.index

    ran: list[int] = []

    class Ran:
        def record(self, cycle) -> None:
            ran.append(cycle.index)

    scheduler = Scheduler(ReplayClock(1_000_000, inputs, end=9), 1_000_000, {}, {}, [], [Load(), Ran()])
    timings = scheduler.run(9)
    assert ran == recorded and timings.skipped_cycles == 4 and timings.missed_deadlines == 2


def test_a_recording_that_cannot_start_is_one_line_before_any_device_opens(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    from runtime.recording import tap

    failing = [sys.executable, "-c", 'print(\'{"error": "cannot write it: disk on fire"}\')']
    monkeypatch.setattr(
        tap,
        "_start_writer",
        lambda path, live, publish, views, cpu: subprocess.Popen(
            failing, stdin=subprocess.PIPE, stdout=subprocess.PIPE
        ),
    )
    path = tmp_path / "x.mcap"
    assert main(["run", "--mock", "--duration", "0.1", "--record", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"gazeloop: error: {path}: could not start: cannot write it: disk on fire"


def test_a_path_the_file_system_refuses_is_one_line(tmp_path: Path, capsys) -> None:
    too_long = tmp_path / ("x" * 300 + ".mcap")
    with pytest.raises(SystemExit) as stopped:  # refused with the command line, before any work
        main(["run", "--mock", "--duration", "0.1", "--record", str(too_long)])
    assert stopped.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("File name too long (see gazeloop run --help)") and "\n" not in err, err


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one CPU: nowhere else to go")
def test_the_writer_keeps_off_the_loops_cpu() -> None:
    loop_cpu = min(os.sched_getaffinity(0))
    writer = subprocess.Popen(
        [sys.executable, "-m", "runtime.recording.writer", "--views", "a,b", "--avoid-cpu", str(loop_cpu)],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert writer.stdout.readline().startswith("ready")
        assert os.sched_getaffinity(writer.pid) == os.sched_getaffinity(0) - {loop_cpu}
    finally:
        writer.communicate("", timeout=60)
