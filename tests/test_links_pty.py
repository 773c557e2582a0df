"""The pty transport, with pyserial on the host side: real ptys, a real child process."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from sim_backends.links import EchoDevice, FaultyDevice, LinkSchedule
from sim_backends.links.pty_server import PtyServer, spawn_pty_device
from tests.fakes import AfterTheHostSpeaks

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="pty behaviour checked on Linux")

# Every byte value, including the ones a cooked tty would eat or rewrite
# (CR, LF, ^C, ^D, ^S/^Q flow control, DEL).
ALL_BYTES = bytes(range(256))


@pytest.fixture(autouse=True)
def no_leaked_server_threads() -> Iterator[None]:
    """Fail a test that leaves a pty server thread behind."""
    yield
    leaked = [t.name for t in threading.enumerate() if t.name == "pty-server"]
    assert not leaked, leaked


def open_host(path: str, timeout: float = 2.0) -> serial.Serial:
    return serial.serial_for_url(path, baudrate=115200, timeout=timeout)


def test_echo_round_trip_keeps_every_byte() -> None:
    with PtyServer(EchoDevice) as server:
        with open_host(server.path) as host:
            host.write(ALL_BYTES * 4)
            assert host.read(1024) == ALL_BYTES * 4
        assert server.sessions == 1


def test_the_slave_is_raw_for_a_plain_open() -> None:
    """A host that is not pyserial (no termios set-up of its own) still gets a transparent line."""
    with PtyServer(EchoDevice) as server:
        fd = os.open(server.path, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"a\rb\nc\x03\x04\x00")
            got = b""
            deadline = time.monotonic() + 2.0
            while len(got) < 8 and time.monotonic() < deadline:
                got += os.read(fd, 64)
            assert got == b"a\rb\nc\x03\x04\x00"
        finally:
            os.close(fd)


def test_bandwidth_limit_is_honoured() -> None:
    n, rate = 20_000, 200_000.0  # 0.1 s on the wire
    with PtyServer(lambda: AfterTheHostSpeaks([(0.0, b"\x55" * n)]), rate=rate) as server:
        start = time.monotonic()  # before the open: the session (and its bucket) start after it
        with open_host(server.path) as host:
            host.write(b"?")
            data = host.read(n)
        elapsed = time.monotonic() - start
    assert data == b"\x55" * n
    assert elapsed >= n / rate


def test_host_close_and_reopen_starts_a_new_session() -> None:
    with PtyServer(EchoDevice) as server:
        for i in range(3):
            with open_host(server.path) as host:
                host.write(b"ping%d" % i)
                assert host.read(5) == b"ping%d" % i
            # The server notices the close (hang-up) before the next open.
            assert server.wait_for(lambda s: s.device is None, 2.0)
        assert server.sessions == 3


def test_unplug_breaks_the_open_port_and_replug_comes_back_at_the_symlink(tmp_path: Path) -> None:
    link = LinkSchedule()
    stable = tmp_path / "ttyCPV0"
    with PtyServer(EchoDevice, link=link, symlink=stable) as server:
        assert server.path == str(stable)
        host = open_host(str(stable), timeout=1.0)
        host.write(b"before")
        assert host.read(6) == b"before"
        link.unplug(time.monotonic())
        assert server.wait_for(lambda s: not s.is_open, 2.0)
        assert not stable.exists()
        with pytest.raises(serial.SerialException):
            host.read(1)
        host.close()
        link.replug(time.monotonic())
        assert server.wait_for(lambda s: s.is_open, 2.0)
        with open_host(str(stable)) as host:
            host.write(b"after")
            assert host.read(5) == b"after"


def test_faults_apply_on_the_pty() -> None:
    with (
        PtyServer(lambda: FaultyDevice(EchoDevice(), seed=1, corrupt=1.0)) as server,
        open_host(server.path) as host,
    ):
        host.write(b"\x00" * 64)
        got = host.read(64)
    assert len(got) == 64 and all(bin(b).count("1") == 1 for b in got)  # every byte one bit off


def test_subprocess_server_prints_its_path_serves_and_stops_cleanly() -> None:
    with spawn_pty_device("sim_backends.links.device:EchoDevice") as child:
        assert child.path.startswith("/dev/")
        assert child.returncode is None
        with open_host(child.path) as host:
            host.write(ALL_BYTES)
            assert host.read(256) == ALL_BYTES
        with open_host(child.path) as host:  # and again, after a host reconnect
            host.write(b"again")
            assert host.read(5) == b"again"
    assert child.returncode == 143  # stopped by SIGTERM: 128 + 15, as every command reports it
    with pytest.raises(ProcessLookupError):
        os.kill(child.pid, 0)  # reaped, not a zombie


def test_subprocess_stops_when_its_parent_goes_away() -> None:
    """With --stdin-eof-stops the child exits by itself once stdin closes (as when the parent dies)."""
    argv = [sys.executable, "-m", "sim_backends.links.pty_server", "sim_backends.links.device:EchoDevice"]
    proc = subprocess.Popen([*argv, "--stdin-eof-stops"], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    assert proc.stdin is not None and proc.stdout is not None
    try:
        assert proc.stdout.readline().startswith(b"/dev/")
        proc.stdin.close()
        assert proc.wait(timeout=5.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()


def test_subprocess_that_cannot_start_reports_why() -> None:
    with (
        pytest.raises(RuntimeError, match="cannot load the factory"),
        spawn_pty_device("sim_backends.links.device:NoSuchDevice"),
    ):
        pass  # pragma: no cover
