"""Lateness of a 1 kHz loop: gazeloop's real-time clock against a naive sleep loop.

All loops do the same synthetic work each cycle (a threshold and count on a
128 x 128 frame) and measure how late each cycle starts against the
absolute deadline ``t0 + k * period``:

* ``gazeloop busy-wait``: the ``Scheduler`` on a ``RealTimeClock`` with the
  rig default, spinning through the whole period (the CPU never idles);
* ``gazeloop sleep+spin``: the same, sleeping until 300 us before each
  deadline, then spinning (the classic choice on bare metal);
* ``naive sleep``: ``time.sleep(period)`` after the work, so it is late by
  its work plus the kernel's sleep overshoot, and drifts without bound.

Blocks alternate between the loops so all of them see the same machine load.
``machine_stalls`` calibrates the machine itself: a bare busy loop records
every gap between two clock reads longer than 100 us (interrupts, the
hypervisor taking the vCPU away); no loop can be more timely than that.
"""

from __future__ import annotations

import time

import numpy as np

from runtime.clock import RealTimeClock
from runtime.config import RealtimeSettings
from runtime.realtime import realtime_process
from runtime.scheduler import Scheduler, Task

PERIOD_NS = 1_000_000


def _work(frame: np.ndarray) -> int:
    return int((frame > 128).sum())


class _WakeLog(RealTimeClock):
    """The real-time clock, noting each cycle's lateness: the run's own timings are histograms,
    and the period error needs consecutive wake-ups."""

    def __init__(self, spin_ns: int, cycles: int) -> None:
        super().__init__(spin_ns=spin_ns)
        self.late = np.zeros(cycles, dtype=np.int64)
        self.n = 0

    def wait_until(self, deadline_ns: int) -> int:
        woke = super().wait_until(deadline_ns)
        if self.n < len(self.late):
            self.late[self.n] = woke - deadline_ns
            self.n += 1
        return woke


def _clock_block(cycles: int, frame: np.ndarray, spin_ns: int) -> np.ndarray:
    """gazeloop's own loop: the Scheduler on a RealTimeClock, the work as its one task."""
    work = Task("work", lambda cycle: _work(frame))
    clock = _WakeLog(spin_ns, cycles)
    Scheduler(clock, PERIOD_NS, {}, {}, [work]).run(cycles)
    return clock.late[: clock.n]


def _naive_block(cycles: int, frame: np.ndarray) -> np.ndarray:
    late = np.empty(cycles, dtype=np.int64)
    t0 = time.monotonic_ns()
    for k in range(cycles):
        late[k] = time.monotonic_ns() - t0 - k * PERIOD_NS
        _work(frame)
        time.sleep(PERIOD_NS * 1e-9)
    return late


def _stats(blocks: list[np.ndarray]) -> dict[str, float]:
    """Lateness against absolute deadlines, and the error of each period (start to start)."""
    late_ns = np.concatenate(blocks)
    period_error = np.abs(np.concatenate([np.diff(b) for b in blocks]))  # start-to-start minus 1 ms
    p50, p99 = np.percentile(late_ns, [50, 99])
    return {
        "p50_us": round(float(p50) / 1e3, 2),
        "p99_us": round(float(p99) / 1e3, 2),
        "max_us": round(float(late_ns.max()) / 1e3, 2),
        "late_over_100us": int((late_ns > 100_000).sum()),
        "period_error_p99_us": round(float(np.percentile(period_error, 99)) / 1e3, 2),
        "cycles": len(late_ns),
    }


def machine_stalls(seconds: float) -> dict[str, int]:
    """Gaps > 100 us seen by a bare busy loop, by size (the machine's own noise floor)."""
    buckets = {"100-300us": 0, "300-700us": 0, ">700us": 0}
    end = time.monotonic_ns() + int(seconds * 1e9)
    prev = time.monotonic_ns()
    while prev < end:
        now = time.monotonic_ns()
        gap = now - prev
        if gap > 100_000:
            key = "100-300us" if gap <= 300_000 else "300-700us" if gap <= 700_000 else ">700us"
            buckets[key] += 1
        prev = now
    return buckets


def run(seconds: float) -> dict[str, object]:
    frame = np.random.default_rng(0).integers(0, 256, (128, 128), dtype=np.uint8)
    cycles = max(100, int(seconds * 1000 / 2))
    busy_ns = round(RealtimeSettings().spin_us * 1000)
    loops = {
        "gazeloop busy-wait": lambda: _clock_block(cycles, frame, busy_ns),
        "gazeloop sleep+spin": lambda: _clock_block(cycles, frame, 300_000),
        "naive sleep": lambda: _naive_block(cycles, frame),
    }
    parts: dict[str, list[np.ndarray]] = {name: [] for name in loops}
    with realtime_process(RealtimeSettings(), PERIOD_NS) as applied:
        for _ in range(2):
            for name, loop in loops.items():
                parts[name].append(loop())
        stalls = machine_stalls(seconds)
    return {
        "realtime_settings": applied,
        "loops": {name: _stats(p) for name, p in parts.items()},
        "machine_stalls": {"seconds": seconds, **stalls},
    }


def table(r: dict) -> str:
    rows = ["1 kHz loop, us     lateness vs absolute deadline: p50      p99      max  >100us  period err p99"]
    for name, s in r["loops"].items():
        late = f"{s['p50_us']:10.1f} {s['p99_us']:8.1f} {s['max_us']:8.1f} {s['late_over_100us']:6d}"
        rows.append(f"  {name:<42} {late} {s['period_error_p99_us']:14.1f}")
    gl = r["loops"]["gazeloop busy-wait"]["period_error_p99_us"]
    ratio = r["loops"]["naive sleep"]["period_error_p99_us"] / max(gl, 0.01)
    rows.append(
        f"  naive sleep / gazeloop busy-wait, period error p99: {ratio:.0f}x (and the naive loop drifts)"
    )
    s = r["machine_stalls"]
    rows.append(
        f"  machine stalls in {s['seconds']:g} s of bare spinning: 100-300us {s['100-300us']},"
        f" 300-700us {s['300-700us']}, >700us {s['>700us']}"
    )
    return "\n".join(rows)
