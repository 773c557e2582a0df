"""What the pty and TCP servers share: the serving thread, the link schedule, sessions, the CLI.

``LinkServer`` owns everything that does not depend on the transport: the
rate limiters, the wake pipe, stop/close with error propagation, the context
manager, the serving loop's unplug handling and the start of each session.
A subclass supplies the transport: ``_serve_step`` (one pass while the link
is up: make sure hosts can reach us, wait for one, serve it with
``_run_session``) and ``_close_transport`` (what an unplug, a stop and
``close`` release); optionally ``_open_transport`` (ready before serving
starts) and ``_session_ended`` (clean up after a host leaves).

``serve_until_stopped`` and ``run_cli`` are the shared bodies of the
modules' ``serve_*`` entry points and command lines.
"""

from __future__ import annotations

import argparse
import contextlib
import select
import signal
import threading
from collections.abc import Callable, Sequence
from typing import ClassVar, Self, TypeVar

from sim_backends.links._stream import SessionEnd, Waker, pump_session, stop_at_stdin_eof
from sim_backends.links.device import ByteDevice, DeviceFactory, resolve_factory
from sim_backends.links.faults import LinkSchedule
from sim_backends.links.rate import RateLimiter, uart_rate

_Waitable = TypeVar("_Waitable")


class LinkServer:
    """One simulated device served to one host at a time over an fd-based transport.

    ``rate``/``rx_rate`` are the device -> host and host -> device link rates
    in bytes/s (``None``: unlimited), ``burst`` the bucket size of both.
    ``clock`` is the time passed to the device (seconds, monotonic).  While
    ``link`` says the link is down the transport is closed.
    """

    _transport: ClassVar[str]
    """Names the transport in the serving thread's name and in ``close``'s error."""

    def __init__(
        self,
        device_factory: DeviceFactory,
        *,
        rate: float | None,
        rx_rate: float | None,
        burst: int | None,
        link: LinkSchedule | None,
        clock: Callable[[], float],
    ) -> None:
        self._factory = device_factory
        self._tx = RateLimiter(rate, burst=burst)
        self._rx = RateLimiter(rx_rate, burst=burst)
        self._link = link
        self._clock = clock
        self._waker = Waker()
        self._stop = threading.Event()
        self._changed = threading.Condition()
        self._thread: threading.Thread | None = None
        # A schedule change must interrupt whatever select the server sleeps in.
        self._unsubscribe = link.subscribe(self._waker.wake) if link is not None else None
        self.sessions = 0
        """Host sessions started so far."""
        self.device: ByteDevice | None = None
        """The current session's device (``None`` between sessions)."""
        self.error: BaseException | None = None
        """What ended ``serve_forever`` abnormally, if anything (a background thread keeps it here)."""

    # -- what a transport supplies ---------------------------------------------

    def _open_transport(self) -> None:
        """Make the transport reachable before serving starts (idempotent); nothing by default."""

    def _serve_step(self, now: float) -> None:
        """One pass of the serving loop while the link is up (at time ``now``)."""
        raise NotImplementedError

    def _close_transport(self) -> None:
        """Release what hosts reach us by (idempotent): on unplug, at the end of serving, on close."""
        raise NotImplementedError

    def _session_ended(self, end: SessionEnd) -> None:
        """Called as a session ends, before the device is dropped and waiters are told; nothing by default."""

    # -- state ----------------------------------------------------------------

    def wait_for(self, predicate: Callable[[Self], bool], timeout: float) -> bool:
        """Block until ``predicate(self)`` holds (re-checked at each state change) or ``timeout`` s pass."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(self), timeout)

    def _notify(self) -> None:
        with self._changed:
            self._changed.notify_all()

    # -- serving --------------------------------------------------------------

    def serve_forever(self) -> None:
        """Serve sessions until ``stop``; returns after releasing the transport."""
        try:
            self._open_transport()
            while not self._stop.is_set():
                now = self._clock()
                if self._link is not None and not self._link.link_up(now):
                    self._close_transport()
                    self._wait([], self._until_link_change(now))
                    continue
                self._serve_step(now)
        except BaseException as err:
            self.error = err
            raise
        finally:
            self._close_transport()

    def _until_link_change(self, now: float) -> float:
        """Seconds until the link schedule next changes (``inf`` if it never does)."""
        if self._link is None:
            return float("inf")
        change = self._link.next_change(now)
        return float("inf") if change is None else max(0.0, change - now)

    def _wait(self, waitables: Sequence[_Waitable], timeout: float) -> list[_Waitable]:
        """Sleep until one of ``waitables`` is readable, a wake-up or ``timeout`` s; the readable ones."""
        ready, _, _ = select.select(
            [self._waker.read_fd, *waitables], [], [], None if timeout == float("inf") else timeout
        )
        if self._waker.read_fd in ready:
            self._waker.drain()
        return [w for w in waitables if w in ready]

    def _run_session(
        self, fd: int, *, on_other_readable: tuple[int, Callable[[], None]] | None = None
    ) -> None:
        """Serve a fresh device to the host on the non-blocking ``fd`` until it leaves, an unplug or stop."""
        self.device = self._factory()
        self.sessions += 1
        self._tx.reset()
        self._rx.reset()
        self._notify()
        end = SessionEnd.STOPPED
        try:
            end = pump_session(
                fd,
                self.device,
                tx=self._tx,
                rx=self._rx,
                clock=self._clock,
                waker=self._waker,
                stopping=self._stop.is_set,
                link=self._link,
                on_other_readable=on_other_readable,
            )
        finally:
            self._session_ended(end)
            self.device = None
            self._notify()

    # -- the serving thread ----------------------------------------------------

    def start(self) -> Self:
        """Open the transport and serve in a daemon thread; returns ``self``."""
        if self._thread is None:
            self._open_transport()
            self._thread = threading.Thread(
                target=self._serve_quietly, name=f"{self._transport.lower()}-server", daemon=True
            )
            self._thread.start()
        return self

    def _serve_quietly(self) -> None:
        with contextlib.suppress(Exception):  # kept in self.error for the owner
            self.serve_forever()

    def stop(self) -> None:
        """Ask ``serve_forever`` to return (idempotent; thread- and signal-safe)."""
        self._stop.set()
        self._waker.wake()

    def close(self) -> None:
        """Stop, join the serving thread and release the transport and the wake pipe (idempotent).

        If the serving thread died of an error, the first ``close`` raises
        ``RuntimeError`` from it, so a test cannot miss a server that broke.
        """
        self.stop()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join()
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        self._close_transport()
        self._waker.close()
        if thread is not None and self.error is not None:
            raise RuntimeError(f"the {self._transport} server failed") from self.error

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
"""What stops a device server by default: a supervisor, Ctrl-C, its terminal closing."""


def exit_status(stopped_by: int | None) -> int:
    """A server's exit status after a stop: 0 after stdin EOF (or a return of ``serve_forever``),
    128 + the signal's number after a stop signal, as every gazeloop command reports a signal."""
    return 0 if stopped_by is None else 128 + stopped_by


def serve_until_stopped(
    server: LinkServer,
    address: Callable[[], str],
    *,
    on_ready: Callable[[str], None] | None,
    stop_signals: Sequence[int],
    stdin_eof_stops: bool,
) -> int | None:
    """Serve in this thread until a stop signal (or stdin EOF), then close; the body of ``serve_*``.

    ``address()`` makes the transport reachable and returns what a host
    opens; it runs once the signal handlers are in place, so a signal that
    arrives while it runs still stops the server.  ``on_ready`` gets that
    address (default: print it on stdout, one line, flushed).  The previous
    signal handlers are restored on return.  Returns the number of the signal
    that stopped it, or None.
    """
    stopped_by: list[int] = []

    def stop(signum: int, _frame: object) -> None:
        stopped_by.append(signum)
        server.stop()

    previous = {sig: signal.signal(sig, stop) for sig in stop_signals}
    try:
        where = address()
        if on_ready is None:
            print(where, flush=True)
        else:
            on_ready(where)
        if stdin_eof_stops:
            stop_at_stdin_eof(server.stop)
        server.serve_forever()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        server.close()
    return stopped_by[0] if stopped_by else None


def add_rate_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--rate``/``--baud`` (device -> host) and ``--rx-rate`` (host -> device), read by ``run_cli``."""
    rate = parser.add_mutually_exclusive_group()
    rate.add_argument("--rate", type=float, help="device -> host rate in bytes/s (default unlimited)")
    rate.add_argument("--baud", type=int, help="device -> host rate of a UART at this baud rate (8N1)")
    parser.add_argument("--rx-rate", type=float, help="host -> device rate in bytes/s (default unlimited)")


def run_cli(
    argv: Sequence[str] | None,
    *,
    prog: str,
    description: str,
    add_options: Callable[[argparse.ArgumentParser], None],
    serve: Callable[[DeviceFactory, argparse.Namespace, float | None], int | None],
) -> int:
    """A device server's command line: parse ``argv``, load the factory, serve; returns the exit status.

    ``add_options`` adds the transport's own options and calls
    ``add_rate_options`` among them (where it goes is where ``--help`` lists
    it); ``serve(factory, ns, tx_rate)`` serves until stopped, ``tx_rate``
    being ``--rate`` or the rate ``--baud`` gives, and returns the stop signal
    (``exit_status``).
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("factory", help="package.module:callable returning a ByteDevice")
    parser.add_argument("args", nargs="*", help="factory arguments, as strings")
    add_options(parser)
    parser.add_argument("--stdin-eof-stops", action="store_true", help="stop when stdin is closed")
    ns = parser.parse_intermixed_args(argv)
    try:
        factory = resolve_factory(ns.factory)
    except (ValueError, ImportError, AttributeError, TypeError) as err:
        parser.error(f"cannot load the factory: {err}")
    args = tuple(ns.args)
    try:
        stopped_by = serve(lambda: factory(*args), ns, uart_rate(ns.baud) if ns.baud is not None else ns.rate)
    except BrokenPipeError:
        # stdout closed under us before the address was printed: nobody to serve.
        return 1
    return exit_status(stopped_by)
