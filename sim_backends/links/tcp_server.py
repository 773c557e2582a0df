"""Serve a simulated device on a TCP socket, as a serial-to-Ethernet bridge would.

The host connects with pyserial as ``socket://127.0.0.1:PORT`` (in a gazeloop
address ``serial://socket://127.0.0.1:PORT``).  Port 0 picks a free port;
``TcpServer.port``/``url`` report it.

Sessions.  One client at a time: each accepted connection gets a fresh
device from ``device_factory``; a client that connects while another is
served is accepted and closed at once (its reads see end of file: "busy",
rather than a connection left hanging in the backlog).  A disconnect ends the
session, bytes in flight are lost, and the server waits for the next client.
``TCP_NODELAY`` is set so small frames are not held back by Nagle's
algorithm (the link rate is modelled by the ``RateLimiter`` instead).

Unplug.  While ``link`` says the link is down the client is disconnected and
the listening socket is closed, so connecting is refused; when it comes back
the server listens on the same port again.

Command line (``gazeloop sim cpv --tcp`` does the same with the CPV board)::

    python -m sim_backends.links.tcp_server package.module:factory [ARG ...]
        [--host 127.0.0.1] [--port 0] [--rate BYTES_PER_S | --baud BAUD]
        [--rx-rate BYTES_PER_S] [--stdin-eof-stops]

prints ``socket://HOST:PORT`` (one line) and serves until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import contextlib
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence

from sim_backends.links._stream import Waker, pump_session, stop_at_stdin_eof
from sim_backends.links.device import ByteDevice, DeviceFactory, resolve_factory
from sim_backends.links.faults import LinkSchedule
from sim_backends.links.rate import RateLimiter, uart_rate


class TcpServer:
    """One simulated device behind one TCP port; see the module docstring for sessions and unplug.

    ``rate``/``rx_rate``/``burst``/``clock`` as for ``PtyServer``.  The
    socket is bound in the constructor (so ``port`` is known at once);
    serve with the context manager (a background thread) or
    ``serve_forever``.  ``stop`` is idempotent and thread/signal-safe.
    """

    def __init__(
        self,
        device_factory: DeviceFactory,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        rate: float | None = None,
        rx_rate: float | None = None,
        burst: int | None = None,
        link: LinkSchedule | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._factory = device_factory
        self._host = host
        self._tx = RateLimiter(rate, burst=burst)
        self._rx = RateLimiter(rx_rate, burst=burst)
        self._link = link
        self._clock = clock
        self._waker = Waker()
        self._stop = threading.Event()
        self._changed = threading.Condition()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._unsubscribe = link.subscribe(self._waker.wake) if link is not None else None
        self._port = port
        self._listen()
        self.sessions = 0
        """Client sessions started so far."""
        self.rejected = 0
        """Clients turned away because another was being served."""
        self.device: ByteDevice | None = None
        """The current session's device (``None`` between sessions)."""
        self.error: BaseException | None = None
        """What ended ``serve_forever`` abnormally, if anything."""

    @property
    def port(self) -> int:
        """The TCP port (the one picked, if 0 was asked)."""
        return self._port

    @property
    def url(self) -> str:
        """The pyserial URL of the device: ``socket://HOST:PORT``."""
        return f"socket://{self._host}:{self._port}"

    @property
    def is_listening(self) -> bool:
        """True while clients can connect (false while the link is down or after close)."""
        return self._listener is not None

    def wait_for(self, predicate: Callable[[TcpServer], bool], timeout: float) -> bool:
        """Block until ``predicate(self)`` holds (re-checked at each state change) or ``timeout`` s pass."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(self), timeout)

    def _notify(self) -> None:
        with self._changed:
            self._changed.notify_all()

    def _listen(self) -> None:
        if self._listener is not None:
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            # Rebinding the same port after an unplug must not wait out TIME_WAIT.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((self._host, self._port))
            sock.listen(1)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        self._port = sock.getsockname()[1]
        self._listener = sock
        self._notify()

    def _close_listener(self) -> None:
        if self._listener is not None:
            self._listener.close()
            self._listener = None
            self._notify()

    def _until_link_change(self, now: float) -> float | None:
        if self._link is None:
            return None
        change = self._link.next_change(now)
        return None if change is None else max(0.0, change - now)

    def serve_forever(self) -> None:
        """Serve clients until ``stop``; returns after closing the sockets."""
        try:
            while not self._stop.is_set():
                now = self._clock()
                timeout = self._until_link_change(now)
                if self._link is not None and not self._link.link_up(now):
                    self._close_listener()
                    self._wait([], timeout)
                    continue
                self._listen()
                assert self._listener is not None
                ready = self._wait([self._listener], timeout)
                if self._listener in ready:
                    try:
                        client, _ = self._listener.accept()
                    except (BlockingIOError, ConnectionAbortedError):
                        continue
                    self._run_session(client)
        except BaseException as err:
            self.error = err
            raise
        finally:
            self._close_listener()

    def _wait(self, socks: list[socket.socket], timeout: float | None) -> list[socket.socket]:
        ready, _, _ = select.select([self._waker.read_fd, *socks], [], [], timeout)
        if self._waker.read_fd in ready:
            self._waker.drain()
        return [s for s in socks if s in ready]

    def _turn_away(self) -> None:
        if self._listener is None:
            return
        try:
            extra, _ = self._listener.accept()
        except (BlockingIOError, ConnectionAbortedError):
            return
        extra.close()
        self.rejected += 1

    def _run_session(self, client: socket.socket) -> None:
        with client:
            client.setblocking(False)
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.device = self._factory()
            self.sessions += 1
            self._tx.reset()
            self._rx.reset()
            self._notify()
            assert self._listener is not None
            try:
                pump_session(
                    client.fileno(),
                    self.device,
                    tx=self._tx,
                    rx=self._rx,
                    clock=self._clock,
                    waker=self._waker,
                    stopping=self._stop.is_set,
                    link=self._link,
                    on_other_readable=(self._listener.fileno(), self._turn_away),
                )
            finally:
                self.device = None
                self._notify()

    def start(self) -> TcpServer:
        """Serve in a daemon thread; returns ``self``."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._serve_quietly, name="tcp-server", daemon=True)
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
        """Stop, join, close the sockets (idempotent); raises ``RuntimeError`` once if serving failed."""
        self.stop()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join()
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        self._close_listener()
        self._waker.close()
        if thread is not None and self.error is not None:
            raise RuntimeError("the TCP server failed") from self.error

    def __enter__(self) -> TcpServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_tcp(
    device_factory: DeviceFactory,
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    rate: float | None = None,
    rx_rate: float | None = None,
    burst: int | None = None,
    link: LinkSchedule | None = None,
    on_ready: Callable[[str], None] | None = None,
    stop_signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT),
    stdin_eof_stops: bool = False,
) -> None:
    """Serve ``device_factory`` on ``host:port`` in this thread until a stop signal; the CLI entry point.

    ``on_ready(url)`` gets ``socket://HOST:PORT`` once listening (default:
    print it, one line, flushed).  Signals and ``stdin_eof_stops`` as for
    ``serve_pty`` (main thread only unless ``stop_signals`` is empty).
    """
    server = TcpServer(device_factory, host, port, rate=rate, rx_rate=rx_rate, burst=burst, link=link)
    previous = {sig: signal.signal(sig, lambda _sig, _frame: server.stop()) for sig in stop_signals}
    try:
        if on_ready is None:
            print(server.url, flush=True)
        else:
            on_ready(server.url)
        if stdin_eof_stops:
            stop_at_stdin_eof(server.stop)
        server.serve_forever()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        server.close()


def main(argv: Sequence[str] | None = None) -> int:
    """The command line described in the module docstring; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m sim_backends.links.tcp_server", description="Serve a simulated device on TCP."
    )
    parser.add_argument("factory", help="package.module:callable returning a ByteDevice")
    parser.add_argument("args", nargs="*", help="factory arguments, as strings")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    parser.add_argument("--port", type=int, default=0, help="port (0: pick a free one and print it)")
    rate = parser.add_mutually_exclusive_group()
    rate.add_argument("--rate", type=float, help="device -> host rate in bytes/s (default unlimited)")
    rate.add_argument("--baud", type=int, help="device -> host rate of a UART at this baud rate (8N1)")
    parser.add_argument("--rx-rate", type=float, help="host -> device rate in bytes/s (default unlimited)")
    parser.add_argument("--stdin-eof-stops", action="store_true", help="stop when stdin is closed")
    ns = parser.parse_intermixed_args(argv)
    try:
        factory = resolve_factory(ns.factory)
    except (ValueError, ImportError, AttributeError, TypeError) as err:
        parser.error(f"cannot load the factory: {err}")
    args = tuple(ns.args)
    try:
        serve_tcp(
            lambda: factory(*args),
            ns.host,
            ns.port,
            rate=uart_rate(ns.baud) if ns.baud is not None else ns.rate,
            rx_rate=ns.rx_rate,
            stdin_eof_stops=ns.stdin_eof_stops,
        )
    except BrokenPipeError:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
