"""The TCP transport, with pyserial's socket:// on the host side: real sockets on 127.0.0.1."""

from __future__ import annotations

import os
import socket
import sys
import threading
import time
from collections.abc import Iterator

import pytest
import serial

from drivers.cpv_link import SerialLink, open_link
from sim_backends.links import EchoDevice, LinkSchedule
from sim_backends.links.pty_server import spawn_device_process
from sim_backends.links.tcp_server import TcpServer
from tests.fakes import AfterTheHostSpeaks

ALL_BYTES = bytes(range(256))


@pytest.fixture(autouse=True)
def no_leaked_server_threads() -> Iterator[None]:
    """Fail a test that leaves a TCP server thread behind."""
    yield
    leaked = [t.name for t in threading.enumerate() if t.name == "tcp-server"]
    assert not leaked, leaked


def open_host(url: str, timeout: float = 10.0) -> serial.Serial:
    """A host port on ``url``; a read returns as soon as its bytes are in, or after ``timeout`` s
    (generous: a loaded machine may starve the server for seconds)."""
    return serial.serial_for_url(url, timeout=timeout)


def test_port_zero_picks_a_port_and_reports_the_url() -> None:
    with TcpServer(EchoDevice) as server:
        assert server.port > 0
        assert server.url == f"socket://127.0.0.1:{server.port}"


def test_echo_round_trip_both_ways() -> None:
    with TcpServer(EchoDevice) as server, open_host(server.url) as host:
        host.write(ALL_BYTES * 8)
        assert host.read(2048) == ALL_BYTES * 8


def test_a_socket_link_read_takes_every_byte_that_has_arrived() -> None:
    # The device hands the server all of it at once, and the server sends it in one write of
    # well under a segment, so it arrives all at once: one read takes it (it once took one byte
    # per read, pyserial's socket:// in_waiting being 0 or 1, not a count).
    payload = bytes(range(1, 256)) * 4
    with TcpServer(lambda: AfterTheHostSpeaks([(0.0, payload)])) as server:
        link = open_link(f"serial://{server.url}")
        try:
            link.write(b"?")
            reads = []
            deadline = time.monotonic() + 10.0
            while sum(map(len, reads)) < len(payload) and time.monotonic() < deadline:
                if chunk := link.read(4096, 0.5):
                    reads.append(chunk)
        finally:
            link.close()
    assert b"".join(reads) == payload
    assert len(reads) == 1, [len(r) for r in reads]


def test_a_socket_link_sends_each_write_at_once() -> None:
    # TCP_NODELAY: Nagle's algorithm would hold a small write back for the board's delayed ACK
    # (~40 ms) whenever the write before it drew no answer.
    with TcpServer(EchoDevice) as server:
        link = open_link(f"serial://{server.url}")
        try:
            assert isinstance(link, SerialLink)
            with socket.socket(fileno=os.dup(link._port.fileno())) as sock:
                assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
            link.write(b"still a link")
            assert read_exactly(link, 12) == b"still a link"
        finally:
            link.close()


def read_exactly(link: SerialLink, n: int, timeout: float = 10.0) -> bytes:
    """``n`` bytes from ``link``, or fewer if they do not come within ``timeout`` s."""
    data = bytearray()
    deadline = time.monotonic() + timeout
    while len(data) < n and time.monotonic() < deadline:
        data += link.read(n - len(data), 0.5)
    return bytes(data)


def test_bandwidth_limit_is_honoured() -> None:
    n, rate = 20_000, 200_000.0
    with TcpServer(lambda: AfterTheHostSpeaks([(0.0, b"\xaa" * n)]), rate=rate) as server:
        start = time.monotonic()  # before connecting: the session's bucket starts after the accept
        with open_host(server.url) as host:
            host.write(b"?")
            data = host.read(n)
            elapsed = time.monotonic() - start
    assert data == b"\xaa" * n
    assert elapsed >= n / rate


def test_host_to_device_rate_is_honoured_too() -> None:
    n, rate = 10_000, 200_000.0
    with TcpServer(EchoDevice, rx_rate=rate) as server:
        start = time.monotonic()  # before connecting: the receive bucket starts after the accept
        with open_host(server.url) as host:
            host.write(b"\x01" * n)
            assert host.read(n) == b"\x01" * n
            assert time.monotonic() - start >= n / rate


def test_disconnect_resets_the_session_and_the_server_waits_for_the_next() -> None:
    with TcpServer(EchoDevice) as server:
        with open_host(server.url) as host:
            host.write(b"first")
            assert host.read(5) == b"first"
        assert server.wait_for(lambda s: s.device is None, 2.0)
        with open_host(server.url) as host:
            host.write(b"second")
            assert host.read(6) == b"second"
            device = server.device
            assert isinstance(device, EchoDevice)
            assert device.received == b"second"  # a fresh device: nothing of the first session
        assert server.sessions == 2


def test_a_second_client_is_turned_away_while_one_is_served() -> None:
    with TcpServer(EchoDevice) as server, open_host(server.url) as host:
        assert server.wait_for(lambda s: s.device is not None, 2.0)
        with socket.create_connection(("127.0.0.1", server.port), timeout=2.0) as intruder:
            assert intruder.recv(1) == b""  # closed at once
        assert server.wait_for(lambda s: s.rejected == 1, 2.0)
        host.write(b"still mine")
        assert host.read(10) == b"still mine"


def test_unplug_disconnects_refuses_and_replug_listens_on_the_same_port() -> None:
    link = LinkSchedule()
    with TcpServer(EchoDevice, link=link) as server:
        port = server.port
        host = open_host(server.url, timeout=1.0)
        host.write(b"up")
        assert host.read(2) == b"up"
        link.unplug(time.monotonic())
        assert server.wait_for(lambda s: not s.is_listening, 2.0)
        with pytest.raises(serial.SerialException):
            host.read(1)
        host.close()
        with pytest.raises(serial.SerialException):
            open_host(server.url)  # connection refused while unplugged
        link.replug(time.monotonic())
        assert server.wait_for(lambda s: s.is_listening, 2.0)
        assert server.port == port
        with open_host(server.url) as host:
            host.write(b"back")
            assert host.read(4) == b"back"


def test_scheduled_outage_ends_by_itself() -> None:
    now = time.monotonic()
    link = LinkSchedule([(now, now + 0.05)])
    with TcpServer(EchoDevice, link=link) as server:
        assert server.wait_for(lambda s: s.is_listening and link.link_up(time.monotonic()), 2.0)
        with open_host(server.url) as host:
            host.write(b"ok")
            assert host.read(2) == b"ok"


def test_the_tcp_command_line_in_a_child_process() -> None:
    argv = [sys.executable, "-m", "sim_backends.links.tcp_server", "sim_backends.links.device:EchoDevice"]
    with spawn_device_process([*argv, "--stdin-eof-stops"]) as child:
        assert child.path.startswith("socket://127.0.0.1:")
        with open_host(child.path) as host:
            host.write(b"tcp")
            assert host.read(3) == b"tcp"
    assert child.returncode == 143  # stopped by SIGTERM: 128 + 15, as every command reports it
