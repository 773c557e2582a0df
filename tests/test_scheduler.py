"""The scheduler's phase order, task rates and overrun policies, on controlled clocks."""

from __future__ import annotations

import pytest

from drivers.types import BoardRequest, HeadSetpoint
from runtime.clock import Clock, VirtualClock
from runtime.scheduler import Cycle, OverrunPolicy, Scheduler, Task
from tests.fakes import RecordingBoard, RecordingHead

PERIOD_NS = 1_000_000


def _rig(
    log: list, clock: Clock, tasks: list[Task], overrun: OverrunPolicy = OverrunPolicy.SKIP
) -> Scheduler:
    boards = {n: RecordingBoard(n, log) for n in ("left", "right")}
    heads = {n: RecordingHead(n, log) for n in ("left", "right")}
    for device in (*boards.values(), *heads.values()):  # the loop runs active devices
        device.configure()
        device.activate()
    log.clear()

    def command(cycle: Cycle) -> None:
        log.append(("compute", "tracking", cycle.time))
        for n in heads:
            cycle.setpoints[n] = HeadSetpoint(0.0, 0.0)
            cycle.requests[n] = BoardRequest()

    class Log:
        def record(self, cycle: Cycle) -> None:
            log.append(("record", "log", cycle.time))

    return Scheduler(clock, PERIOD_NS, boards, heads, [Task("tracking", command), *tasks], [Log()], overrun)


def test_phase_order_is_read_compute_write_record() -> None:
    log: list = []
    timings = _rig(log, VirtualClock(), []).run(2)
    first_cycle = [(op, name) for op, name, t in log if t == 0.0]
    assert first_cycle == [
        ("read", "board.left"),
        ("read", "board.right"),
        ("read", "head.left"),
        ("read", "head.right"),
        ("compute", "tracking"),
        ("write", "head.left"),
        ("write", "head.right"),
        ("write", "board.left"),
        ("write", "board.right"),
        ("record", "log"),
    ]
    assert timings.cycles == 2
    assert sorted({t for _, _, t in log}) == [0.0, 0.001]


def test_task_divisor_and_offset() -> None:
    seen: list[int] = []
    task = Task("slow", lambda c: seen.append(c.index), divisor=4, offset=1)
    _rig([], VirtualClock(), [task]).run(12)
    assert seen == [1, 5, 9]


def test_task_rejects_bad_divisor() -> None:
    with pytest.raises(ValueError):
        Task("bad", lambda c: None, divisor=0)
    with pytest.raises(ValueError):
        Task("bad", lambda c: None, divisor=2, offset=2)


def test_virtual_clock_times_are_exact_multiples_and_never_late() -> None:
    log: list = []
    timings = _rig(log, VirtualClock(), []).run(1000)
    times = sorted({t for op, _, t in log if op == "compute"})
    assert times == [i * 1e-3 for i in range(1000)]
    assert timings.missed_deadlines == 0 and timings.skipped_cycles == 0
    assert timings.lateness.count == 1000 and timings.lateness.max_ns == 0


class SteppingClock(Clock):
    """A clock under test control: the cycle starting at slot ``i`` works for ``costs_ns[i]``."""

    realtime = True

    def __init__(self, costs_ns: dict[int, int]) -> None:
        self.costs = costs_ns
        self.waits: list[int] = []
        self.lateness: list[int] = []  # woke - deadline, per wait
        self._end = 0

    def start(self) -> None:
        self._end = 0

    def now_ns(self) -> int:
        return self._end

    def wait_until(self, deadline_ns: int) -> int:
        self.waits.append(deadline_ns)
        woke = max(self._end, deadline_ns)
        self.lateness.append(woke - deadline_ns)
        self._end = woke + self.costs.get(deadline_ns // PERIOD_NS, 0)
        return woke


def test_skip_policy_drops_missed_slots_and_keeps_phase() -> None:
    clock = SteppingClock({3: int(2.5 * PERIOD_NS)})  # cycle 3 overruns into slot 5
    timings = _rig([], clock, []).run(10)
    assert clock.waits == [i * PERIOD_NS for i in (0, 1, 2, 3, 6, 7, 8, 9)]
    assert timings.missed_deadlines == 1
    assert timings.skipped_cycles == 2
    assert timings.cycles == 8


def test_catch_up_policy_runs_every_cycle_late_then_recovers() -> None:
    clock = SteppingClock({3: int(2.5 * PERIOD_NS)})
    timings = _rig([], clock, [], OverrunPolicy.CATCH_UP).run(10)
    assert clock.waits == [i * PERIOD_NS for i in range(10)]
    assert timings.cycles == 10 and timings.skipped_cycles == 0
    late = clock.lateness
    assert late[4] == int(1.5 * PERIOD_NS) and late[5] == int(0.5 * PERIOD_NS)
    assert late[6:] == [0, 0, 0, 0]
    assert timings.lateness.max_ns == int(1.5 * PERIOD_NS)  # what the run reports
    # cycle 3 ends at 5.5 ms, after cycle 4's start; cycle 4 (run at 5.5 ms) ends after cycle 5's
    assert timings.missed_deadlines == 2


def test_should_stop_ends_the_run_after_record() -> None:
    log: list = []
    timings = _rig(log, VirtualClock(), []).run(100, should_stop=lambda: True)
    assert timings.cycles == 1
    assert log[-1][0] == "record"
