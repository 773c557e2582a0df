"""CpvBoard against the real simulated firmware (``sim_backends.cpv_firmware``) on a pty and on USB."""

from __future__ import annotations

import threading
import time

import pytest

from drivers.cpv_board import CpvBoard
from drivers.registry import open_board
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
