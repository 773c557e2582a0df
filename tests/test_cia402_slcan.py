"""drivers.cia402.slcan: the line parser by itself; ``BufferedSlcanBus`` on a bare pty pair whose far
side this test writes (garbage between frames); and against the simulated slcan adapter on a real
pty (an EchoNode answers every frame at id + 1)."""

from __future__ import annotations

import contextlib
import os
import random
import termios
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.cia402.address import open_bus, parse_can_address
from drivers.cia402.slcan import (
    MAX_LINE_BYTES,
    MAX_SKIPS_PAST_DEADLINE,
    BufferedSlcanBus,
    SlcanLineError,
    format_slcan_frame,
    parse_slcan_line,
)
from drivers.errors import BackendUnavailableError
from drivers.registry import parse_address
from sim_backends.links.slcan import MALFORMED_LINES
from sim_backends.links.slcan_pty import spawn_slcan_pty

ROOT = Path(__file__).resolve().parents[1]


def _fields(msg: can.Message) -> tuple[object, ...]:
    return (
        msg.arbitration_id,
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_fd,
        msg.bitrate_switch,
        msg.dlc,
        bytes(msg.data),
    )


# -- the line parser -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "fields"),
    [
        (b"t1812AABB\r", (0x181, False, False, False, False, 2, b"\xaa\xbb")),
        (b"t0800\r", (0x080, False, False, False, False, 0, b"")),
        (b"t7FF80001020304050607\r", (0x7FF, False, False, False, False, 8, bytes(range(8)))),
        (b"T1FFFFFFF1ab\r", (0x1FFFFFFF, True, False, False, False, 1, b"\xab")),
        (b"x000001230\r", (0x123, True, False, False, False, 0, b"")),
        (b"r7014\r", (0x701, False, True, False, False, 4, b"")),
        (b"R000000018\r", (0x1, True, True, False, False, 8, b"")),
        (b"t181111EA5F\r", (0x181, False, False, False, False, 1, b"\x11")),  # a timestamp after the data
        (b"d1239" + b"00" * 12 + b"\r", (0x123, False, False, True, False, 12, bytes(12))),
        (b"B00000001F" + b"11" * 64 + b"\r", (0x1, True, False, True, True, 64, b"\x11" * 64)),
    ],
)
def test_a_frame_line_gives_its_message(line: bytes, fields: tuple[object, ...]) -> None:
    msg = parse_slcan_line(line, timestamp=12.5)
    assert msg is not None and _fields(msg) == fields and msg.timestamp == 12.5


@pytest.mark.parametrize("line", [b"\r", b"\a", b"z\r", b"Z\r", b"V1013\r", b"NGZL0\r", b"F00\r"])
def test_an_answer_line_gives_none(line: bytes) -> None:
    assert parse_slcan_line(line) is None


@pytest.mark.parametrize(
    "line",
    [
        *MALFORMED_LINES,
        b"t1231AA",  # no terminator
        b"t1231AA\rt1231AA\r",  # two lines
        b"t1231A\r",  # half a data byte
        b"t1231AABBC\r",  # neither nothing nor a timestamp after the data
        b"t8001AA\r",  # 12-bit id
        b"T200000000\r",  # 30-bit id
        b"r1239\r",  # remote DLC 9
        b"r1231AA\r",  # a remote frame with data
        b"t 1231A\r",
        b"t0x12\r",
        b"t\r",
        b"q\r",
        b"z1\r",
        b"V10\r",
        b"x\a",
        b"\r\r",
        b"\xe2\x80\x8b\r",
        b"t1231" + "\u0661\u0662".encode() + b"\r",  # Arabic-Indic digits: int() would take them
        b"t7FF8" + b"0" * (MAX_LINE_BYTES + 10) + b"\r",
    ],
)
def test_a_malformed_line_raises_slcan_line_error(line: bytes) -> None:
    with pytest.raises(SlcanLineError):
        parse_slcan_line(line)


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=MAX_LINE_BYTES + 8))
def test_any_bytes_give_a_frame_an_answer_or_slcan_line_error(line: bytes) -> None:
    try:
        msg = parse_slcan_line(line)
    except SlcanLineError:
        return
    assert (msg is None) == (line[:1] not in b"tTxrRdDbB")  # a frame letter makes a frame, or an error


CLASSIC_FRAMES = st.builds(
    lambda extended, remote, ident, data, dlc: can.Message(
        arbitration_id=ident & (0x1FFFFFFF if extended else 0x7FF),
        is_extended_id=extended,
        is_remote_frame=remote,
        dlc=dlc if remote else len(data),
        data=None if remote else data,
    ),
    st.booleans(),
    st.booleans(),
    st.integers(0, 0x1FFFFFFF),
    st.binary(max_size=8),
    st.integers(0, 8),
)


@given(CLASSIC_FRAMES)
def test_a_formatted_frame_parses_back_to_itself(msg: can.Message) -> None:
    back = parse_slcan_line(format_slcan_frame(msg))
    assert back is not None and _fields(back) == _fields(msg)


# -- on a bare pty pair: the far side is this test -------------------------------------------------


@pytest.fixture
def pty_bus() -> Iterator[tuple[BufferedSlcanBus, int]]:
    """A ``BufferedSlcanBus`` on a pty, and the pty's master: what the test writes there, the bus reads."""
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    bus = BufferedSlcanBus(channel=os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0)
    os.close(slave)
    try:
        yield bus, master
    finally:
        bus.shutdown()
        os.close(master)


@contextlib.contextmanager
def far_side_writes(master: int, data: bytes) -> Iterator[None]:
    """Write ``data`` to the pty's master from a thread (the pty holds only a few kB unread)."""

    def write_all() -> None:
        rest = memoryview(data)
        while rest:
            rest = rest[os.write(master, rest) :]

    writer = threading.Thread(target=write_all, daemon=True)
    writer.start()
    yield
    writer.join(10.0)
    assert not writer.is_alive(), "the bus stopped reading"


def _random_garbage(rng: random.Random) -> bytes:
    """Random bytes without a CR or BEL: exactly one malformed line once a CR ends it."""
    return bytes(b for b in rng.randbytes(rng.randrange(1, 60)) if b not in b"\r\a") or b"?"


def test_garbage_between_frames_is_dropped_counted_and_every_frame_arrives(
    pty_bus: tuple[BufferedSlcanBus, int],
) -> None:
    bus, master = pty_bus
    rng = random.Random(7)
    garbage = [
        *MALFORMED_LINES,
        b"t" + b"F" * 100_000 + b"\r",  # a huge line: one malformed line, in bounded memory
        *(_random_garbage(rng) + b"\r" for _ in range(30)),
    ]
    frames = [
        can.Message(arbitration_id=0x181, data=i.to_bytes(2, "little"), is_extended_id=False)
        for i in range(60)
    ]
    stream = b"".join(
        format_slcan_frame(msg) + (garbage[i] if i < len(garbage) else b"z\r") for i, msg in enumerate(frames)
    )
    assert len(garbage) < len(frames)
    with far_side_writes(master, stream):
        got = [bus.recv(5.0) for _ in frames]
    assert [m is not None and int.from_bytes(m.data, "little") for m in got] == list(range(len(frames)))
    assert bus.recv(0.0) is None
    assert bus.malformed_lines == len(garbage)
    assert bus.last_malformed  # says what was wrong with the last one


def test_a_flood_of_garbage_cannot_hold_recv_0_and_the_frame_after_it_arrives(
    pty_bus: tuple[BufferedSlcanBus, int],
) -> None:
    bus, master = pty_bus
    frame = can.Message(arbitration_id=0x2A, data=b"\x2a", is_extended_id=False)
    flood = MAX_SKIPS_PAST_DEADLINE + 40
    stream = b"t12Z1AA\r" * flood + format_slcan_frame(frame)
    assert len(stream) < 4095  # what a pty's reading end holds
    os.write(master, stream)
    deadline = time.monotonic() + 10.0
    while bus.serialPortOrig.in_waiting < len(stream) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert bus.recv(0.0) is None  # a bounded number of lines skipped, then it returns
    while (msg := bus.recv(0.0)) is None and time.monotonic() < deadline:
        pass
    assert msg is not None and msg.arbitration_id == 0x2A
    assert bus.malformed_lines == flood


def test_a_port_without_serial_port_orig_is_one_backend_unavailable_line(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A python-can whose slcanBus keeps its port elsewhere: refused at construction, naming versions.
    def opens_nothing(self: can.BusABC, channel: str, **kwargs: object) -> None:
        can.BusABC.__init__(self, channel)

    monkeypatch.setattr(can.interfaces.slcan.slcanBus, "__init__", opens_nothing)
    with pytest.raises(
        BackendUnavailableError, match=rf"python-can {can.__version__}: .* needs python-can >=4.5"
    ) as info:
        BufferedSlcanBus(channel="/dev/null")
    assert "\n" not in str(info.value)


# -- against the simulated adapter -----------------------------------------------------------------


@pytest.fixture(scope="module")
def adapter_path() -> Iterator[str]:
    with spawn_slcan_pty("sim_backends.links.slcan:EchoNode", cwd=ROOT) as proc:
        yield proc.path


@pytest.fixture
def bus(adapter_path: str) -> Iterator[can.BusABC]:
    address = parse_can_address(parse_address(f"can://slcan/{adapter_path}?sleep_after_open=0"))
    opened = open_bus(address)
    try:
        yield opened
    finally:
        opened.shutdown()


def test_an_slcan_address_opens_the_buffered_bus(bus: can.BusABC) -> None:
    assert isinstance(bus, BufferedSlcanBus)


@pytest.mark.parametrize(
    "sent",
    [
        can.Message(arbitration_id=0x181, data=b"\x37\x06\x10\x27\x00\x00", is_extended_id=False),
        can.Message(arbitration_id=0x80, data=b"", is_extended_id=False),  # a SYNC: DLC 0
        can.Message(arbitration_id=0x1ABCDEF, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
    ],
    ids=["tpdo", "sync", "extended-8-bytes", "remote"],
)
def test_each_kind_of_frame_goes_out_and_its_echo_comes_back(bus: can.BusABC, sent: can.Message) -> None:
    bus.send(sent)
    reply = bus.recv(5.0)
    assert reply is not None
    assert (reply.arbitration_id, reply.is_extended_id, reply.is_remote_frame, reply.dlc) == (
        sent.arbitration_id + 1,
        sent.is_extended_id,
        sent.is_remote_frame,
        sent.dlc,
    )
    assert bytes(reply.data) == (b"" if sent.is_remote_frame else bytes(sent.data))


def test_a_burst_read_in_bulk_arrives_whole_and_in_order(bus: can.BusABC) -> None:
    # Many frames land in the pty before the host reads: one read takes several of them at once.
    for i in range(300):
        bus.send(can.Message(arbitration_id=0x200, data=i.to_bytes(4, "little"), is_extended_id=False))
    got = [bus.recv(5.0) for _ in range(300)]
    assert all(m is not None for m in got)
    assert [int.from_bytes(m.data, "little") for m in got if m is not None] == list(range(300))


def test_an_error_answer_among_frames_is_skipped(bus: can.BusABC, adapter_path: str) -> None:
    # Garbage written straight to the port gets BEL from the adapter; the bus reads on past it.
    bus.serialPortOrig.write(b"garbage\r")  # type: ignore[attr-defined]
    sent = can.Message(arbitration_id=0x300, data=b"\x01", is_extended_id=False)
    bus.send(sent)
    reply = bus.recv(5.0)
    assert reply is not None and reply.arbitration_id == 0x301
    assert os.path.exists(adapter_path)


def test_one_drain_with_recv_0_takes_every_waiting_frame(bus: can.BusABC) -> None:
    # Each sent frame is acknowledged ("z") before its echo comes back; recv(0) must read past
    # the acknowledgements, or a loop draining the bus once a cycle would fall behind.
    for i in range(10):
        bus.send(can.Message(arbitration_id=0x400, data=bytes([i]), is_extended_id=False))
    # Wait (polling, with a deadline) until the ten acknowledgements "z\r" and the ten echoes
    # "t4001NN\r" are all in the pty, so the drain below sees every frame waiting at once.
    waiting = 10 * (len(b"z\r") + len(b"t4001NN\r"))
    deadline = time.monotonic() + 10.0
    while bus.serialPortOrig.in_waiting < waiting and time.monotonic() < deadline:
        time.sleep(0.001)
    drained = []
    while (msg := bus.recv(0.0)) is not None:
        drained.append(msg.data[0])
    assert drained == list(range(10))
