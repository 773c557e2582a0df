"""A board lost mid-run for good: the run goes on (the heads hold without vision), and its verdict
names the board, when its link was lost and why, instead of blaming the target's visibility."""

from __future__ import annotations

import re
import threading
import time
from dataclasses import replace

import pytest

from drivers import registry
from drivers.registry import DeviceAddress, DeviceContext
from runtime.config import mock_rig
from runtime.scheduler import Cycle
from runtime.session import RunOptions, run_rig
from sim_backends.transported import TransportedBoard, open_transported_board

BOARDS: dict[str, TransportedBoard] = {}


def _kept_board(address: DeviceAddress, context: DeviceContext) -> TransportedBoard:
    """``open_transported_board``, keeping each board so that the test can reach its firmware."""
    BOARDS[context.name] = board = open_transported_board(address, context)
    return board


class KillFirmware:
    """A recorder that kills the left board's firmware process at cycle ``index`` (or the first
    after it: a late loop skips cycles) and holds that cycle until the board reports the outage (a
    bounded poll: the reader thread runs meanwhile)."""

    def __init__(self, index: int) -> None:
        self.index = index
        self.killed = False
        self.seen: str | None = None

    def record(self, cycle: Cycle) -> None:
        if self.killed or cycle.index < self.index:
            return
        self.killed = True
        board = BOARDS["left"]
        assert board.firmware is not None
        board.firmware.process.kill()
        tick = threading.Event()
        deadline = time.monotonic() + 30.0
        while (outage := board.outage()) is None and time.monotonic() < deadline:
            tick.wait(0.005)
        self.seen = outage


def test_a_board_killed_mid_run_fails_the_run_naming_it(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = registry.BOARDS["sim+pty"]
    kept = replace(
        spec, module="tests.test_session_outage", factory="_kept_board", check=f"{spec.module}:{spec.check}"
    )
    monkeypatch.setitem(registry.BOARDS, "sim+pty", kept)
    rig = mock_rig()
    views = tuple(replace(v, board=f"sim+pty://board/{v.name}") for v in rig.view)
    # a loop that sleeps most of each period, so the driver threads get the interpreter (test_transported)
    rig = replace(
        rig,
        view=views,
        loop=replace(rig.loop, clock="realtime"),
        realtime=replace(rig.realtime, spin_us=200.0),
    )
    killer = KillFirmware(index=300)
    result = run_rig(rig, RunOptions(duration_s=1.0), [killer])
    assert killer.seen is not None, "the board never reported its lost link"
    summary = result.summary
    assert not result.ok
    error = summary["error"]
    assert re.fullmatch(
        r"board left: link to serial:///dev/pts/\d+ lost at \d+\.\d\d s \(.+\);"
        r" the simulated firmware exited with status -9, not back by the end of the run",
        error,
    ), error
    left, right = summary["counters"]["board.left"], summary["counters"]["board.right"]
    assert left["link_errors"] == 1 and left["reconnects"] == 0
    assert right["link_errors"] == 0
