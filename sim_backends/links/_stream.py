"""The loop shared by the fd-based transports (pty, TCP): one device, one host session.

One thread, no busy waiting: each pass moves what can move (host bytes into
``receive`` within the host -> device budget, device bytes out within the
device -> host budget), then sleeps in ``select`` until the earliest of:
the fd becomes readable or (with bytes pending) writable, the device's
``next_event``, the moment a throttled budget refills, the link schedule's
next change, or a wake-up byte on ``wake_fd`` (stop, unplug).
"""

from __future__ import annotations

import contextlib
import enum
import errno
import math
import os
import select
import sys
import threading
from collections.abc import Callable

from sim_backends.links.device import ByteDevice
from sim_backends.links.faults import LinkSchedule
from sim_backends.links.rate import RateLimiter

# Errors meaning "the host side went away": EIO is a pty whose slave was
# closed, the others a socket reset or closed by its peer.
_GONE = {errno.EIO, errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN, errno.ESHUTDOWN}

# A device that claims to have bytes and then gives none is retried this
# often instead of spinning (a contract violation, but not worth a hang).
_MISBEHAVING_DEVICE_RETRY_S = 1e-3


class SessionEnd(enum.Enum):
    """Why ``pump_session`` returned."""

    HOST_CLOSED = "host closed"
    LINK_DOWN = "link down"
    STOPPED = "stopped"


class Waker:
    """A self-pipe: ``wake()`` from any thread (or a signal handler) interrupts a ``select``."""

    def __init__(self) -> None:
        self.read_fd, self.write_fd = os.pipe()
        os.set_blocking(self.read_fd, False)
        os.set_blocking(self.write_fd, False)
        self._closed = False

    def wake(self) -> None:
        """Make ``read_fd`` readable (never blocks; a full pipe already wakes)."""
        if self._closed:
            return
        with contextlib.suppress(OSError):  # BlockingIOError: a full pipe already wakes
            os.write(self.write_fd, b"\0")

    def drain(self) -> None:
        """Consume pending wake-ups."""
        with contextlib.suppress(OSError):  # BlockingIOError: drained
            while os.read(self.read_fd, 4096):
                pass

    def close(self) -> None:
        """Close both ends (idempotent)."""
        if not self._closed:
            self._closed = True
            os.close(self.read_fd)
            os.close(self.write_fd)


def pump_session(
    fd: int,
    device: ByteDevice,
    *,
    tx: RateLimiter,
    rx: RateLimiter,
    clock: Callable[[], float],
    waker: Waker,
    stopping: Callable[[], bool],
    link: LinkSchedule | None = None,
    on_other_readable: tuple[int, Callable[[], None]] | None = None,
) -> SessionEnd:
    """Serve ``device`` on the non-blocking ``fd`` until the host leaves, the link drops or a stop.

    ``tx`` meters device -> host bytes (charged when taken from the device),
    ``rx`` host -> device bytes.  Bytes taken from the device but not yet
    accepted by the OS are lost when the session ends, as on a real wire.
    ``on_other_readable`` is one more fd to watch and what to do when it is
    readable (the TCP server turns away a second client with it).
    """
    pending = bytearray()
    while True:
        if stopping():
            return SessionEnd.STOPPED
        now = clock()
        if link is not None and not link.link_up(now):
            return SessionEnd.LINK_DOWN
        progressed = False

        # Host -> device, within the receive budget.
        rx_budget = rx.budget(now)
        if rx_budget:
            try:
                data = os.read(fd, rx_budget)
            except BlockingIOError:
                data = None
            except OSError as err:
                if err.errno in _GONE:
                    return SessionEnd.HOST_CLOSED
                raise
            if data == b"":
                return SessionEnd.HOST_CLOSED
            if data:
                # The bytes arrived by now, not by the top of the loop: a server descheduled in
                # between would stamp a ping's reception before the host sent it.
                now = clock()
                rx.consume(len(data), now)
                device.receive(data, now)
                progressed = True

        # Device -> host: take new bytes only once the last ones left, so
        # what waits in ``pending`` never exceeds one budget.
        if not pending:
            budget = tx.budget(now)
            if budget:
                data = device.transmit(now, budget)
                if len(data) > budget:
                    name = type(device).__name__
                    raise RuntimeError(f"{name}.transmit returned {len(data)}  > budget {budget}")
                if data:
                    tx.consume(len(data), now)
                    pending += data
        if pending:
            try:
                sent = os.write(fd, pending)
            except BlockingIOError:
                sent = 0
            except OSError as err:
                if err.errno in _GONE:
                    return SessionEnd.HOST_CLOSED
                raise
            if sent:
                del pending[:sent]
                progressed = True

        # How long may we sleep?
        timeout = math.inf
        if progressed:
            timeout = 0.0
        elif not pending:
            event = device.next_event(now)
            if event is not None:
                if event > now:
                    timeout = event - now
                elif tx.budget(now) == 0:
                    timeout = tx.time_until(tx.wake_quantum, now)
                else:
                    timeout = _MISBEHAVING_DEVICE_RETRY_S
        if rx.budget(now) == 0:
            timeout = min(timeout, rx.time_until(rx.wake_quantum, now))
        if link is not None:
            change = link.next_change(now)
            if change is not None:
                timeout = min(timeout, max(0.0, change - now))

        readers = [waker.read_fd]
        if rx.budget(now):
            readers.append(fd)
        if on_other_readable is not None:
            readers.append(on_other_readable[0])
        writers = [fd] if pending else []
        ready, _, _ = select.select(readers, writers, [], None if math.isinf(timeout) else timeout)
        if waker.read_fd in ready:
            waker.drain()
        if on_other_readable is not None and on_other_readable[0] in ready:
            on_other_readable[1]()


def stop_at_stdin_eof(stop: Callable[[], None]) -> None:
    """Call ``stop`` when stdin reaches end of file (a daemon thread watches it).

    A server started with a pipe as stdin thereby dies with its parent: the
    pipe closes when the parent exits, however it exits.
    """

    fd = sys.stdin.fileno()

    def watch() -> None:
        # os.read on the raw fd, not sys.stdin: a daemon thread blocked inside
        # a buffered reader holds its lock and aborts interpreter shutdown.
        with contextlib.suppress(OSError):
            while os.read(fd, 4096):
                pass
        stop()

    threading.Thread(target=watch, name="stdin-watch", daemon=True).start()
