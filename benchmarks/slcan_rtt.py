"""Round trip of one CAN frame through the simulated slcan adapter, as a host sees it.

    python benchmarks/slcan_rtt.py [--frames N]

host (this process) -> pty -> adapter process -> virtual bus -> EchoNode ->
adapter -> pty -> host, one frame at a time, then a burst of 64 frames sent
back to back (the receive side of a cycle's TPDOs); for python-can's own
``slcanBus`` and gazeloop's ``BufferedSlcanBus`` (drivers/cia402/slcan.py),
alternating blocks, side by side in one run.  Prints p50/p99/max of the round
trip and the host CPU per received frame, us.  Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import can
import numpy as np
from can.interfaces.slcan import slcanBus

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.cia402.slcan import BufferedSlcanBus
from sim_backends.links.slcan_pty import spawn_slcan_pty

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=1000, help="round trips measured (1000)")
    args = parser.parse_args()
    buses = {"python-can slcanBus": slcanBus, "BufferedSlcanBus": BufferedSlcanBus}
    rtts: dict[str, list[float]] = {name: [] for name in buses}
    cpu: dict[str, list[float]] = {name: [] for name in buses}
    with spawn_slcan_pty("sim_backends.links.slcan:EchoNode", cwd=ROOT) as proc:
        for block in range(4):
            for name, bus_class in buses.items():
                bus = bus_class(channel=proc.path, bitrate=1_000_000, sleep_after_open=0)
                try:
                    rtts[name] += _round_trips(bus, args.frames // 4, warm_up=25 if block == 0 else 0)
                    cpu[name].append(_burst_cpu_per_frame(bus, 64))
                finally:
                    bus.shutdown()
    for name in buses:
        p50, p99, worst = np.percentile(rtts[name], [50, 99, 100])
        print(
            f"{name:20s} round trip p50 {p50:5.0f} us, p99 {p99:5.0f} us, max {worst:6.0f} us;"
            f" burst receive {np.median(cpu[name]):5.1f} us CPU per frame"
        )
    return 0


def _round_trips(bus: can.BusABC, frames: int, warm_up: int) -> list[float]:
    out = []
    for i in range(warm_up + frames):
        msg = can.Message(arbitration_id=0x100, data=i.to_bytes(8, "little"), is_extended_id=False)
        start = time.perf_counter()
        bus.send(msg)
        reply = bus.recv(1.0)
        elapsed = time.perf_counter() - start
        if reply is None or bytes(reply.data) != bytes(msg.data):
            raise RuntimeError(f"frame {i}: no or wrong answer: {reply}")
        if i >= warm_up:
            out.append(elapsed * 1e6)
    return out


def _burst_cpu_per_frame(bus: can.BusABC, frames: int) -> float:
    """Send ``frames`` back to back, wait until the echoes are all in the pty, then time receiving them."""
    for i in range(frames):
        bus.send(can.Message(arbitration_id=0x100, data=i.to_bytes(4, "little"), is_extended_id=False))
    time.sleep(0.05)
    start = time.process_time()
    got = sum(1 for _ in range(frames) if bus.recv(1.0) is not None)
    if got != frames:
        raise RuntimeError(f"burst: {got} of {frames} echoes")
    return (time.process_time() - start) / frames * 1e6


if __name__ == "__main__":
    sys.exit(main())
