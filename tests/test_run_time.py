"""drivers.run_time: the run's epoch on the monotonic clock, from the loop's read calls."""

from __future__ import annotations

import pytest

from drivers.run_time import RunTimeAxis


def test_the_epoch_is_the_quickest_call_not_the_first() -> None:
    now = [10.0]
    axis = RunTimeAxis(clock=lambda: now[0])
    offsets = []
    # cycle k at run time k ms, called 2.5 ms late at start-up, then 3 us, then 40 us late
    for k, late in enumerate((0.0025, 0.000003, 0.00004)):
        now[0] = 10.0 + k * 0.001 + late
        offsets.append(axis.offset(k * 0.001))
    assert offsets[0] == pytest.approx(10.0025)
    assert offsets[1] == offsets[2] == pytest.approx(10.000003)  # a late call never moves it back


def test_on_a_clock_faster_than_real_time_the_offset_follows_the_newest_call() -> None:
    now = [5.0]
    axis = RunTimeAxis(clock=lambda: now[0])
    axis.offset(0.0)
    now[0] = 5.001  # 1 ms of wall time, 5 ms of run time
    assert axis.offset(0.005) == pytest.approx(4.996)
