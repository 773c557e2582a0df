"""Pulling the plug: the simulated drives' process (`gazeloop sim pantilt --slcan-pty`) is killed
while `gazeloop run` drives them through python-can's slcan driver on a real pty.  The run must
name the drives it lost, stop, exit non-zero with one clear line, and leave no process behind.
And garbage on the wire: an adapter that sends malformed lines between its frames costs a run
nothing but a count."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.rig_processes import ROOT, RunProcess, drives, realtime_rig


def test_killing_the_drives_process_mid_run_names_the_lost_drives_and_stops(tmp_path: Path) -> None:
    # the left drives' process is the one we kill: leaving its block reports status -9
    with drives("3,4") as right, pytest.raises(RuntimeError, match="status -9"), drives("1,2") as left:
        run = RunProcess(realtime_rig(tmp_path, slcan_heads=(left.path, right.path)), duration_s=60)
        try:
            run.wait_until_cycling()
            left.process.send_signal(signal.SIGKILL)  # the plug
            status, out, err = run.finish()
        finally:
            run.kill()
        assert status == 1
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


def test_malformed_lines_from_the_adapter_are_counted_and_the_run_goes_on(tmp_path: Path) -> None:
    with drives("1,2", "--malformed-every", "25") as left, drives("3,4") as right:
        rig = realtime_rig(tmp_path, slcan_heads=(left.path, right.path))
        done = subprocess.run(
            [sys.executable, "-m", "runtime.cli", "run", str(rig), "--duration", "1", "--json"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
    assert "Traceback" not in done.stderr, done.stderr
    summary = json.loads(done.stdout)
    assert summary["cycles"] > 0 and summary["interrupted"] is None, summary
    assert "CAN bus" not in (summary["error"] or ""), summary["error"]  # no fault from the garbage
    assert summary["counters"]["head.left"]["bus_malformed_lines"] > 0, summary["counters"]["head.left"]
    assert summary["counters"]["head.right"]["bus_malformed_lines"] == 0
