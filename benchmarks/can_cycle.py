"""A CAN head's host cost per cycle and its setpoint -> TPDO round trip: direct link, virtual bus, slcan pty.

    python benchmarks/can_cycle.py [--cycles N]

One head (two simulated CiA 402 drives, ``sim_backends.cia402``) driven by
the real driver (``drivers.cia402.head.Cia402Head``) at 1 kHz on absolute
deadlines: (a) the mock rig's ``sim+can://`` head, the drives on a
``DirectLink`` handling each frame inside the driver's send, so ``write()``
includes both drives' SYNC (what a whole-loop run with simulated drives
pays); (b) in process, drives on python-can's ``virtual`` bus, answering on
its notifier thread; (c) the drives in a child process behind the simulated
slcan adapter on a pty (``gazeloop sim pantilt --slcan-pty``), the host on
``BufferedSlcanBus``.
Per cycle it times ``read()`` and ``write()`` (the host's cost), and the
round trip from ``write()`` (RPDOs, then the SYNC) until ``read()`` has taken
both drives' TPDOs answering that SYNC (it is called back to back to see
them as soon as they are in).  Two heads are this times two.  Not a
test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import canopen
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.cia402.head import open_can_head
from drivers.cia402.settings import CanHeadConfig, CanSettings
from drivers.interfaces import PanTiltHead
from drivers.registry import parse_address
from drivers.types import HeadSetpoint
from runtime.config import RealtimeSettings, mock_rig
from runtime.realtime import realtime_process
from sim_backends.can_heads import open_sim_can_head
from sim_backends.cia402 import AxisPhysics, DriveRack
from sim_backends.links.pty_server import spawn_device_process

ROOT = Path(__file__).resolve().parent.parent
PERIOD = 1e-3


def _head(address: str) -> PanTiltHead:
    rig = mock_rig()
    context = rig.device_context(rig.view[0], seed=0, shared={})
    config = CanHeadConfig(can=CanSettings(heartbeat_timeout_s=1.0))
    context = replace(context, settings=config, shared={"sim.settings": rig.sim})
    if address.startswith("sim+can://"):
        return open_sim_can_head(parse_address(address), context)
    return open_can_head(parse_address(address), context)


def _cycles(head: PanTiltHead, n: int) -> dict[str, dict[str, float]]:
    """``n`` cycles at 1 kHz of a slow sine; per-cycle read/write cost and SYNC -> TPDO round trip, us."""
    reads, writes, trips = [], [], []
    start = time.perf_counter()
    for k in range(n):
        deadline = start + k * PERIOD
        while time.perf_counter() < deadline:
            pass
        t = k * PERIOD
        t0 = time.perf_counter()
        head.read(t, PERIOD)
        t1 = time.perf_counter()
        before = head.counters()["tpdos"]
        angle = 0.05 * math.sin(2 * math.pi * t)
        head.write(t, PERIOD, HeadSetpoint(angle, -angle))
        t2 = time.perf_counter()
        # both drives' TPDO1 answering this SYNC, taken by read() as the next cycle would
        # (bounded: half a period, then counted as late)
        answered = False
        while not answered and time.perf_counter() < t2 + 0.5 * PERIOD:
            head.read(t, PERIOD)
            answered = head.counters()["tpdos"] >= before + 2
        t3 = time.perf_counter()
        reads.append(t1 - t0)
        writes.append(t2 - t1)
        trips.append(t3 - t1 if answered else math.inf)
    return {
        name: _stats(values) for name, values in (("read", reads), ("write", writes), ("round trip", trips))
    }


def _stats(values_s: list[float]) -> dict[str, float]:
    v = np.array(values_s) * 1e6
    finite = v[np.isfinite(v)]
    p50, p99 = np.percentile(finite, [50, 99]).tolist() if len(finite) else (math.nan, math.nan)
    return {"p50": p50, "p99": p99, "late_pct": 100.0 * float(np.mean(~np.isfinite(v)))}


def _run(address: str, cycles: int) -> dict[str, dict[str, float]]:
    head = _head(address)
    try:
        head.configure()
        head.activate()
        # as a real-time run does: the busy-wait must let the bus's reader thread have the GIL
        with realtime_process(RealtimeSettings(lock_memory=False), round(PERIOD * 1e9)):
            return _cycles(head, cycles)
    finally:
        head.close()


def run(cycles: int = 2000) -> dict[str, dict[str, dict[str, float]]]:
    canopen.Network.NOTIFIER_CYCLE = 0.05  # the racks' notifiers stop within 50 ms, not 1 s
    results = {"direct link, drives in the loop": _run("sim+can://head/left", cycles)}
    physics = {1: AxisPhysics(), 2: AxisPhysics()}
    with DriveRack(physics, interface="virtual", channel="gazeloop-bench-can"):
        results["virtual bus, drives in process"] = _run("can://virtual/gazeloop-bench-can", cycles)
    argv = [sys.executable, "-m", "runtime.cli", "sim", "pantilt", "--slcan-pty", "--nodes", "1,2"]
    with spawn_device_process([*argv, "--stdin-eof-stops"], cwd=ROOT) as proc:
        results["slcan pty, drives in a child"] = _run(f"can://slcan/{proc.path}?sleep_after_open=0", cycles)
    return results


def table(results: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = ["one CAN head (2 drives) at 1 kHz: host cost per cycle and SYNC -> TPDO round trip, us"]
    lines.append(
        f"  {'transport':32s} {'read p50/p99':>14s} {'write p50/p99':>14s} {'round trip p50/p99':>19s}  late"
    )
    for name, r in results.items():
        rd, wr, rt = r["read"], r["write"], r["round trip"]
        lines.append(
            f"  {name:32s} {rd['p50']:6.1f}/{rd['p99']:6.1f} {wr['p50']:6.1f}/{wr['p99']:6.1f}"
            f"  {rt['p50']:8.1f}/{rt['p99']:8.1f}  {rt['late_pct']:4.1f}%"
        )
    lines.append("  late: both TPDOs not in within half a period (left out of the round-trip figures)")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=2000, help="cycles per transport (2000)")
    print(table(run(parser.parse_args().cycles)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
