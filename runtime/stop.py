"""One orderly stop for SIGINT, SIGTERM and SIGHUP.

A lab stops gazeloop with Ctrl-C (SIGINT), through a supervisor (``timeout``, systemd, docker:
SIGTERM) or by closing its terminal (SIGHUP).  Each is the same stop: every device deactivated
in reverse order (drives halted, disabled and NMT pre-operational), temporary files removed, the
summary printed, and the exit status ``128 + the signal's number`` (130, 143, 129).

``handling_stop_signals()`` installs the handlers for one command.  What the first signal does
depends on where the main thread is, a stack of scopes that code declares:

* ``interruptible()`` (and outside every scope): the signal raises ``StopRequested`` at once,
  out of whatever blocking wait the thread is in (an SDO answer, a handshake).  It is a
  ``KeyboardInterrupt``, so code written for Ctrl-C unwinds the same way for all three.
* ``deferred()``: the signal is only noted.  The control loop polls ``requested()`` after each
  cycle and ends after the cycle it arrived in, never in the middle of one; a shutdown in a
  deferred scope is never cut short.  Entering ``interruptible()`` with a stop already
  noted raises at once.

Cleanup code belongs in a deferred scope that is entered *before* the ``try`` whose ``finally``
holds it, with only the work that may be cut short in an interruptible scope inside::

    with stop.deferred():
        try:
            with stop.interruptible():
                start_devices()
            run_loop(should_stop=stop.is_requested)
        finally:
            stop_devices()  # runs whole, whatever the signal

After the first signal every further one is reported on stderr and otherwise ignored: a second
Ctrl-C must not skip the drives' disable.  A shutdown that still hangs (a link whose driver
blocks past its own timeouts) is bounded: ``shutdown_timeout_s`` after the first signal the
process says so on stderr and exits with the signal's status, without finishing.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
SHUTDOWN_TIMEOUT_S = 10.0
"""How long a stop may take after its signal before the process exits without finishing it."""


class StopRequested(KeyboardInterrupt):
    """A stop signal arrived where the work may be cut short; ``signal`` says which."""

    def __init__(self, signum: int) -> None:
        self.signal = signal.Signals(signum)
        super().__init__(f"stopped by {self.signal.name}")

    @property
    def exit_status(self) -> int:
        return exit_status_of(self.signal)


def exit_status_of(sig: signal.Signals) -> int:
    """The exit status of a process stopped by ``sig``, as a shell reports it: 128 + its number."""
    return 128 + int(sig)


class _State:
    """What the handlers share with the code they stop (one per process, as signal handlers are)."""

    def __init__(self) -> None:
        self.requested: signal.Signals | None = None
        self.scopes: list[bool] = []  # True: interruptible, False: deferred; the last one rules
        self.watchdog: threading.Timer | None = None

    def reset(self) -> None:
        if self.watchdog is not None:
            self.watchdog.cancel()
        self.__init__()  # type: ignore[misc]


_state = _State()


def requested() -> signal.Signals | None:
    """The stop signal that arrived since the handlers were installed, or None."""
    return _state.requested


def is_requested() -> bool:
    """Whether a stop signal arrived (the scheduler's ``should_stop``)."""
    return _state.requested is not None


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A scope in which a stop signal is only noted (see the module docstring)."""
    _state.scopes.append(False)
    try:
        yield
    finally:
        _state.scopes.pop()


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """A scope in which a stop signal raises ``StopRequested`` at once; raises on entry if one
    was already noted."""
    _state.scopes.append(True)
    try:
        if _state.requested is not None:
            raise StopRequested(_state.requested)
        yield
    finally:
        _state.scopes.pop()


def print_to_stderr(line: str) -> None:
    """``line`` on stderr; nothing if stderr is gone (SIGHUP: the terminal closed)."""
    with contextlib.suppress(OSError, ValueError):
        print(line, file=sys.stderr, flush=True)


@contextlib.contextmanager
def handling_stop_signals(
    shutdown_timeout_s: float = SHUTDOWN_TIMEOUT_S,
    give_up: Callable[[int], None] = os._exit,
) -> Iterator[None]:
    """Install the stop handlers for the block (main thread only; elsewhere a no-op).

    ``give_up(status)`` ends the process when a stop outlasts ``shutdown_timeout_s``.  The
    previous handlers are restored on leaving, and what was noted is forgotten.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_timeout(sig: signal.Signals) -> None:
        print_to_stderr(
            f"gazeloop: the stop after {sig.name} did not finish within {shutdown_timeout_s:g} s; exiting now"
        )
        give_up(exit_status_of(sig))

    def handle(signum: int, _frame: object) -> None:
        sig = signal.Signals(signum)
        if _state.requested is not None:
            first = _state.requested.name
            print_to_stderr(f"gazeloop: {sig.name} ignored: already stopping after {first}, devices first")
            return
        _state.requested = sig
        _state.watchdog = threading.Timer(shutdown_timeout_s, on_timeout, (sig,))
        _state.watchdog.daemon = True
        _state.watchdog.start()
        if not _state.scopes or _state.scopes[-1]:
            raise StopRequested(signum)

    previous = {sig: signal.signal(sig, handle) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _state.reset()
