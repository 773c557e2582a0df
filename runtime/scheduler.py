"""The deterministic cyclic scheduler: the only place that knows a cycle's order.

One cycle, at nominal time ``t = index * period``::

    wait_until(t)                                  clock (virtual or real-time)
    read    board.read(t, period) -> frames         every board, in rig order
            head.read(t, period)  -> head states    every head, in rig order
    compute task.step(cycle)                        tasks due this cycle, in order
    write   head.write(t, period, setpoint)         every head
            board.write(t, period, request)         every board
    record  recorder.record(cycle)                  digest, metrics, logs
    timed   observer.timed(index, lateness, ...)    the cycle's timing (a recording)

A task with divisor ``n`` and offset ``k`` runs in the cycles where
``index % n == k``.  Components only ever see ``t`` and ``period``; the
scheduler alone reads the clock, so a virtual-clock run is a pure function of
its inputs.

Overrun policy.  A cycle *misses its deadline* when its work ends after the
next cycle's nominal start; every miss is counted.  Deadlines are absolute
(``t0 + index * period``), so the loop never drifts, whatever happens:

* ``skip`` (default): cycles whose start time has already passed are not
  run; the next cycle is the first whose start is still ahead.  Skipped
  cycles are counted.  Devices see a gap in ``t``, never a burst.
* ``catch_up``: every cycle runs, the late ones back to back as soon as
  possible, until the loop is on schedule again.  For replay and logging
  where every index matters more than timeliness.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

from drivers.interfaces import PanTiltHead, VisionBoard
from drivers.types import BoardRequest, FeatureFrame, HeadSetpoint, HeadState
from runtime.clock import Clock
from runtime.timing_stats import DurationHistogram


class OverrunPolicy(StrEnum):
    SKIP = "skip"
    CATCH_UP = "catch_up"


@dataclass(slots=True)
class Cycle:
    """What one cycle reads, decides and writes; one object reused every cycle.

    ``frames`` and ``head_states`` are filled by the read phase; tasks fill
    ``setpoints`` (one per head, every cycle), ``requests`` (one per board) and
    ``estimate``; the write phase sends them; recorders read all of it.
    """

    index: int = 0
    time: float = 0.0
    period: float = 0.0
    frames: dict[str, FeatureFrame | None] = field(default_factory=dict)
    head_states: dict[str, HeadState] = field(default_factory=dict)
    setpoints: dict[str, HeadSetpoint] = field(default_factory=dict)
    requests: dict[str, BoardRequest] = field(default_factory=dict)
    estimate: Any = None


class Recorder(Protocol):
    def record(self, cycle: Cycle) -> None: ...


class TimingObserver(Protocol):
    def timed(self, index: int, lateness_ns: int, compute_ns: int, cycle_ns: int, missed: bool) -> None:
        """Cycle ``index`` is done: how late it woke, its compute, its work, whether it missed."""
        ...


@dataclass(frozen=True)
class Task:
    """A step function run every ``divisor`` cycles, at ``index % divisor == offset``."""

    name: str
    step: Callable[[Cycle], None]
    divisor: int = 1
    offset: int = 0

    def __post_init__(self) -> None:
        if self.divisor < 1 or not 0 <= self.offset < self.divisor:
            raise ValueError(f"task {self.name!r}: need divisor >= 1 and 0 <= offset < divisor")


@dataclass
class RunTimings:
    """Per-cycle timing of a run, for the cycles that ran: histograms of nanoseconds
    (``runtime.timing_stats``), so a run of any length keeps the same few kilobytes."""

    lateness: DurationHistogram  # wake-up time minus nominal start
    compute: DurationHistogram  # duration of the compute phase (the tasks)
    cycle: DurationHistogram  # duration of the whole cycle's work, read to record
    missed_deadlines: int = 0
    skipped_cycles: int = 0
    wall_s: float = 0.0

    @property
    def cycles(self) -> int:
        return self.cycle.count


class Scheduler:
    """Runs boards, heads, tasks and recorders in the fixed phase order above."""

    def __init__(
        self,
        clock: Clock,
        period_ns: int,
        boards: Mapping[str, VisionBoard],
        heads: Mapping[str, PanTiltHead],
        tasks: Sequence[Task],
        recorders: Sequence[Recorder] = (),
        overrun: OverrunPolicy = OverrunPolicy.SKIP,
        observers: Sequence[TimingObserver] = (),
    ) -> None:
        if period_ns <= 0:
            raise ValueError("period_ns must be positive")
        self.clock = clock
        self.period_ns = period_ns
        self.boards = dict(boards)
        self.heads = dict(heads)
        self.tasks = tuple(tasks)
        self.recorders = tuple(recorders)
        self.observers = tuple(observers)
        self.overrun = OverrunPolicy(overrun)
        self.cycle = Cycle(period=period_ns * 1e-9)
        self.timings: RunTimings | None = None

    def run(self, n_cycles: int, should_stop: Callable[[], bool] = lambda: False) -> RunTimings:
        """Run cycles ``0 .. n_cycles-1`` (fewer if skipped or stopped); return their timings.

        ``should_stop`` is polled once per cycle, after the record phase.
        Exceptions from devices or tasks propagate; the caller deactivates.
        Either way ``self.timings`` holds the timings of the cycles that ran.
        """
        timings = RunTimings(DurationHistogram(), DurationHistogram(), DurationHistogram())
        self.timings = timings
        add_lateness, add_compute, add_cycle = timings.lateness.add, timings.compute.add, timings.cycle.add
        missed = skipped = 0
        period_ns = self.period_ns
        period = self.cycle.period
        cycle = self.cycle
        boards = tuple(self.boards.items())
        heads = tuple(self.heads.items())
        tasks = self.tasks
        recorders = self.recorders
        observers = self.observers
        clock = self.clock
        perf = time.perf_counter_ns
        catch_up = self.overrun is OverrunPolicy.CATCH_UP

        wall0 = time.perf_counter()
        clock.start()
        index = 0
        try:
            while index < n_cycles:
                deadline = index * period_ns
                woke = clock.wait_until(deadline)
                t = index * period
                cycle.index = index
                cycle.time = t
                w0 = perf()
                for name, board in boards:
                    cycle.frames[name] = board.read(t, period)
                for name, head in heads:
                    cycle.head_states[name] = head.read(t, period)
                c0 = perf()
                for task in tasks:
                    if index % task.divisor == task.offset:
                        task.step(cycle)
                c1 = perf()
                for name, head in heads:
                    head.write(t, period, cycle.setpoints[name])
                for name, board in boards:
                    board.write(t, period, cycle.requests[name])
                for recorder in recorders:
                    recorder.record(cycle)
                w1 = perf()
                add_lateness(woke - deadline)
                add_compute(c1 - c0)
                add_cycle(w1 - w0)
                end = clock.now_ns()
                late = end > deadline + period_ns
                for observer in observers:
                    observer.timed(index, woke - deadline, c1 - c0, w1 - w0, late)
                index += 1
                if late:
                    missed += 1
                    if not catch_up:
                        next_index = -(-end // period_ns)  # first cycle whose start is still ahead
                        skipped += max(0, min(next_index, n_cycles) - index)
                        index = next_index
                if should_stop():
                    break
        finally:
            # Kept even when a device or task raised: the caller still reports the cycles that ran.
            timings.missed_deadlines, timings.skipped_cycles = missed, skipped
            timings.wall_s = time.perf_counter() - wall0
        return timings
