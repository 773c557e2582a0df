"""Stopping ``gazeloop run`` with SIGTERM, SIGHUP or SIGINT mid-run, end to end: real processes,
real ptys, the real CAN driver over python-can's slcan interface against ``gazeloop sim pantilt``.

After the stop the drives are read from a separate process over the same pty, with python-can and
canopen: none may be left operation enabled or NMT operational.  A rig with ``sim+pty://`` boards
must leave no firmware process and no shared-memory file behind."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.rig_processes import ROOT, RunProcess, drives, realtime_rig

# A separate process reads each drive over the pty: statusword (0x6041) by SDO and the NMT state
# its heartbeat reports, with python-can's own slcan interface and canopen.
READ_DRIVES = """
import json, sys, canopen
path, nodes = sys.argv[1], [int(n) for n in sys.argv[2].split(",")]
network = canopen.Network()
network.connect(interface="slcan", channel=path, bitrate=1000000, sleep_after_open=0)
try:
    states = {}
    for node_id in nodes:
        node = network.add_node(node_id, canopen.ObjectDictionary())
        node.sdo.RESPONSE_TIMEOUT = 1.0
        statusword = int.from_bytes(node.sdo.upload(0x6041, 0), "little")
        states[node_id] = {"statusword": statusword, "nmt": node.nmt.wait_for_heartbeat(timeout=5.0)}
    print(json.dumps(states))
finally:
    network.disconnect()
"""
OPERATION_ENABLED_MASK, OPERATION_ENABLED = 0x006F, 0x0027  # CiA 402 statusword bits


def _read_drives(path: str, nodes: str) -> dict[str, dict]:
    done = subprocess.run(
        [sys.executable, "-c", READ_DRIVES, path, nodes],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def _assert_stopped(states: dict[str, dict]) -> None:
    for node, state in states.items():
        statusword = state["statusword"]
        assert statusword & OPERATION_ENABLED_MASK != OPERATION_ENABLED, (node, hex(statusword))
        assert state["nmt"] == "PRE-OPERATIONAL", (node, state)


@pytest.mark.parametrize(
    ("signals", "status"),
    [
        ((signal.SIGTERM,), 143),
        ((signal.SIGHUP,), 129),
        ((signal.SIGINT, signal.SIGINT), 130),  # a second Ctrl-C while stopping skips nothing
    ],
    ids=["SIGTERM", "SIGHUP", "SIGINT twice"],
)
def test_a_stop_signal_mid_run_leaves_the_can_drives_stopped(
    tmp_path: Path, signals: tuple[signal.Signals, ...], status: int
) -> None:
    with drives("1,2") as left, drives("3,4") as right:
        rig = realtime_rig(tmp_path, slcan_heads=(left.path, right.path))
        run = RunProcess(rig, "--json")
        try:
            run.wait_until_cycling()
            for sig in signals:
                run.process.send_signal(sig)
            code, out, err = run.finish()
        finally:
            run.kill()
        assert code == status, (out, err)
        assert "Traceback" not in err, err
        summary = json.loads(out)  # exactly one JSON object on stdout
        assert summary["interrupted"] == signals[0].name and summary["ok"] is False
        assert summary["cycles"] > 0, summary
        assert f"stopped by {signals[0].name}; devices stopped" in err
        _assert_stopped(_read_drives(left.path, "1,2"))
        _assert_stopped(_read_drives(right.path, "3,4"))


def _children(pid: int) -> set[int]:
    children: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        children |= {int(c) for c in (task / "children").read_text().split()}
    return children


def _shared_memory_files(pid: int) -> set[str]:
    names = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(OSError):
            target = os.readlink(fd)
            if target.startswith("/dev/shm/"):
                names.add(target)
    return names


def test_sigterm_mid_run_leaves_no_firmware_process_or_shared_memory_file(tmp_path: Path) -> None:
    rig = realtime_rig(tmp_path, boards="sim+pty")
    run = RunProcess(rig)
    try:
        run.wait_until_cycling()
        firmware = _children(run.process.pid)
        files = _shared_memory_files(run.process.pid)
        run.process.send_signal(signal.SIGTERM)
        code, out, err = run.finish()
    finally:
        run.kill()
    assert code == 143, (out, err)
    assert "Traceback" not in err, err
    assert "run failed: stopped by SIGTERM" in out  # the summary, then why it ended
    assert len(firmware) == 2 and len(files) == 2, (firmware, files)
    assert not [p for p in firmware if Path(f"/proc/{p}").exists()], "a firmware process outlived the run"
    assert not [f for f in files if Path(f).exists()], "a shared-memory file outlived the run"


def test_sigterm_during_the_drive_conformance_suite_leaves_the_drives_stopped() -> None:
    """Wherever the signal lands in the suite (its steps, or its leaving), the drives end disabled
    and pre-operational: the assertion holds for any moment, so the moment need not be exact."""
    with drives("1,2") as bench:
        suite = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "runtime.cli",
                "conformance",
                f"can://slcan/{bench.path}?sleep_after_open=0&node=1&node=2",
                "--duration",
                "5",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            time.sleep(2.0)  # somewhere in the suite's steps on most machines
            suite.send_signal(signal.SIGTERM)
            out, err = suite.communicate(timeout=60)
        finally:
            if suite.poll() is None:
                suite.kill()
                suite.wait()
        assert suite.returncode == 143, (out, err)
        assert "Traceback" not in err and err.strip().splitlines()[-1].endswith("stopped by SIGTERM"), err
        _assert_stopped(_read_drives(bench.path, "1,2"))


@pytest.mark.parametrize(
    ("argv", "sig", "status"),
    [
        (["sim", "cpv", "--pty"], signal.SIGHUP, 129),
        (["sim", "cpv", "--tcp", "127.0.0.1:0"], signal.SIGTERM, 143),
        (["sim", "pantilt", "--slcan-pty", "--nodes", "1"], signal.SIGINT, 130),
    ],
    ids=["cpv pty SIGHUP", "cpv tcp SIGTERM", "pantilt SIGINT"],
)
def test_a_device_server_reports_the_signal_that_stopped_it(
    argv: list[str], sig: signal.Signals, status: int
) -> None:
    server = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", *argv],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert server.stdout is not None
        address = server.stdout.readline()  # printed once it serves
        assert address.strip(), server.communicate(timeout=60)
        server.send_signal(sig)
        _, err = server.communicate(timeout=60)
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
    assert server.returncode == status, err
    assert "Traceback" not in err, err
