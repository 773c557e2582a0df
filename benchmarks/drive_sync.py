"""What one SYNC costs the simulated CiA 402 drives, by themselves, and a digest of what they sent.

    python benchmarks/drive_sync.py [--syncs N] [--drives D]

``D`` simulated drives (``sim_backends.cia402``) on a ``DirectLink``, operational in CSP,
fed as raw frames what the host driver sends each cycle (one RPDO1 per drive, then the
SYNC) along a slow sine, so each SYNC's work (the RPDOs applied, the state machine, the
TPDOs, the demand and the servo steps) runs inside the frame's ``send`` in this thread, as
in a ``sim+can://`` rig.  Reported: the best mean over blocks of 100 SYNCs (the least
disturbed by a shared machine) and the median, per SYNC for all the drives; and a digest
of every non-heartbeat frame the drives sent, so that two builds run one after the other
(``git worktree``) compare in speed and show whether they behave identically.
Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import queue
import struct
import sys
import time
from pathlib import Path

import can
import canopen
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_backends.cia402 import AxisPhysics, DriveRack
from sim_backends.cia402.direct_link import DirectLink

_SHUTDOWN, _SWITCH_ON, _ENABLE = 0x06, 0x07, 0x0F
_BLOCK = 100


def run(syncs: int = 3000, drives: int = 2) -> dict[str, float | int | str]:
    """``syncs`` SYNCs after enabling ``drives`` drives; per-SYNC figures in us, and the digest."""
    canopen.Network.NOTIFIER_CYCLE = 0.05  # the rack's notifier stops within 50 ms, not 1 s
    nodes = range(1, drives + 1)
    link = DirectLink()
    digest = hashlib.sha256()
    times = []
    with DriveRack({n: AxisPhysics() for n in nodes}, bus=link.drives) as rack:
        link.attach(rack.network)

        def send(cob_id: int, data: bytes) -> None:
            link.host.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

        def cycle(controlword: int, target: int) -> None:
            for node in nodes:
                send(0x200 + node, struct.pack("<Hi", controlword, target))
            send(0x80, b"")
            while True:
                try:
                    msg = link.from_drives.get_nowait()
                except queue.Empty:
                    break
                if not 0x701 <= msg.arbitration_id <= 0x77F:
                    digest.update(msg.arbitration_id.to_bytes(2, "little") + bytes(msg.data))

        for drive in rack:
            drive.node.set_data(0x6060, 0, b"\x08")  # CSP, as the host configures it over SDO
        send(0x000, b"\x01\x00")  # NMT start all
        for controlword in (_SHUTDOWN, _SWITCH_ON, _ENABLE):
            cycle(controlword, 0)
        counts_per_rad = AxisPhysics().counts_per_rad
        for k in range(syncs):
            target = round(0.3 * math.sin(2 * math.pi * k / 1000) * counts_per_rad)
            start = time.perf_counter()
            cycle(_ENABLE, target)
            times.append(time.perf_counter() - start)
    link.close()
    us = np.array(times) * 1e6
    blocks = [float(np.mean(us[i : i + _BLOCK])) for i in range(0, len(us) - _BLOCK + 1, _BLOCK)]
    return {
        "drives": drives,
        "syncs": syncs,
        "best_block_mean_us": min(blocks) if blocks else math.nan,
        "median_us": float(np.median(us)),
        "digest": digest.hexdigest()[:16],
    }


def table(result: dict[str, float | int | str]) -> str:
    return (
        f"{result['drives']} simulated drives, {result['syncs']} SYNCs: per SYNC best mean of "
        f"{_BLOCK} {result['best_block_mean_us']:.1f} us, median {result['median_us']:.1f} us; "
        f"frames sent, digest {result['digest']}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--syncs", type=int, default=3000, help="SYNCs measured (3000)")
    parser.add_argument("--drives", type=int, default=2, help="drives on the link (2: one head)")
    args = parser.parse_args()
    print(table(run(args.syncs, args.drives)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
