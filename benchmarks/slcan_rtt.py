"""Round trip of one CAN frame through the simulated slcan adapter, as a host sees it.

    python benchmarks/slcan_rtt.py [--frames N]

host (python-can's slcan driver, this process) -> pty -> adapter process ->
virtual bus -> EchoNode -> adapter -> pty -> host, one frame at a time;
prints p50/p99/max in microseconds.  Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_backends.links.slcan_pty import spawn_slcan_pty

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=1000, help="round trips measured (1000)")
    args = parser.parse_args()
    with spawn_slcan_pty("sim_backends.links.slcan:EchoNode", cwd=ROOT) as proc:
        bus = can.Bus(interface="slcan", channel=proc.path, bitrate=1_000_000, sleep_after_open=0)
        try:
            rtts = []
            for i in range(100 + args.frames):  # the first 100 warm up
                msg = can.Message(arbitration_id=0x100, data=i.to_bytes(8, "little"), is_extended_id=False)
                start = time.perf_counter()
                bus.send(msg)
                reply = bus.recv(1.0)
                elapsed = time.perf_counter() - start
                if reply is None or bytes(reply.data) != bytes(msg.data):
                    print(f"frame {i}: no or wrong answer: {reply}", file=sys.stderr)
                    return 1
                if i >= 100:
                    rtts.append(elapsed * 1e6)
        finally:
            bus.shutdown()
    p50, p99, worst = np.percentile(rtts, [50, 99, 100])
    print(f"slcan round trip, {args.frames} frames: p50 {p50:.0f} us, p99 {p99:.0f} us, max {worst:.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
