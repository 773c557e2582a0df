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
import socket
import sys
import time
from collections.abc import Callable, Sequence

from sim_backends.links._server import (
    STOP_SIGNALS,
    LinkServer,
    add_rate_options,
    run_cli,
    serve_until_stopped,
)
from sim_backends.links.device import DeviceFactory
from sim_backends.links.faults import LinkSchedule


class TcpServer(LinkServer):
    """One simulated device behind one TCP port; see the module docstring for sessions and unplug.

    ``rate``/``rx_rate``/``burst``/``clock`` as for ``PtyServer``.  The
    socket is bound in the constructor (so ``port`` is known at once);
    serve with the context manager (a background thread) or
    ``serve_forever``.  ``stop`` is idempotent and thread/signal-safe.
    """

    _transport = "TCP"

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
        super().__init__(device_factory, rate=rate, rx_rate=rx_rate, burst=burst, link=link, clock=clock)
        self._host = host
        self._listener: socket.socket | None = None
        self._port = port
        self._listen()
        self.rejected = 0
        """Clients turned away because another was being served."""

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

    def _close_transport(self) -> None:
        if self._listener is not None:
            self._listener.close()
            self._listener = None
            self._notify()

    def _serve_step(self, now: float) -> None:
        self._listen()  # again after an unplug
        assert self._listener is not None
        if self._listener in self._wait([self._listener], self._until_link_change(now)):
            try:
                client, _ = self._listener.accept()
            except (BlockingIOError, ConnectionAbortedError):
                return
            with client:
                client.setblocking(False)
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._run_session(
                    client.fileno(), on_other_readable=(self._listener.fileno(), self._turn_away)
                )

    def _turn_away(self) -> None:
        if self._listener is None:
            return
        try:
            extra, _ = self._listener.accept()
        except (BlockingIOError, ConnectionAbortedError):
            return
        extra.close()
        self.rejected += 1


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
    stop_signals: Sequence[int] = STOP_SIGNALS,
    stdin_eof_stops: bool = False,
) -> int | None:
    """Serve ``device_factory`` on ``host:port`` in this thread until a stop signal; the CLI entry point.

    ``on_ready(url)`` gets ``socket://HOST:PORT`` once listening (default:
    print it, one line, flushed).  Signals and ``stdin_eof_stops`` as for
    ``serve_pty`` (main thread only unless ``stop_signals`` is empty); so is what it returns.
    """
    server = TcpServer(device_factory, host, port, rate=rate, rx_rate=rx_rate, burst=burst, link=link)
    return serve_until_stopped(
        server,
        lambda: server.url,
        on_ready=on_ready,
        stop_signals=stop_signals,
        stdin_eof_stops=stdin_eof_stops,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """The command line described in the module docstring; returns the exit status."""

    def add_options(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
        parser.add_argument("--port", type=int, default=0, help="port (0: pick a free one and print it)")
        add_rate_options(parser)

    def serve(factory: DeviceFactory, ns: argparse.Namespace, tx_rate: float | None) -> int | None:
        return serve_tcp(
            factory, ns.host, ns.port, rate=tx_rate, rx_rate=ns.rx_rate, stdin_eof_stops=ns.stdin_eof_stops
        )

    return run_cli(
        argv,
        prog="python -m sim_backends.links.tcp_server",
        description="Serve a simulated device on TCP.",
        add_options=add_options,
        serve=serve,
    )


if __name__ == "__main__":
    sys.exit(main())
