"""The mock rig with its boards behind real ptys: simulated firmware in child processes, real driver.

The loop sleeps most of each period here (``spin_us = 200``): a busy-waiting loop would starve the
driver's reader thread of the interpreter lock (``sim_backends/transported.py``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.errors import ConfigurationError
from drivers.registry import open_board
from firmware_protocol import SelfWindowMode
from runtime.cli import main
from runtime.config import dump_rig, mock_rig
from sim_backends.head_angles import MAX_EXTRAPOLATION_S, AnglePublisher, AngleReader
from tests.sim_contexts import mock_context


def _transported_rig(tmp_path: Path, scheme: str) -> Path:
    text = dump_rig(mock_rig()).replace("sim://board/", f"{scheme}://board/")
    text = text.replace('clock = "virtual"', 'clock = "realtime"').replace(
        "spin_us = 1000.0", "spin_us = 200.0"
    )
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def test_mock_rig_tracks_through_real_ptys(tmp_path: Path, capsys) -> None:
    """Frames cross the ptys intact and the loop tracks with them.

    The estimate count is loosely bounded: on this 2-core VM the share of cycles
    with a pair of fresh frames varies from run to run (30-95 %) with how promptly
    the driver threads get the interpreter lock.  The accuracy is not: 5 s runs
    give 0.27-0.31 % of range, as in process (0.27 %); runs of 0.5-1.6 % were a
    bug (the head angles' shared record read torn, now its own test below),
    docs/benchmarks.md.  With a busy process beside it a 3 s run gave up to
    0.75 %: the bound leaves room for a loaded CI machine.
    """
    main(["run", str(_transported_rig(tmp_path, "sim+pty")), "--duration", "3", "--json"])
    summary = json.loads(capsys.readouterr().out)
    tracking = summary["counters"]["tracking"]
    assert tracking["estimates"] > 0.25 * summary["cycles"], summary["error"]
    worst = {k: summary[k] for k in ("position_max_error_m", "position_max_error_at_s", "missed_deadlines")}
    assert summary["position_rms_error_pct"] < 1.5, (worst, tracking, summary["counters"]["board.left"])
    for view in ("left", "right"):
        board = summary["counters"][f"board.{view}"]
        assert board["feature_frames"] > 2000 and board["crc_errors"] == 0 and board["reconnects"] == 0
        # The link counters outlive the closed link (they were 0 in the summary once).
        assert (
            board["frames"] >= board["feature_frames"] and board["bytes"] > 16 * board["frames"]
        )  # 16: the header alone


def test_geometry_the_firmware_cannot_reproduce_is_refused() -> None:
    context = mock_context("left")
    wide = context.intrinsics._replace(fx=150.0)
    from dataclasses import replace

    with pytest.raises(ConfigurationError, match="mock rig's cameras and mounts only"):
        open_board("sim+pty://board/left", replace(context, intrinsics=wide))


def test_head_angles_round_trip_between_writer_and_reader() -> None:
    now = [100.0]
    publisher = AnglePublisher("test", clock=lambda: now[0])
    try:
        reader = AngleReader(publisher.path)
        assert reader.read() is None and reader.angles_at(100.0) is None
        publisher.publish(0.0, 0.1, -0.2, running=False)  # the starting angles: no write time
        assert reader.angles_at(123.0) == (0.0, 0.1, -0.2)  # loop time unknown yet: the record's
        now[0] = 100.0002
        publisher.publish(0.0, 0.1, -0.2)  # cycle 0, run at monotonic 100.0002
        now[0] = 100.0013
        publisher.publish(0.001, 0.2, -0.1)  # cycle 1, 0.1 ms later than cycle 0's lag
        record = reader.read()
        assert record is not None and record[:3] == (0.001, 0.2, -0.1)
        assert record.pan_rate == pytest.approx(100.0) and record.tilt_rate == pytest.approx(100.0)
    finally:
        publisher.close()
    assert not Path(publisher.path).exists()


def test_head_angles_place_an_exposure_on_the_loop_time_axis() -> None:
    """The loop epoch is the smallest write lag seen; an exposure is rendered at its loop time with
    the head moved on at the record's rates, also when the loop stalled (bounded extrapolation)."""
    now = [50.0]
    publisher = AnglePublisher("test", clock=lambda: now[0])
    try:
        reader = AngleReader(publisher.path)
        for k, lag in enumerate((0.0003, 0.0001, 0.0002)):  # cycle k at loop time k ms
            now[0] = 50.0 + k * 0.001 + lag
            publisher.publish(k * 0.001, 0.01 * k, -0.02 * k)  # 10 rad/s and -20 rad/s
            reader.read()
        # the epoch is 50.0001 (cycle 1's lag); an exposure at monotonic 50.0026 is loop time 2.5 ms
        time, pan, tilt = reader.angles_at(50.0026)
        assert time == pytest.approx(0.0025)
        assert pan == pytest.approx(0.02 + 10 * 0.0005) and tilt == pytest.approx(-0.04 - 20 * 0.0005)
        # a loop stalled 40 ms after cycle 2: the head is moved on by at most MAX_EXTRAPOLATION_S
        time, pan, _ = reader.angles_at(50.0421)
        assert time == pytest.approx(0.042)
        assert pan == pytest.approx(0.02 + 10 * MAX_EXTRAPOLATION_S)
    finally:
        publisher.close()


def test_the_rig_self_window_mode_reaches_the_driver_of_the_child_board() -> None:
    """tracking.self_window = 3d: the driver behind sim+pty configures the firmware in 3D mode."""
    board = open_board("sim+pty://board/left", replace(mock_context("left"), self_window="3d"))
    assert board.options.mode == SelfWindowMode.MODE_3D  # type: ignore[attr-defined]
    board.close()  # never configured: no child process was started


_TORN_READER = """
import sys, time
from sim_backends.head_angles import AngleReader
reader = AngleReader(sys.argv[1])
missing = torn = reads = 0
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    record = reader.read()
    reads += 1
    if record is None:
        missing += 1
    elif not (record.pan == 2 * record.time and record.tilt == -record.time):
        torn += 1
print(reads, missing, torn)
"""


def test_a_reader_in_another_process_never_sees_a_partial_record() -> None:
    """The writer publishes as fast as it can while a child process reads: every read is a whole
    record (its fields belong together) and never "nothing published" once something was."""
    publisher = AnglePublisher("torn")
    try:
        publisher.publish(0.0, 0.0, -0.0, running=False)
        child = subprocess.Popen(
            [sys.executable, "-c", _TORN_READER, publisher.path, "1.0"],
            cwd=Path(__file__).resolve().parents[1],
            stdout=subprocess.PIPE,
            text=True,
        )
        k = 0
        while child.poll() is None:
            k += 1
            t = k * 1e-3
            publisher.publish(t, 2 * t, -t)
        reads, missing, torn = map(int, child.communicate()[0].split())
    finally:
        publisher.close()
    assert reads > 1000 and k > 1000
    assert (missing, torn) == (0, 0)
