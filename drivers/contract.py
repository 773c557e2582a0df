"""The contract every board and head backend keeps, as checks a backend's own tests call.

    from drivers.contract import check_board, check_head

    def test_my_board_keeps_the_contract():
        check_board(lambda: MyBoard("left", ...), break_link=unplug)

Like trio's ``trio.testing.check_two_way_stream``, each check takes a factory that makes a fresh,
unconfigured device (it is called several times) and raises ``AssertionError`` saying what
broke.  gazeloop's tests run them against every built-in backend; the pytest plugin
(``runtime.conformance.pytest_plugin``) offers them as the fixture ``backend_contract``.

What they check (``drivers.interfaces``):

* the lifecycle: every call its state does not allow raises ``LifecycleError`` (read and write
  before activate, activate before configure, configure twice or after close); ``deactivate``
  is a no-op unless active; ``close`` works from every state, twice, and never raises;
* reads and writes never block: each returns within ``CALL_BOUND_S`` (a hang guard, far above
  what any backend needs);
* what a read returns: a board's ``FeatureFrame`` (or None) with increasing frame ids, an
  exposure time no later than the read's time, windows of integer moments and known flags; a
  head's ``HeadState`` with finite positions within its limits (``LIMIT_SLACK_RAD``) and
  velocities;
* counters: a dict of str to non-negative int, each never decreasing;
* a broken link (when the caller can break one): reads raise nothing but a ``GazeloopError``
  (or recover), ``deactivate`` and ``close`` still succeed, ``outage()`` is a string or None.

Time: the checks pass ``time.monotonic()`` since the check began as the run's time,
``period`` apart at least, as a real-time loop would; a virtual-clock backend takes it alike.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

from drivers.errors import GazeloopError, LifecycleError
from drivers.interfaces import Device, LifecycleState, PanTiltHead, VisionBoard
from drivers.types import BoardRequest, FeatureFrame, HeadSetpoint, HeadState, WindowFlags

CALL_BOUND_S = 0.5
"""The longest a read or write may take before the check calls it blocking: a hang guard."""
LIMIT_SLACK_RAD = 0.05
"""How far past its configured limits a measured position may be (overshoot, encoder noise)."""
CYCLES = 200

_D = TypeVar("_D", bound=Device)


def check_board(
    make: Callable[[], VisionBoard],
    *,
    period: float = 1e-3,
    break_link: Callable[[VisionBoard], None] | None = None,
) -> None:
    """Check a vision board backend; ``make`` returns a new unconfigured board each call."""
    now = _RunTime()
    write = lambda d, t: d.write(t, period, BoardRequest())  # noqa: E731
    _check_lifecycle(make, period, write, now)

    def run(board: VisionBoard) -> None:
        last_id: int | None = None
        for t, frame in _cycles(board, period, write, now):
            if frame is not None:
                last_id = _check_frame(board, frame, t, last_id)
        board.write(now(), period, BoardRequest(reacquire=True))  # a request is taken, not refused

    _check_running(make(), period, write, now, run, break_link)


def check_head(
    make: Callable[[], PanTiltHead],
    *,
    period: float = 1e-3,
    break_link: Callable[[PanTiltHead], None] | None = None,
) -> None:
    """Check a pan-tilt head backend; ``make`` returns a new unconfigured head each call."""
    hold: dict[int, HeadSetpoint] = {}

    def write(head: PanTiltHead, t: float) -> None:
        state = hold.get(id(head))
        if state is not None:  # hold still where it measured itself first: never a jump
            head.write(t, period, state)

    now = _RunTime()
    _check_lifecycle(make, period, lambda d, t: d.write(t, period, HeadSetpoint(0.0, 0.0)), now)

    def run(head: PanTiltHead) -> None:
        first = head.read(now(), period)
        hold[id(head)] = HeadSetpoint(first.pan.position, first.tilt.position)
        for _, state in _cycles(head, period, write, now):
            _check_head_state(head, state)

    _check_running(make(), period, write, now, run, break_link)


# ---- the parts


def _check_running(
    device: _D,
    period: float,
    write: Callable[[_D, float], None],
    now: _RunTime,
    run: Callable[[_D], None],
    break_link: Callable[[_D], None] | None,
) -> None:
    """``device`` configured and activated, ``run`` on it, its link broken (when the caller can),
    then closed and checked closed, however a check failed."""
    try:
        device.configure()
        device.activate()
        run(device)
        if break_link is not None:
            _check_broken_link(device, period, break_link, write, now)
    finally:
        device.close()
    _check_closed(device, period, write)


def _check_lifecycle(
    make: Callable[[], _D], period: float, write: Callable[[_D, float], None], now: _RunTime
) -> None:
    """The lifecycle's rules; ``write`` makes a write the device must refuse before activation."""
    fresh = make()
    assert fresh.state is LifecycleState.UNCONFIGURED, f"a new device is {fresh.state}"
    fresh.close()  # closing what was never configured
    fresh.close()
    assert fresh.state is LifecycleState.CLOSED
    device = make()
    try:
        _refused(lambda: device.read(0.0, period), "read() before configure()")
        _refused(lambda: write(device, 0.0), "write() before configure()")
        _refused(device.activate, "activate() before configure()")
        device.deactivate()  # a no-op, not an error
        device.configure()
        assert device.state is LifecycleState.CONFIGURED
        _refused(device.configure, "configure() twice")
        _refused(lambda: device.read(0.0, period), "read() before activate()")
        _refused(lambda: write(device, 0.0), "write() before activate()")
        device.activate()
        assert device.state is LifecycleState.ACTIVE
        _refused(device.activate, "activate() twice")
        device.read(now(), period)
        device.deactivate()
        assert device.state is LifecycleState.CONFIGURED
        device.deactivate()
        _refused(lambda: device.read(0.0, period), "read() after deactivate()")
        device.activate()  # again, after a deactivate
        device.read(now(), period)
    finally:
        device.close()  # from active: deactivates first
    assert device.state is LifecycleState.CLOSED
    _check_closed(device, period, write)


def _check_closed(device: _D, period: float, write: Callable[[_D, float], None]) -> None:
    device.close()  # idempotent
    _refused(device.configure, "configure() after close()")
    _refused(device.activate, "activate() after close()")
    _refused(lambda: device.read(0.0, period), "read() after close()")
    assert isinstance(device.counters(), dict)
    outage = device.outage()
    assert outage is None or isinstance(outage, str), f"outage() gave {outage!r}"


def _refused(call: Callable[[], object], what: str) -> None:
    try:
        call()
    except LifecycleError:
        return
    raise AssertionError(f"{what} did not raise LifecycleError")


class _RunTime:
    """The run's time as a real-time loop gives it: seconds on the monotonic clock since the check
    began, never going back."""

    def __init__(self) -> None:
        self._start = _time.monotonic()

    def __call__(self) -> float:
        return _time.monotonic() - self._start


def _cycles(
    device: _D, period: float, write: Callable[[_D, float], None], now: _RunTime
) -> Iterator[tuple[float, Any]]:
    """``CYCLES`` cycles of read-then-write, ``period`` apart; yields (time, what read returned),
    checking that neither call blocks and the counters never go down."""
    counters = _counters(device)
    last = -math.inf
    for _ in range(CYCLES):
        t = now()
        while t - last < period:
            _time.sleep(period / 4)
            t = now()
        last = t
        start = _time.monotonic()
        value = device.read(t, period)
        write(device, t)
        spent = _time.monotonic() - start
        assert spent < CALL_BOUND_S, f"read and write took {spent:.3f} s: they must never block"
        counters = _counters(device, counters)
        yield t, value


def _counters(device: Device, before: dict[str, int] | None = None) -> dict[str, int]:
    counts = device.counters()
    assert isinstance(counts, dict), f"counters() gave {type(counts).__name__}"
    for key, value in counts.items():
        assert isinstance(key, str) and isinstance(value, int) and value >= 0, f"counter {key!r} = {value!r}"
        if before is not None and key in before:
            assert value >= before[key], f"counter {key!r} went down: {before[key]} -> {value}"
    return counts


def _check_frame(board: VisionBoard, frame: FeatureFrame, t: float, last_id: int | None) -> int:
    assert isinstance(frame, FeatureFrame), f"read() gave {type(frame).__name__}"
    assert isinstance(frame.frame_id, int), f"frame_id {frame.frame_id!r}"
    assert last_id is None or frame.frame_id > last_id, f"frame id {frame.frame_id} after {last_id}"
    assert math.isfinite(frame.exposure_time) and frame.exposure_time <= t + 1e-6, (
        f"frame {frame.frame_id} exposed at {frame.exposure_time} s, after the read's time {t} s"
    )
    assert isinstance(frame.windows, tuple) and frame.windows, f"frame {frame.frame_id} has no windows"
    known = sum(WindowFlags)
    for window in frame.windows:
        assert all(isinstance(m, int) for m in window.moments), f"moments not integer sums: {window.moments}"
        assert window.moments.m00 >= 0, f"m00 = {window.moments.m00}"
        assert int(window.flags) & ~known == 0, f"unknown flags {int(window.flags):#x}"
    return frame.frame_id


def _check_head_state(head: PanTiltHead, state: HeadState) -> None:
    assert isinstance(state, HeadState), f"read() gave {type(state).__name__}"
    assert math.isfinite(state.stamp), f"stamp {state.stamp}"
    for axis, limits in zip((state.pan, state.tilt), head.limits, strict=True):
        assert math.isfinite(axis.position) and math.isfinite(axis.velocity), f"{axis}"
        low, high = limits.min_position - LIMIT_SLACK_RAD, limits.max_position + LIMIT_SLACK_RAD
        assert low <= axis.position <= high, f"position {axis.position} outside {limits}"


def _check_broken_link(
    device: _D,
    period: float,
    break_link: Callable[[_D], None],
    write: Callable[[_D, float], None],
    now: _RunTime,
) -> None:
    break_link(device)
    for _ in _cycles_tolerating_errors(device, period, write, now):
        pass
    device.deactivate()  # never raises, on a broken link too
    assert device.state is LifecycleState.CONFIGURED
    outage = device.outage()
    assert outage is None or isinstance(outage, str), f"outage() gave {outage!r}"


def _cycles_tolerating_errors(
    device: _D, period: float, write: Callable[[_D, float], None], now: _RunTime
) -> Iterator[None]:
    """Cycles on a broken link: each read or write may raise a ``GazeloopError``, nothing else."""
    for _ in range(CYCLES // 4):
        t = now()
        try:
            device.read(t, period)
            write(device, t)
        except GazeloopError:
            pass
        _time.sleep(period)
        yield
