"""``runtime.stop``: SIGINT, SIGTERM and SIGHUP as one orderly stop, in-process (real signals sent
to this process; the handlers run in the main thread, where pytest runs the tests)."""

from __future__ import annotations

import os
import signal
import threading

import pytest

from runtime import stop
from runtime.clock import VirtualClock
from runtime.scheduler import Scheduler, Task


def _send(sig: signal.Signals) -> None:
    os.kill(os.getpid(), sig)


@pytest.mark.parametrize(
    ("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGHUP, 129)]
)
def test_outside_every_scope_a_signal_raises_at_once(sig: signal.Signals, status: int) -> None:
    with stop.handling_stop_signals(), pytest.raises(stop.StopRequested) as raised:
        _send(sig)
        threading.Event().wait(5.0)  # a blocking wait: the signal must cut it short
        pytest.fail("the signal did not interrupt the wait")
    assert raised.value.signal is sig and raised.value.exit_status == status
    assert isinstance(raised.value, KeyboardInterrupt)  # code written for Ctrl-C unwinds the same way


def test_in_a_deferred_scope_a_signal_is_only_noted_until_an_interruptible_one() -> None:
    with stop.handling_stop_signals():
        with stop.deferred():
            _send(signal.SIGTERM)
            assert stop.requested() is signal.SIGTERM and stop.is_requested()
            with pytest.raises(stop.StopRequested), stop.interruptible():
                pytest.fail("an interruptible scope entered after a stop must not run")
        assert stop.requested() is signal.SIGTERM
    assert stop.requested() is None  # forgotten with the handlers


def test_an_interruptible_scope_inside_a_deferred_one_is_cut_short_but_its_cleanup_is_not() -> None:
    steps = []
    with stop.handling_stop_signals(), stop.deferred():
        try:
            with stop.interruptible():
                _send(signal.SIGHUP)
                steps.append("after the signal")  # never reached
        except stop.StopRequested:
            steps.append("stopped")
        finally:
            _send(signal.SIGINT)  # a second signal during the cleanup: ignored
            steps.append("cleanup ran whole")
    assert steps == ["stopped", "cleanup ran whole"]


def test_a_second_signal_is_reported_and_ignored(capsys: pytest.CaptureFixture[str]) -> None:
    with stop.handling_stop_signals(), stop.deferred():
        _send(signal.SIGTERM)
        _send(signal.SIGINT)
        assert stop.requested() is signal.SIGTERM
    err = capsys.readouterr().err
    assert "SIGINT ignored: already stopping after SIGTERM" in err


def test_a_stop_that_outlasts_its_bound_gives_up_with_the_signals_status(
    capsys: pytest.CaptureFixture[str],
) -> None:
    gave_up = threading.Event()
    statuses: list[int] = []

    def give_up(status: int) -> None:
        statuses.append(status)
        gave_up.set()

    with stop.handling_stop_signals(shutdown_timeout_s=0.05, give_up=give_up), stop.deferred():
        _send(signal.SIGTERM)
        assert gave_up.wait(30.0), "the shutdown bound never fired"
    assert statuses == [143]
    assert "did not finish within 0.05 s" in capsys.readouterr().err


def test_a_stop_that_finishes_in_time_does_not_give_up() -> None:
    statuses: list[int] = []
    with stop.handling_stop_signals(shutdown_timeout_s=0.2, give_up=statuses.append), stop.deferred():
        _send(signal.SIGTERM)
    threading.Event().wait(0.4)  # past the bound: the cancelled watchdog must stay silent
    assert statuses == []


def test_the_previous_handlers_are_restored() -> None:
    before = {sig: signal.getsignal(sig) for sig in stop.STOP_SIGNALS}
    with stop.handling_stop_signals():
        assert all(signal.getsignal(sig) is not before[sig] for sig in stop.STOP_SIGNALS)
    assert {sig: signal.getsignal(sig) for sig in stop.STOP_SIGNALS} == before


def test_the_loop_ends_after_the_cycle_a_deferred_signal_arrives_in() -> None:
    seen: list[int] = []

    def work(cycle) -> None:  # type: ignore[no-untyped-def]
        seen.append(cycle.index)
        if cycle.index == 5:
            _send(signal.SIGTERM)
            seen.append(-1)  # the cycle goes on after the signal

    scheduler = Scheduler(VirtualClock(), 1_000_000, {}, {}, [Task("work", work)])
    with stop.handling_stop_signals(), stop.deferred():
        timings = scheduler.run(1000, should_stop=stop.is_requested)
    assert seen == [0, 1, 2, 3, 4, 5, -1] and timings.cycles == 6
