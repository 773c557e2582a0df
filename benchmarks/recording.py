"""What recording costs the loop, and how fast a replay runs; side by side in one run.

    python -m benchmarks.recording [--duration S] [--pairs N]

1. The loop's share: the time spent in ``RecordingTap.cycle`` and ``RecordingTap.timed`` (the
   digest sink and the scheduler observer: all a recording adds to a cycle) per cycle, in a
   virtual-clock mock run with ``--record``; and the whole cycle's p50 with and without
   recording, runs alternated (a ratio: this machine is shared and noisy).
2. Real time: the mock rig on the real-time clock, with and without ``--record``, alternated:
   missed deadlines and lateness of each (this VM's own stalls of 1-23 ms land in both).
3. Replay: ``gazeloop replay`` of a recording against the virtual-clock mock run that made it,
   alternated: realtime factors, and whether the digests agree.

Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from runtime.config import mock_rig
from runtime.recording import tap as tap_module
from runtime.replay import replay
from runtime.session import RunOptions, run_rig


class _TapTimer:
    """Wraps ``RecordingTap.cycle`` and ``timed`` to sum their time per cycle (ns)."""

    def __init__(self) -> None:
        self.per_cycle: list[int] = []
        self._cycle_ns = 0

    def __enter__(self) -> _TapTimer:
        cls = tap_module.RecordingTap
        self._originals = (cls.cycle, cls.timed)
        cycle, timed = self._originals
        clock = time.perf_counter_ns

        def timed_cycle(tap, c, packed):  # type: ignore[no-untyped-def]
            t0 = clock()
            cycle(tap, c, packed)
            self._cycle_ns = clock() - t0

        def timed_timed(tap, *args):  # type: ignore[no-untyped-def]
            t0 = clock()
            timed(tap, *args)
            self.per_cycle.append(self._cycle_ns + clock() - t0)

        cls.cycle, cls.timed = timed_cycle, timed_timed  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        tap_module.RecordingTap.cycle, tap_module.RecordingTap.timed = self._originals  # type: ignore[method-assign]


def _us(values: list[int] | np.ndarray) -> dict[str, float]:
    a = np.asarray(values, dtype=float) / 1e3
    return {
        "p50": round(float(np.percentile(a, 50)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "max": round(float(a.max()), 2),
    }


def loop_share(duration_s: float, pairs: int, folder: Path) -> dict[str, object]:
    rig = mock_rig()
    with _TapTimer() as timer:
        recorded = run_rig(rig, RunOptions(duration_s, record=folder / "share.mcap")).summary
    with_record, without = [], []
    for i in range(pairs):
        with_record.append(
            run_rig(rig, RunOptions(duration_s, record=folder / f"p{i}.mcap")).summary["cycle_us"]["p50"]
        )
        without.append(run_rig(rig, RunOptions(duration_s)).summary["cycle_us"]["p50"])
    return {
        "tap_us_per_cycle": _us(timer.per_cycle),
        "messages": recorded["recording"]["messages"],
        "dropped_cycles": recorded["recording"]["dropped_cycles"],
        "file_bytes": (folder / "share.mcap").stat().st_size,
        "cycle_p50_with": with_record,
        "cycle_p50_without": without,
        "cycle_p50_ratio": round(float(np.median(with_record) / np.median(without)), 3),
    }


def realtime(duration_s: float, pairs: int, folder: Path) -> dict[str, object]:
    rig = mock_rig()
    rig = replace(rig, loop=replace(rig.loop, clock="realtime"))
    rows = []
    for i in range(pairs):
        for recorded in (True, False):
            options = RunOptions(duration_s, record=folder / f"rt{i}.mcap" if recorded else None)
            s = run_rig(rig, options).summary
            rows.append(
                {
                    "record": recorded,
                    "missed": s["missed_deadlines"],
                    "lateness_p99_us": s["lateness_us"]["p99"],
                    "lateness_max_us": s["lateness_us"]["max"],
                    "dropped": s["recording"]["dropped_cycles"] if recorded else None,
                }
            )
    return {"runs": rows}


def replay_speed(duration_s: float, pairs: int, folder: Path) -> dict[str, object]:
    path = folder / "replayed.mcap"
    made = run_rig(mock_rig(), RunOptions(duration_s, record=path)).summary
    mock_factors, replay_factors, same = [], [], True
    for _ in range(pairs):
        mock_factors.append(run_rig(mock_rig(), RunOptions(duration_s)).summary["realtime_factor"])
        result = replay(path)
        replay_factors.append(result.summary["realtime_factor"])
        same = same and result.summary["digest"] == made["digest"]
    return {
        "mock_factors": mock_factors,
        "replay_factors": replay_factors,
        "ratio": round(float(np.median(replay_factors) / np.median(mock_factors)), 3),
        "digests_equal": same,
    }


def run(duration_s: float = 5.0, pairs: int = 3) -> dict[str, object]:
    with tempfile.TemporaryDirectory(prefix="gazeloop-bench-") as folder:
        base = Path(folder)
        return {
            "duration_s": duration_s,
            "pairs": pairs,
            "loop_share": loop_share(duration_s, pairs, base),
            "realtime": realtime(duration_s, pairs, base),
            "replay": replay_speed(duration_s, pairs, base),
        }


def table(r: dict) -> str:
    share, rt, rp = r["loop_share"], r["realtime"], r["replay"]
    lines = [
        f"recording, mock rig, {r['duration_s']:g} s runs, {r['pairs']} alternated pairs",
        "  loop's share per cycle us     p50 {p50}  p99 {p99}  max {max}".format(**share["tap_us_per_cycle"]),
        f"  messages, dropped cycles      {share['messages']}, {share['dropped_cycles']}"
        f" ({share['file_bytes'] / 1e6:.1f} MB)",
        f"  cycle p50 us with / without   {share['cycle_p50_with']} / {share['cycle_p50_without']}"
        f"  (ratio {share['cycle_p50_ratio']})",
        "  real-time runs (record: missed, lateness p99 / max us, dropped):",
    ]
    for row in rt["runs"]:
        kind = "with   " if row["record"] else "without"
        dropped = "" if row["dropped"] is None else row["dropped"]
        lines.append(
            f"    {kind}  {row['missed']:>4}  {row['lateness_p99_us']:>8} /"
            f" {row['lateness_max_us']:>9}  {dropped}"
        )
    lines += [
        f"  replay realtime factor        {rp['replay_factors']} against the mock's {rp['mock_factors']}"
        f" (ratio {rp['ratio']})",
        f"  replay digest = recorded      {rp['digests_equal']}",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per run (5)")
    parser.add_argument("--pairs", type=int, default=3, help="alternated pairs (3)")
    args = parser.parse_args()
    print(table(run(args.duration, args.pairs)))


if __name__ == "__main__":
    main()
