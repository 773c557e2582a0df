"""Serve a simulated device on a pseudo-terminal, as a USB CDC board appears on /dev/ttyACM0.

The host opens the slave side like any serial port (``serial.serial_for_url
("/dev/pts/N")``, or ``serial:///dev/pts/N`` in a gazeloop address); the
server holds the master side.  The slave is put in raw mode so no line
discipline echoes, translates CR/LF or swallows control bytes (pyserial sets
raw mode again when it opens the port; a plain ``open()`` gets it from us).

Sessions.  The server keeps no slave fd open, so the kernel tells it whether
a host has the port open (the master reports hang-up otherwise).  Each host
open starts a session with a fresh device from ``device_factory``; a host
close ends it (bytes in flight are lost) and the server waits for the next
open.  Detecting an open needs a poll (the kernel has no event for it), every
``open_poll_s``; a close is seen at once.  A close and reopen faster than
the poll may be seen as one session.

Unplug.  While ``link`` says the link is down the pty is gone: the master is
closed, so a host with the port open reads EIO (pyserial raises
``SerialException``), and the path vanishes.  When the link comes back a new
pty is made; its /dev/pts number may differ, so give ``symlink`` for a stable
path (like /dev/serial/by-id/...): it always points at the current pty and
is absent while unplugged.

Command line (what ``spawn_pty_device`` runs; ``gazeloop sim cpv --pty`` does
the same with the CPV board)::

    python -m sim_backends.links.pty_server package.module:factory [ARG ...]
        [--rate BYTES_PER_S | --baud BAUD] [--rx-rate BYTES_PER_S]
        [--symlink PATH] [--stdin-eof-stops]

prints the device path on stdout (one line), serves until SIGTERM or SIGINT
(or, with ``--stdin-eof-stops``, until its stdin closes, so it cannot outlive
a parent that dies), then exits with status 0.  ``ARG``\\ s are passed to the
factory as strings, for every session.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import signal
import subprocess
import sys
import tempfile
import termios
import time
import tty
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from sim_backends.links._server import (
    STOP_SIGNALS,
    LinkServer,
    add_rate_options,
    exit_status,
    run_cli,
    serve_until_stopped,
)
from sim_backends.links._stream import SessionEnd
from sim_backends.links.device import DeviceFactory
from sim_backends.links.faults import LinkSchedule


class PtyServer(LinkServer):
    """One simulated device on one pseudo-terminal; see the module docstring for sessions and unplug.

    ``rate``/``rx_rate`` are the device -> host and host -> device link rates
    in bytes/s (``None``: unlimited), ``burst`` the bucket size of both.
    ``clock`` is the time passed to the device (seconds, monotonic).

    Use as a context manager (serves in a background thread), or call
    ``serve_forever`` in a thread of your own.  ``stop`` is idempotent and
    safe from any thread and from a signal handler; ``close`` stops, joins and
    releases the pty.
    """

    _transport = "pty"

    def __init__(
        self,
        device_factory: DeviceFactory,
        *,
        rate: float | None = None,
        rx_rate: float | None = None,
        burst: int | None = None,
        link: LinkSchedule | None = None,
        symlink: str | os.PathLike[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        open_poll_s: float = 0.002,
    ) -> None:
        self._symlink = Path(symlink) if symlink is not None else None
        self._open_poll_s = open_poll_s
        self._master: int | None = None
        self._slave_name: str | None = None
        super().__init__(device_factory, rate=rate, rx_rate=rx_rate, burst=burst, link=link, clock=clock)

    # -- state ----------------------------------------------------------------

    @property
    def path(self) -> str:
        """The path a host opens: the symlink if one was given, else the current /dev/pts/N."""
        if self._symlink is not None:
            return str(self._symlink)
        if self._slave_name is None:
            raise RuntimeError("the pty is not open (call open() or start(), or the link is down)")
        return self._slave_name

    @property
    def is_open(self) -> bool:
        """True while the pty exists (false while the link is down or after close)."""
        return self._master is not None

    # -- the pty --------------------------------------------------------------

    def open(self) -> str:
        """Create the pty if there is none; return ``path`` (idempotent)."""
        if self._master is None:
            master, slave = os.openpty()
            try:
                tty.setraw(slave, termios.TCSANOW)
                name = os.ttyname(slave)
            finally:
                # No slave fd of ours: then the master reports hang-up
                # exactly when no host has the port open.
                os.close(slave)
            os.set_blocking(master, False)
            if self._symlink is not None:
                tmp = self._symlink.with_name(self._symlink.name + ".tmp")
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                tmp.symlink_to(name)
                tmp.replace(self._symlink)  # atomic: a host never sees a half-made link
            # Open only once the link is in place: a host that waits for is_open (the replug
            # test did) then finds the path (it once met FileNotFoundError in between).
            self._master, self._slave_name = master, name
            self._notify()
        return self.path

    def _open_transport(self) -> None:
        # The pty exists as soon as serving starts, so ``path`` is valid
        # even while the serving thread has not run yet.
        self.open()

    def _close_transport(self) -> None:
        if self._symlink is not None:
            with contextlib.suppress(FileNotFoundError):
                self._symlink.unlink()
        if self._master is not None:
            os.close(self._master)
            self._master = None
            self._slave_name = None
        self._notify()

    def _host_present(self) -> bool:
        assert self._master is not None
        poller = select.poll()
        poller.register(self._master, select.POLLIN)
        return not any(ev & select.POLLHUP for _, ev in poller.poll(0))

    # -- serving --------------------------------------------------------------

    def _serve_step(self, now: float) -> None:
        self.open()  # again after an unplug
        if not self._host_present():
            # The kernel has no event for a host opening the slave: poll.
            self._wait([], min(self._open_poll_s, self._until_link_change(now)))
            return
        assert self._master is not None
        self._run_session(self._master)

    def _session_ended(self, end: SessionEnd) -> None:
        if end is SessionEnd.HOST_CLOSED and self._master is not None:
            # The old session's device bytes still queued for the slave
            # are not the next host's (a plain open() does not flush).
            # Only that direction: the master reads EIO only once the
            # old host's bytes are all read, and a new host may already
            # be writing.  Done before anyone is told the session ended.
            with contextlib.suppress(termios.error, OSError):
                termios.tcflush(self._master, termios.TCOFLUSH)


def serve_pty(
    device_factory: DeviceFactory,
    *,
    rate: float | None = None,
    rx_rate: float | None = None,
    burst: int | None = None,
    link: LinkSchedule | None = None,
    symlink: str | os.PathLike[str] | None = None,
    on_ready: Callable[[str], None] | None = None,
    stop_signals: Sequence[int] = STOP_SIGNALS,
    stdin_eof_stops: bool = False,
) -> int | None:
    """Serve ``device_factory`` on a new pty in this thread until a stop signal; the CLI entry point.

    ``on_ready(path)`` is called once the pty exists (default: print the
    path on stdout, one line, flushed).  ``stop_signals`` get handlers that
    stop the server (the previous handlers are restored on return), so this
    must run in the main thread unless ``stop_signals`` is empty.  With
    ``stdin_eof_stops`` the server also stops when stdin reaches end of file.
    Returns the stop signal's number (None after stdin EOF); errors of the server propagate.
    """
    server = PtyServer(device_factory, rate=rate, rx_rate=rx_rate, burst=burst, link=link, symlink=symlink)
    return serve_until_stopped(
        server, server.open, on_ready=on_ready, stop_signals=stop_signals, stdin_eof_stops=stdin_eof_stops
    )


# -- running a device in a child process -----------------------------------------


@dataclass
class DeviceProcess:
    """A device server running in a child process: what it printed, and the process."""

    path: str
    """The first line the child printed (the device path or URL)."""
    process: subprocess.Popen[bytes] = field(repr=False)

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self.process.pid

    @property
    def returncode(self) -> int | None:
        """The exit status once the child has been reaped, else ``None``."""
        return self.process.returncode


def _read_line(fd: int, deadline: float) -> bytes:
    """Bytes up to the first newline on ``fd``, waiting at most until ``deadline`` (monotonic)."""
    buf = bytearray()
    while b"\n" not in buf:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError("the device process printed no path in time")
        ready, _, _ = select.select([fd], [], [], remaining)
        if ready:
            chunk = os.read(fd, 4096)
            if not chunk:
                break  # EOF: the child died or closed stdout
            buf += chunk
    return bytes(buf)


@contextlib.contextmanager
def spawn_device_process(
    argv: Sequence[str],
    *,
    timeout: float = 10.0,
    cwd: str | os.PathLike[str] | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[DeviceProcess]:
    """Run ``argv`` (a server that prints its device path as its first line), yield it, stop it.

    The child gets a pipe as stdin, closed on exit (pass ``--stdin-eof-stops``
    to a pty server so it also dies with us).  On exit the child gets
    SIGTERM and ``timeout`` seconds to exit; if it does not, it is killed and
    ``RuntimeError`` is raised.  If it exits with another status than a stop
    by that SIGTERM (143, ``exit_status``), or dies before printing a path,
    ``RuntimeError`` carries its stderr.  No child outlives the ``with`` block.
    """
    with tempfile.TemporaryFile() as stderr:
        proc = subprocess.Popen(
            list(argv), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr, cwd=cwd, env=env
        )
        assert proc.stdin is not None and proc.stdout is not None

        def stderr_text() -> str:
            stderr.seek(0)
            return stderr.read().decode(errors="replace").strip()

        body_ok = False
        try:
            line = _read_line(proc.stdout.fileno(), time.monotonic() + timeout)
            if not line.endswith(b"\n"):
                proc.wait(timeout)
                raise RuntimeError(
                    f"{argv[0]} exited ({proc.returncode}) before printing a path: {stderr_text()}"
                )
            yield DeviceProcess(path=line.decode().strip(), process=proc)
            body_ok = True
        finally:
            stopped = proc.poll() is None
            if stopped:
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                if body_ok:
                    raise RuntimeError(f"{argv[0]} ignored SIGTERM for {timeout} s and was killed") from None
            finally:
                with contextlib.suppress(OSError):
                    proc.stdin.close()
                proc.stdout.close()
        if proc.returncode != (exit_status(signal.SIGTERM) if stopped else 0):
            raise RuntimeError(f"{argv[0]} exited with status {proc.returncode}: {stderr_text()}")


def spawn_pty_device(
    factory: str,
    *factory_args: str,
    rate: float | None = None,
    rx_rate: float | None = None,
    symlink: str | os.PathLike[str] | None = None,
    python: str = sys.executable,
    timeout: float = 10.0,
    cwd: str | os.PathLike[str] | None = None,
) -> contextlib.AbstractContextManager[DeviceProcess]:
    """``python -m sim_backends.links.pty_server factory ARGS...`` in a child; yields its ``DeviceProcess``.

    ``factory`` is ``"package.module:callable"``, importable in the child
    (from ``cwd``, or the installed packages).  See ``spawn_device_process``
    for how the child is stopped.
    """
    argv = [python, "-m", "sim_backends.links.pty_server", factory, *factory_args, "--stdin-eof-stops"]
    if rate is not None:
        argv += ["--rate", repr(float(rate))]
    if rx_rate is not None:
        argv += ["--rx-rate", repr(float(rx_rate))]
    if symlink is not None:
        argv += ["--symlink", os.fspath(symlink)]
    return spawn_device_process(argv, timeout=timeout, cwd=cwd)


def main(argv: Sequence[str] | None = None) -> int:
    """The command line described in the module docstring; returns the exit status."""

    def add_options(parser: argparse.ArgumentParser) -> None:
        add_rate_options(parser)
        parser.add_argument("--symlink", help="keep a stable symlink to the pty here (printed instead)")

    def serve(factory: DeviceFactory, ns: argparse.Namespace, tx_rate: float | None) -> int | None:
        return serve_pty(
            factory, rate=tx_rate, rx_rate=ns.rx_rate, symlink=ns.symlink, stdin_eof_stops=ns.stdin_eof_stops
        )

    return run_cli(
        argv,
        prog="python -m sim_backends.links.pty_server",
        description="Serve a simulated device on a pty.",
        add_options=add_options,
        serve=serve,
    )


if __name__ == "__main__":
    sys.exit(main())
