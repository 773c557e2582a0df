"""Latency of a feature frame from the simulated board's send to the loop's ``read()``, over a real pty.

The simulated CPV firmware runs in a child process behind a pseudo-terminal
(``sim_backends.links.pty_server``); the host side is the real serial driver
(``drivers.cpv_board.CpvBoard``, pyserial).  The benchmark polls ``read()``
back to back, as fast as it can, so a frame is seen within a few
microseconds of being available to the loop; for each new frame it records
``now - exposure_time``, both on the run's clock (the driver maps the
device's exposure time through its clock fit).  The firmware sends a frame
``device_latency_s`` after its exposure (``min(sim.board.latency_s, period / 4)``,
SPEC.md C7.4), so ``send -> read() = (now - exposure) - device_latency_s``.

What it includes: the firmware's own lateness (its select wake-up, rendering
the frame), its write, the pty, the driver's reader thread
waking, COBS + CRC decode, the hand-over to ``read()``, and the clock fit's
error (a few microseconds, see the conformance suite's C9.2).  In the real
loop ``read()`` runs once per cycle, which adds up to one period on top.
Benchmarks are not tests: nothing here asserts a time.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from drivers.cpv_board import open_cpv_board
from drivers.registry import DeviceContext, parse_address
from runtime.config import mock_rig
from sim_backends.cpv_firmware import settings_from_options
from sim_backends.links.pty_server import spawn_pty_device

REPO = Path(__file__).resolve().parent.parent
FIRMWARE = "sim_backends.cpv_firmware:make_device"
FRAME_RATE_HZ = 1000


def _context() -> DeviceContext:
    rig = mock_rig()
    return rig.device_context(rig.view[0], seed=0, shared={})


def run(seconds: float = 3.0) -> dict[str, object]:
    """Stream for ``seconds`` and return the latency percentiles, us."""
    options = (f"frame_rate={FRAME_RATE_HZ}", "seed=1")
    settings = settings_from_options(options)
    device_latency_s = min(settings.board.latency_s, 0.25 / FRAME_RATE_HZ)
    latencies = []
    with spawn_pty_device(FIRMWARE, *options, cwd=REPO) as device:
        board = open_cpv_board(parse_address(f"serial://{device.path}"), _context())
        try:
            board.configure()
            board.activate()
            t0 = time.monotonic()
            end = t0 + seconds
            while (now := time.monotonic()) < end:
                time.sleep(0)  # let the reader thread have the GIL, as the loop's clock does while it waits
                frame = board.read(now - t0, 1.0 / FRAME_RATE_HZ)
                if frame is not None:
                    latencies.append((now - t0) - frame.exposure_time - device_latency_s)
            counters = board.counters()
        finally:
            board.close()
    values = np.array(latencies[FRAME_RATE_HZ // 10 :]) * 1e6  # skip the first 0.1 s: the fit settles
    p50, p99 = np.percentile(values, [50, 99]).tolist() if len(values) else (float("nan"),) * 2
    return {
        "frames": len(values),
        "seconds": seconds,
        "device_latency_us": device_latency_s * 1e6,
        "send_to_read_us": {"p50": p50, "p99": p99, "max": float(values.max()) if len(values) else None},
        "superseded": counters["superseded"],
        "dropped": counters["dropped"],
    }


def table(result: dict[str, object]) -> str:
    lat = result["send_to_read_us"]
    assert isinstance(lat, dict)
    return "\n".join(
        [
            f"feature frame, simulated board send -> CpvBoard.read(), pty, {FRAME_RATE_HZ} Hz"
            f" ({result['frames']} frames)",
            f"  p50 {lat['p50']:8.1f} us   p99 {lat['p99']:8.1f} us   max {lat['max']:8.1f} us",
            f"  superseded {result['superseded']}, dropped {result['dropped']}"
            " (read() is polled back to back here; the loop reads once per cycle)",
        ]
    )
