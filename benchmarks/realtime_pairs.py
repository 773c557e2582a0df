"""Shared by the benchmarks that alternate real-time runs with and without a feature in one script.

``--pinned`` gives the loop a CPU of its own (the rig's ``realtime.cpu``: the last CPU; the
recording's writer process keeps off it by itself) and leaves the others to everything else.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from runtime.config import RigConfig, dump_rig, mock_rig


def split_cpus(pinned: bool) -> tuple[int, set[int] | None]:
    """(the loop's CPU, the CPUs for the rest), or (-1, None) unpinned or on one CPU."""
    cpus = os.sched_getaffinity(0)
    if not pinned or len(cpus) < 2:
        return -1, None
    return max(cpus), cpus - {max(cpus)}


def realtime_rig_file(folder: Path, loop_cpu: int, **fields: Any) -> Path:
    """The mock rig on the real-time clock with its loop on ``loop_cpu`` (and ``fields``), as
    ``folder/rig.toml``."""
    rig: RigConfig = mock_rig()
    rig = replace(
        rig,
        loop=replace(rig.loop, clock="realtime"),
        realtime=replace(rig.realtime, cpu=loop_cpu),
        **fields,
    )
    path = folder / "rig.toml"
    path.write_text(dump_rig(rig))
    return path


def main(description: str, run: Callable[[float, int, bool], Any], table: Callable[[Any], str]) -> None:
    """``--duration S --pairs N [--pinned]``: ``run``'s result printed by ``table``."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per run (10)")
    parser.add_argument("--pairs", type=int, default=3, help="alternated pairs (3)")
    parser.add_argument("--pinned", action="store_true", help="the loop on a CPU of its own")
    args = parser.parse_args()
    print(table(run(args.duration, args.pairs, args.pinned)))
