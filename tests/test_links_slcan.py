"""The simulated slcan adapter: its command set, then python-can's own slcan driver on a real pty.

The first tests drive ``SlcanAdapter`` as bytes in, bytes out (exact
answers, overrun, timestamps, garbage).  The others open the adapter as a
host does, ``can.Bus(interface="slcan", channel=PTY)``, with the adapter in
a thread of this process (where its state can be inspected) or in a child
process (``spawn_slcan_pty``) with an ``EchoNode`` on its internal bus.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.errors import ConfigurationError
from sim_backends.links import LinkSchedule
from sim_backends.links.pty_server import DeviceProcess
from sim_backends.links.slcan import (
    FLAG_DATA_OVERRUN,
    FLAG_RX_QUEUE_FULL,
    MALFORMED_LINES,
    EchoNode,
    SlcanAdapter,
    SlcanPtyServer,
    virtual_can,
)
from sim_backends.links.slcan_pty import spawn_slcan_pty

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="pty behaviour checked on Linux")

ROOT = Path(__file__).resolve().parent.parent
ECHO = "sim_backends.links.slcan:EchoNode"
# What the adapter answers to python-can's open sequence C, S8, "", O, O.
OPEN_ANSWERS = b"\a\r\r\r\a"
# python-can sends the empty line (no CAN FD data bitrate) from 4.6 on; 4.5 opens with C, S8, O, O.
HOST_OPEN_ANSWERS = OPEN_ANSWERS if tuple(map(int, can.__version__.split(".")[:2])) >= (4, 6) else b"\a\r\r\a"


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    """Fail a test that leaves a pty server or a bus reader thread behind."""
    before = set(threading.enumerate())
    yield
    leaked = [t.name for t in set(threading.enumerate()) - before if t.is_alive()]
    assert not leaked, leaked


# -- the adapter as a byte device ---------------------------------------------------


class Adapter:
    """An ``SlcanAdapter`` whose bus is a list; ``ask`` sends commands and returns every answer byte."""

    def __init__(self, **kwargs: object) -> None:
        self.sent: list[can.Message] = []
        self.device = SlcanAdapter(self.sent.append, **kwargs)  # type: ignore[arg-type]

    def ask(self, data: bytes, now: float = 0.0) -> bytes:
        self.device.receive(data, now)
        return self.device.transmit(now, 1 << 16)

    def opened(self) -> Adapter:
        assert self.ask(b"S8\rO\r") == b"\r\r"
        return self


def frame(
    ident: int, data: bytes = b"", *, extended: bool = False, remote: bool = False, dlc: int = 0
) -> can.Message:
    return can.Message(
        arbitration_id=ident,
        is_extended_id=extended,
        is_remote_frame=remote,
        data=data,
        dlc=dlc if remote else len(data),
    )


def test_python_cans_open_sequence_gets_lawicel_answers() -> None:
    a = Adapter()
    assert a.ask(b"C\rS8\r\rO\rO\r") == OPEN_ANSWERS
    assert (a.device.bitrate, a.device.is_open, a.device.listen_only) == (1_000_000, True, False)
    assert a.device.counters.bels == 2
    assert a.ask(b"C\r") == b"\r" and not a.device.is_open


@pytest.mark.parametrize(
    ("commands", "answers"),
    [
        (b"V\rN\r", b"V1013\rNGZL0\r"),
        (b"O\r", b"\a"),  # no bitrate yet
        (b"S0\rS7\rS9\rSx\rS\rS88\r", b"\r\r\a\a\a\a"),  # S9 (83.3k) is not a Lawicel code
        (b"s0014\rO\r", b"\r\r"),  # BTR0/BTR1 of 1 Mbit/s at 8 MHz
        (b"sG014\rs001\r", b"\a\a"),
        (b"S8\rO\rS6\rZ1\rs0014\r", b"\r\r\a\a\a"),  # configuration only while closed
        (b"F\rS8\rO\rF\r", b"\a\r\rF00\r"),  # flags only while open
        (b"t1230\r", b"\a"),  # frames only while open
        (b"S8\rL\rt1230\rC\r", b"\r\r\a\r"),  # listen-only refuses frames
        (b"Z2\rZ0\rZ1\r", b"\a\r\r"),
        (b"\r\r", b"\r\r"),  # empty lines: hosts send CRs to resync
    ],
)
def test_commands_and_answers(commands: bytes, answers: bytes) -> None:
    assert Adapter().ask(commands) == answers


def test_the_bitrate_of_btr_registers() -> None:
    a = Adapter()
    a.ask(b"s031C\r")  # BTR0=0x03, BTR1=0x1C: 125 kbit/s at 8 MHz
    assert a.device.bitrate == 125_000


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        (b"t1230", frame(0x123)),
        (b"t7FF811223344556677FF", frame(0x7FF, bytes.fromhex("11223344556677FF"))),
        (b"T1FFFFFFF2abcd", frame(0x1FFFFFFF, b"\xab\xcd", extended=True)),
        (b"r0013", frame(0x001, remote=True, dlc=3)),
        (b"R000000008", frame(0, extended=True, remote=True, dlc=8)),
    ],
)
def test_frames_from_the_host_go_onto_the_bus(line: bytes, expected: can.Message) -> None:
    a = Adapter().opened()
    answer = b"Z\r" if line[:1] in b"TR" else b"z\r"
    assert a.ask(line + b"\r") == answer
    assert len(a.sent) == 1 and a.sent[0].equals(expected, timestamp_delta=None)
    assert a.device.counters.frames_from_host == 1


@pytest.mark.parametrize(
    "line",
    [
        b"t800" + b"0",  # id out of the 11-bit range
        b"T200000000",  # id out of the 29-bit range
        b"t1239" + b"00" * 9,  # DLC 9
        b"t1232AA",  # fewer data bytes than the DLC
        b"t1231AABB",  # more
        b"t1231A",  # half a data byte
        b"T123456782AAB",  # one and a half
        b"t12310x",  # not hex
        b"t 1231A",
        b"t1_231A",
        b"t12",
        b"r1232AA",  # a remote frame carries no data
        b"d1230",  # CAN FD: not a classic adapter
        b"\xff\xfe",
        b"t123" + b"8" + b"A" * 40,  # longer than any command
    ],
)
def test_bad_frames_get_bel_and_reach_no_bus(line: bytes) -> None:
    a = Adapter().opened()
    assert a.ask(line + b"\r") == b"\a"
    assert a.sent == []


def test_bus_frames_reach_the_host_in_order_as_slcan_lines() -> None:
    a = Adapter().opened()
    for msg in (
        frame(0x7FF, bytes(range(8))),
        frame(0x0A, extended=True),
        frame(0x12, remote=True, dlc=2),
        frame(0x1ABCDEF0, extended=True, remote=True, dlc=0),
    ):
        assert a.device.deliver(msg, 0.0)
    assert a.device.transmit(0.0, 1000) == b"t7FF80001020304050607\rT0000000A0\rr0122\rR1ABCDEF00\r"
    assert a.device.next_event(0.0) is None


def test_malformed_every_n_follows_every_nth_frame_with_the_next_malformed_line() -> None:
    a = Adapter(malformed_every=2).opened()
    for i in range(4):
        assert a.device.deliver(frame(i), 0.0)
    lines = [b"t0000\r", b"t0010\r", MALFORMED_LINES[0], b"t0020\r", b"t0030\r", MALFORMED_LINES[1]]
    assert a.device.transmit(0.0, 1000) == b"".join(lines)
    assert (a.device.counters.frames_to_host, a.device.counters.malformed_to_host) == (4, 2)


def test_a_line_split_by_a_small_budget_arrives_whole() -> None:
    a = Adapter().opened()
    a.device.deliver(frame(0x123, b"\x01"), 0.0)
    out = b""
    while a.device.next_event(0.0) is not None:
        out += a.device.transmit(0.0, 3)
    assert out == b"t123101\r"


def test_frames_while_closed_or_unsupported_are_not_forwarded() -> None:
    a = Adapter()
    assert not a.device.deliver(frame(0x100), 0.0)
    a.opened()
    assert not a.device.deliver(can.Message(arbitration_id=1, is_fd=True, data=bytes(12)), 0.0)
    assert not a.device.deliver(can.Message(is_error_frame=True), 0.0)
    assert a.ask(b"F\r") == b"F80\r"  # bus error seen
    assert a.device.counters.not_forwarded == 3


def test_a_node_answering_inside_send_is_answered_after_the_ack() -> None:
    # A DirectLink's drives answer a SYNC inside the adapter's send: that must neither deadlock
    # on the adapter's lock nor put the answer before the ack of the frame that caused it.
    answers: list[SlcanAdapter] = []

    def answering_bus(msg: can.Message) -> None:
        answers[0].deliver(frame(0x181, b"\x37"), 0.0)

    adapter = SlcanAdapter(answering_bus)
    answers.append(adapter)
    receiving = threading.Thread(target=adapter.receive, args=(b"S8\rO\rt0800\r", 0.0), daemon=True)
    receiving.start()
    receiving.join(5.0)
    assert not receiving.is_alive(), "receive deadlocked: the answer came in under the adapter's lock"
    assert adapter.transmit(0.0, 1000) == b"\r\rz\rt181137\r"
    assert adapter.counters.frames_from_host == 1


def test_a_frame_the_bus_refuses_after_its_ack_flags_a_bus_error() -> None:
    def refusing_bus(msg: can.Message) -> None:
        raise can.CanOperationError("bus off")

    adapter = SlcanAdapter(refusing_bus)
    adapter.receive(b"S8\rO\rt1230\rF\r", 0.0)
    # the F in the same write was answered before the frame went out; the next F sees the error
    assert adapter.transmit(0.0, 1000) == b"\r\rz\rF00\r"
    adapter.receive(b"F\r", 0.0)
    assert adapter.transmit(0.0, 1000) == b"F80\r"
    assert (adapter.counters.not_sent, adapter.counters.frames_from_host) == (1, 0)


def test_timestamps_follow_the_data_in_milliseconds_modulo_60000() -> None:
    a = Adapter()
    assert a.ask(b"Z1\r") == b"\r"
    a.opened()
    a.device.deliver(frame(0x123, b"\xaa"), 61.234)  # 61234 ms -> 1234
    a.device.deliver(frame(0x10, remote=True, dlc=1), 0.0)
    assert a.device.transmit(0.0, 1000) == b"t1231AA04D2\rr01010000\r"


def test_a_full_tx_queue_loses_new_frames_counts_them_and_flags_an_overrun() -> None:
    a = Adapter(tx_queue_frames=4).opened()
    queued = [a.device.deliver(frame(i), 0.0) for i in range(10)]
    assert queued == [True] * 4 + [False] * 6
    assert a.device.counters.overruns == 6
    assert a.device.transmit(0.0, 1000) == b"t0000\rt0010\rt0020\rt0030\r"
    assert a.ask(b"F\r") == f"F{FLAG_RX_QUEUE_FULL | FLAG_DATA_OVERRUN:02X}\r".encode()
    assert a.ask(b"F\r") == b"F00\r"  # reading clears the flags


@pytest.mark.parametrize(
    "kwargs",
    [
        {"tx_queue_frames": 0},
        {"version": "10.3"},
        {"version": "10131"},
        {"serial_number": "GZ-1"},
        {"malformed_every": -1},
    ],
)
def test_bad_adapter_settings_are_refused(kwargs: dict[str, object]) -> None:
    with pytest.raises(ConfigurationError):
        SlcanAdapter(lambda msg: None, **kwargs)  # type: ignore[arg-type]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=40), max_size=8))
def test_any_bytes_get_exactly_one_answer_per_cr_and_never_raise(chunks: list[bytes]) -> None:
    a = Adapter()
    out = b"".join(a.ask(chunk) for chunk in chunks)
    # Every answer ends in CR or is a BEL, and no answer contains another.
    assert out.count(b"\r") + out.count(b"\a") == b"".join(chunks).count(b"\r")


# Lines that look like frame commands: a frame letter, then mostly hex digits, some not.
FRAME_LIKE = st.builds(
    lambda command, body: (command + body + "\r").encode("latin-1"),
    st.sampled_from("tTrR"),
    st.text(alphabet="0123456789ABCDEFabcdef8xZ \x00\xff", max_size=26),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(FRAME_LIKE, min_size=1, max_size=8))
def test_an_open_channel_answers_any_frame_like_garbage_and_goes_on(lines: list[bytes]) -> None:
    a = Adapter().opened()
    out = a.ask(b"".join(lines))
    assert out.count(b"\r") + out.count(b"\a") == b"".join(lines).count(b"\r")
    assert a.ask(b"V\r") == b"V1013\r"


# -- python-can's slcan driver on the pty ------------------------------------------------


@contextlib.contextmanager
def slcan_host(path: str) -> Iterator[can.BusABC]:
    """python-can's slcan bus on ``path``, shut down on exit even if the adapter is gone."""
    bus = can.Bus(interface="slcan", channel=path, bitrate=1_000_000, sleep_after_open=0)
    try:
        yield bus
    finally:
        # With the adapter gone, shutdown's "C" raises before it closes the port.
        with contextlib.suppress(can.CanOperationError):
            bus.shutdown()
        bus.serialPortOrig.close()


def read_exact(port: serial.Serial, n: int, timeout: float = 5.0) -> bytes:
    """``n`` raw bytes from the host's serial port, or what came within ``timeout`` s."""
    got = b""
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        got += port.read(n - len(got))
    return got


def round_trip(bus: can.BusABC, msg: can.Message, timeout: float = 5.0) -> can.Message | None:
    bus.send(msg)
    return bus.recv(timeout)


def assert_echo(reply: can.Message | None, sent: can.Message) -> None:
    """``reply`` is the EchoNode's answer to ``sent``: id + 1, the rest kept."""
    assert reply is not None, "no answer"
    assert reply.arbitration_id == sent.arbitration_id + 1
    assert reply.is_extended_id == sent.is_extended_id
    assert reply.is_remote_frame == sent.is_remote_frame
    assert reply.dlc == sent.dlc
    assert bytes(reply.data) == (b"" if sent.is_remote_frame else bytes(sent.data))


def test_in_a_thread_host_frames_appear_on_the_internal_bus_and_back() -> None:
    with virtual_can(EchoNode) as port, SlcanPtyServer(port) as server:
        observer = can.Bus(interface="virtual", channel=port.channel_id)
        try:
            with slcan_host(server.path) as host:
                assert read_exact(host.serialPortOrig, len(HOST_OPEN_ANSWERS)) == HOST_OPEN_ANSWERS
                assert host.get_version(5.0) == (10, 13)
                assert host.get_serial_number(5.0) == "GZL0"
                sent = frame(0x321, b"\x01\x02\x03")
                assert_echo(round_trip(host, sent), sent)
                seen = observer.recv(5.0)
                assert seen is not None
                assert seen.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)
                adapter = server.adapter
                assert adapter is not None and adapter.bitrate == 1_000_000 and adapter.is_open
                # Another node's frame reaches the host as well.
                observer.send(frame(0x1234, b"\xff", extended=True))
                got = host.recv(5.0)
                assert got is not None and (got.arbitration_id, got.is_extended_id) == (0x1234, True)
            assert server.wait_for(lambda s: s.device is None, 5.0)
            assert server.counters.frames_from_host == 1
            assert server.counters.bels == 2  # python-can's open sequence, nothing else
        finally:
            observer.shutdown()


def test_in_a_thread_close_and_reopen_start_a_fresh_session() -> None:
    with virtual_can(EchoNode) as port, SlcanPtyServer(port) as server:
        for i in range(2):
            with slcan_host(server.path) as host:
                sent = frame(0x100 + i, b"\x00")
                assert_echo(round_trip(host, sent), sent)
            # python-can's shutdown sent C; the next open gets a new adapter.
            assert server.wait_for(lambda s: s.device is None, 5.0)
        assert server.sessions == 2


def test_in_a_thread_unplug_breaks_the_open_host_and_replug_serves_again(tmp_path: Path) -> None:
    link = LinkSchedule()
    stable = tmp_path / "ttyACM-can"
    with virtual_can(EchoNode) as port, SlcanPtyServer(port, link=link, symlink=stable) as server:
        with slcan_host(str(stable)) as host:
            sent = frame(0x10, b"\x10")
            assert_echo(round_trip(host, sent), sent)
            link.unplug(time.monotonic())
            assert server.wait_for(lambda s: not s.is_open, 5.0)
            with pytest.raises(can.CanOperationError):
                host.recv(1.0)
        link.replug(time.monotonic())
        assert server.wait_for(lambda s: s.is_open, 5.0)
        with slcan_host(str(stable)) as host:
            assert_echo(round_trip(host, sent), sent)


@pytest.fixture(scope="module")
def echo_process() -> Iterator[DeviceProcess]:
    """One adapter process, an EchoNode on its bus, shared by the tests that only talk to it."""
    with spawn_slcan_pty(ECHO, cwd=ROOT) as proc:
        yield proc


@pytest.fixture
def host(echo_process: DeviceProcess) -> Iterator[can.BusABC]:
    with slcan_host(echo_process.path) as bus:
        yield bus


@pytest.mark.parametrize(
    "sent",
    [
        frame(0x123, b"\xde\xad"),
        frame(0x0, b""),  # DLC 0
        frame(0x7FE, bytes(range(1, 9))),  # DLC 8
        frame(0x1234567, b"\x11\x22\x33", extended=True),
        frame(0x1FFFFFFE, bytes(8), extended=True),
        frame(0x345, remote=True, dlc=4),
        frame(0x10000, extended=True, remote=True, dlc=0),
    ],
    ids=["std", "dlc0", "dlc8", "ext", "ext-dlc8", "remote", "ext-remote"],
)
def test_a_frame_makes_the_round_trip_through_the_child(host: can.BusABC, sent: can.Message) -> None:
    assert_echo(round_trip(host, sent), sent)


def test_a_burst_arrives_complete_and_in_order(host: can.BusABC) -> None:
    n = 500  # ~12 kB of answers: within what the pty holds for a host that reads only afterwards
    for i in range(n):
        host.send(frame(i * 2, i.to_bytes(2, "big")))
    got = []
    while len(got) < n and (msg := host.recv(5.0)) is not None:
        got.append((msg.arbitration_id, bytes(msg.data)))
    assert got == [(i * 2 + 1, i.to_bytes(2, "big")) for i in range(n)]


def test_garbage_gets_bel_and_the_link_keeps_working(host: can.BusABC) -> None:
    sent = frame(0x42, b"\x42")
    assert_echo(round_trip(host, sent), sent)  # reads past every answer so far
    port = host.serialPortOrig
    lines = [b"hello", bytes(range(14, 256)), b"t12", b"T" + b"G" * 300, b"\x00", b"S8", b"t1239" + b"00" * 9]
    port.write(b"".join(line + b"\r" for line in lines))
    assert read_exact(port, len(lines)) == b"\a" * len(lines)
    assert_echo(round_trip(host, sent), sent)


def test_the_adapter_process_is_gone_after_stop() -> None:
    with spawn_slcan_pty(ECHO, cwd=ROOT) as proc:
        with slcan_host(proc.path) as host:
            sent = frame(0x1, b"\x01")
            assert_echo(round_trip(host, sent), sent)
        pid, path = proc.pid, proc.path
    assert proc.returncode == 143  # stopped by SIGTERM: 128 + 15, as every command reports it
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    assert not os.path.exists(path)


def test_an_on_bus_that_cannot_be_loaded_is_reported() -> None:
    with (
        pytest.raises(RuntimeError, match="cannot load on_bus"),
        spawn_slcan_pty("no_such_module:nodes", cwd=ROOT),
    ):
        pytest.fail("the child printed a path")


def test_killing_the_adapter_under_an_open_host_makes_recv_and_send_raise() -> None:
    """Pulling the plug: python-can raises ``CanOperationError`` (EIO underneath), never returns None.

    Even a recv with bytes unread fails (the hung-up pty refuses the
    ``in_waiting`` ioctl), and ``shutdown`` raises too, leaving the serial
    port open: a host must close ``serialPortOrig`` itself (``slcan_host``).
    """
    with (
        pytest.raises(RuntimeError, match="status -9"),  # the helper reports the killed child
        spawn_slcan_pty(ECHO, cwd=ROOT) as proc,
        slcan_host(proc.path) as host,
    ):
        sent = frame(0x7, b"\x07")
        assert_echo(round_trip(host, sent), sent)
        host.send(sent)
        # The answer is in the host's buffer, unread, when the plug is pulled.
        unread = len(b"z\r" + b"t008107\r")
        deadline = time.monotonic() + 5.0
        while host.serialPortOrig.in_waiting < unread and time.monotonic() < deadline:
            time.sleep(0.001)
        assert host.serialPortOrig.in_waiting == unread
        os.kill(proc.pid, signal.SIGKILL)
        proc.process.wait(5.0)
        with pytest.raises(can.CanOperationError, match="read"):
            host.recv(1.0)
        with pytest.raises(can.CanOperationError, match="write"):
            host.send(sent)
        with pytest.raises(can.CanOperationError):
            host.shutdown()
        assert host.serialPortOrig.is_open
