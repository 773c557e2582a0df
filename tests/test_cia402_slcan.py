"""drivers.cia402.slcan.BufferedSlcanBus: python-can's slcan driver with a bulk read, against the
simulated slcan adapter on a real pty (an EchoNode answers every frame at id + 1)."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from drivers.cia402.address import open_bus, parse_can_address
from drivers.cia402.slcan import BufferedSlcanBus
from drivers.registry import parse_address
from sim_backends.links.slcan_pty import spawn_slcan_pty

ROOT = Path(__file__).resolve().parents[1]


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
    time.sleep(0.3)  # the echoes are in the pty well before this (round trip ~0.4 ms)
    drained = []
    while (msg := bus.recv(0.0)) is not None:
        drained.append(msg.data[0])
    assert drained == list(range(10))
