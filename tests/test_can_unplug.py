"""Pulling the plug: the simulated drives' process (`gazeloop sim pantilt --slcan-pty`) is killed
while `gazeloop run` drives them through python-can's slcan driver on a real pty.  The run must
name the drives it lost, stop, exit non-zero with one clear line, and leave no process behind."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from runtime.config import dump_rig, mock_rig, parse_rig
from sim_backends.links.pty_server import DeviceProcess, spawn_device_process

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 500.0  # the slcan pty chain answers a SYNC in ~0.7 ms on this VM: too slow for 1 kHz


@contextlib.contextmanager
def drives(nodes: str) -> Iterator[DeviceProcess]:
    argv = [sys.executable, "-m", "runtime.cli", "sim", "pantilt", "--slcan-pty", "--nodes", nodes]
    with spawn_device_process([*argv, "--stdin-eof-stops"], cwd=ROOT) as proc:
        yield proc


def _rig_file(tmp_path: Path, left: str, right: str) -> Path:
    text = dump_rig(mock_rig())
    text = text.replace('head = "sim://head/left"', f'head = "can://slcan/{left}?sleep_after_open=0"')
    text = text.replace('head = "sim://head/right"', f'head = "can://slcan/{right}?sleep_after_open=0"')
    text = text.replace('clock = "virtual"', 'clock = "realtime"').replace(
        "rate_hz = 1000.0", f"rate_hz = {RATE_HZ}"
    )
    # 5 cycles (10 ms at 500 Hz) is what a lab sets; a stall of this VM once outlasted it a quarter
    # second into a CI run, before the kill.  The test is about the kill: 50 cycles (0.1 s).
    text = text.replace("tpdo_timeout_cycles = 5", "tpdo_timeout_cycles = 50")
    assert "tpdo_timeout_cycles = 50" in text
    parse_rig(text)  # the edits made a valid rig
    path = tmp_path / "can-rig.toml"
    path.write_text(text)
    return path


def test_killing_the_drives_process_mid_run_names_the_lost_drives_and_stops(tmp_path: Path) -> None:
    # the left drives' process is the one we kill: leaving its block reports status -9
    with drives("3,4") as right, pytest.raises(RuntimeError, match="status -9"), drives("1,2") as left:
        rig = _rig_file(tmp_path, left.path, right.path)
        run = subprocess.Popen(
            [sys.executable, "-m", "runtime.cli", "run", str(rig), "--duration", "30"],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            time.sleep(3.0)  # configure + activate take ~0.2 s: the loop is cycling by now
            assert run.poll() is None, run.communicate()
            left.process.send_signal(signal.SIGKILL)  # the plug
            out, err = run.communicate(timeout=20)
        finally:
            if run.poll() is None:
                run.kill()
                run.wait()
        assert run.returncode == 1
        assert "Traceback" not in err
        failure = out.strip().splitlines()[-1]
        # Which watchdog speaks first depends on the machine: usually the broken pty ("CAN bus
        # slcan/...: lost left pan (node 1), left tilt (node 2)"), on a loaded one the TPDO timeout
        # ("head left: left pan (node 1): no position (TPDO1) ...; left tilt (node 2): ...").
        # Either way one line naming both lost drives and none of the other head's.
        assert failure.startswith(("run failed: CAN bus slcan/", "run failed: head left: ")), failure
        assert "left pan (node 1)" in failure and "left tilt (node 2)" in failure, failure
        assert "node 3" not in failure and "node 4" not in failure, failure
    assert left.process.poll() is not None and right.process.poll() is not None  # nothing left running
