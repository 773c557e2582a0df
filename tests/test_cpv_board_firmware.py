"""CpvBoard against the real simulated firmware (``sim_backends.cpv_firmware``) on a pty and on USB."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import pytest

from drivers.cpv_board import CpvBoard
from drivers.errors import ConfigurationError
from drivers.registry import open_board
from drivers.types import BoardRequest, EpipolarMask, WindowFlags
from sim_backends.links.pty_server import PtyServer
from sim_backends.links.usb import SimUsbBackend, SimUsbDevice
from tests.test_cpv_board import context, wait_until

cpv_firmware = pytest.importorskip("sim_backends.cpv_firmware")


def _stream(board: CpvBoard, seconds: float) -> list[tuple[int, float, float]]:
    """Call read() like a 1 kHz loop for ``seconds``: (frame_id, exposure_time, run time at read)."""
    t0 = time.monotonic()
    board.read(0.0, 0.001)  # fixes the run clock: run time = monotonic - t0
    got = []
    tick = threading.Event()
    while (now := time.monotonic() - t0) < seconds:
        frame = board.read(now, 0.001)
        if frame is not None:
            got.append((frame.frame_id, frame.exposure_time, now))
        tick.wait(0.001)
    return got


def test_sim_firmware_on_a_pty_streams_with_mapped_exposures() -> None:
    with PtyServer(lambda: cpv_firmware.make_device("seed=2", "offset_s=500", "drift_ppm=80")) as server:
        board = open_board(f"serial://{server.path}", context())
        assert isinstance(board, CpvBoard)
        board.configure()
        assert board.capabilities is not None and board.capabilities["firmware_name"] == "gazeloop-sim"
        board.activate()
        got = _stream(board, 0.6)
        counters = board.counters()
        board.close()
    assert len(got) > 100
    ids = [g[0] for g in got]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    # Each exposure happened before the read that delivered it, and not long before (latency).
    latencies = [now - exposure for _, exposure, now in got]
    assert min(latencies) > -0.0005 and sorted(latencies)[len(latencies) // 2] < 0.01, latencies[:5]
    assert counters["crc_errors"] == 0 and counters["naks"] == 0 and counters["status"] >= 5


def test_sim_firmware_over_usb_survives_unplug() -> None:
    sim = SimUsbDevice(lambda: cpv_firmware.make_device("seed=3"))
    ctx = context()
    ctx.shared["usb_backend"] = SimUsbBackend([sim])
    board = open_board("usb://1209:0001", ctx)
    board.configure()
    board.activate()
    assert wait_until(lambda: board.counters()["feature_frames"] >= 20)
    sim.unplug()
    assert wait_until(lambda: not board.connected)  # type: ignore[attr-defined]
    sim.replug()
    assert wait_until(lambda: board.counters()["reconnects"] == 1, 3.0)
    before = board.counters()["feature_frames"]
    assert wait_until(lambda: board.counters()["feature_frames"] > before + 20)
    board.deactivate()
    board.close()


def test_3d_masks_reach_the_firmware_and_frontier_points_come_back() -> None:
    """tracking.self_window = 3d: the driver configures 3D mode, sends each BoardRequest's mask as
    MASK_UPDATE, and hands out the frontier points the firmware computes about its epipole."""
    epipole = (-3000.0, 63.5)
    lines = []
    for row in (40.0, 90.0):  # two lines through the epipole, around the target (rows ~48-79)
        slope = (row - epipole[1]) / (64.0 - epipole[0])
        lines.append((slope, -1.0, epipole[1] - slope * epipole[0]))
    request = BoardRequest(mask=EpipolarMask(epipole, lines[0], lines[1], 1))
    with PtyServer(lambda: cpv_firmware.make_device("seed=4")) as server:
        board = open_board(f"serial://{server.path}", replace(context(), self_window="3d"))
        board.configure()
        board.activate()
        t0 = time.monotonic()
        board.read(0.0, 0.001)
        masked = []
        tick = threading.Event()
        while (now := time.monotonic() - t0) < 0.5:
            frame = board.read(now, 0.001)
            if frame is not None:
                window = frame.windows[0]
                masked.append((bool(window.flags & WindowFlags.MASKED), window.frontier))
            board.write(now, 0.001, request)
            tick.wait(0.001)
        counters = board.counters()
        board.close()
    assert counters["naks"] == 0
    assert len(masked) > 100
    late = masked[len(masked) // 2 :]
    assert all(flag for flag, _ in late)
    for _, frontier in late:
        assert frontier is not None
        rows = frontier[1], frontier[3]
        assert min(rows) >= 40 and max(rows) <= 90


def test_a_3d_rig_refuses_a_board_address_that_asks_another_mode() -> None:
    with pytest.raises(ConfigurationError, match=r"tracking\.self_window is 3d"):
        open_board("serial:///dev/null?mode=2d", replace(context(), self_window="3d"))
