"""gazeloop benchmarks: prints a table and writes JSON (benchmarks/results/latest.json).

    python benchmarks/run.py [--seconds S] [--out FILE] [--fuzz]

Comparisons, each measured side by side in the same run because this
machine is shared and noisy (compare the ratios, not the absolute numbers):

1. loop lateness at 1 kHz: gazeloop's scheduler on its real-time clock
   (absolute deadlines; busy-wait, and sleep-then-spin) against a naive
   loop that calls ``time.sleep(period)`` after its work, in alternating
   blocks, beside the machine's own stalls;
2. host compute per cycle, stage by stage, against the 1 ms budget, and what
   3D self-windowing adds on the host and on the (emulated) chip;
3. the virtual clock's speed on the full mock rig (simulated s per wall s);
4. the wire protocol's codec against the link's physical rate;
5. a feature frame's latency from the simulated board's send to the driver's
   ``read()`` over a real pty;
6. a CAN head's host cost per cycle and its setpoint -> TPDO round trip, on
   the direct link, the virtual bus and over the slcan pty;
7. what one SYNC costs the simulated drives by themselves (with a digest of
   what they sent, to compare two builds' behaviour too);
8. how often the simulated CPV board meets each timing clause of the
   conformance suite, and by how much, over a pty and the simulated USB
   device (``benchmarks/conformance_timing.py`` runs more of them);
9. with ``--fuzz``, the fuzz campaign at its default length (minutes; its
   reproducers in benchmarks/results/fuzz; ``python -m benchmarks.fuzz``
   runs it alone, with its options).

Benchmarks are not tests: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import (
    can_cycle,
    conformance_timing,
    drive_sync,
    fuzz,
    loop_lateness,
    protocol_codec,
    pty_latency,
    stages,
    virtual_speed,
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="length of each lateness block pair (3)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "latest.json"))
    parser.add_argument("--fuzz", action="store_true", help="also run the fuzz campaign (minutes)")
    args = parser.parse_args()
    results = {
        "machine": {"python": platform.python_version(), "cpus": _cpus(), "platform": platform.platform()},
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "lateness": loop_lateness.run(args.seconds),
        "stages": stages.run(),
        "self_window_3d": stages.run_3d(),
        "virtual": virtual_speed.run(),
        "protocol": protocol_codec.run(),
        "pty_latency": pty_latency.run(args.seconds),
        "can_cycle": can_cycle.run(),
        "drive_sync": drive_sync.run(),
        "conformance_timing": conformance_timing.run(runs=5),
    }
    print(loop_lateness.table(results["lateness"]))
    print()
    print(stages.table(results["stages"]))
    print(stages.table_3d(results["self_window_3d"]))
    print()
    print(virtual_speed.table(results["virtual"]))
    print()
    print(protocol_codec.table(results["protocol"]))
    print()
    print(pty_latency.table(results["pty_latency"]))
    print()
    print(can_cycle.table(results["can_cycle"]))
    print(drive_sync.table(results["drive_sync"]))
    print()
    print(conformance_timing.table(results["conformance_timing"]))
    if args.fuzz:
        results["fuzz"] = fuzz.run_campaign(fuzz.default_counts(), fuzz.DEFAULT_SEED, fuzz.DEFAULT_OUT)
        print()
        print(fuzz.table(results["fuzz"]))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=_jsonable))
    print(f"\nwrote {out}")
    return 0


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 0)


def _jsonable(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON: {value!r}")


if __name__ == "__main__":
    sys.exit(main())
