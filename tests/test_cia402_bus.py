"""drivers.cia402.bus: one bus per channel, reference-counted, one SYNC per cycle after every writer."""

from __future__ import annotations

import os
import termios
import time
import tty
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import can
import pytest

from drivers.cia402.address import CanAddress
from drivers.cia402.bus import SharedBus, shared_bus_key
from drivers.cia402.slcan import BufferedSlcanBus
from drivers.errors import LinkBrokenError
from sim_backends.links.slcan import MALFORMED_LINES


@dataclass(eq=False)
class User:
    name: str
    node_ids: tuple[int, ...]
    heartbeat_ms: tuple[int, ...] = (100, 100)
    velocity_pdo: bool = False

    @property
    def drive_labels(self) -> tuple[str, ...]:
        return tuple(f"{self.name} node {n}" for n in self.node_ids)


@pytest.fixture
def channel() -> str:
    return f"gazeloop-bus-{uuid.uuid4().hex}"


@pytest.fixture
def sniffer(channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield bus
    finally:
        bus.shutdown()


@pytest.fixture
def shared(channel: str) -> Iterator[SharedBus]:
    bus = SharedBus(CanAddress("virtual", channel, 1_000_000))
    try:
        yield bus
    finally:
        while bus.network is not None:
            bus.release()


def test_the_key_names_interface_and_channel() -> None:
    assert shared_bus_key(CanAddress("socketcan", "can0", 1_000_000)) == "cia402.bus/socketcan/can0"


def test_acquire_opens_once_and_the_last_release_closes(shared: SharedBus) -> None:
    network = shared.acquire()
    assert shared.acquire() is network and shared.bus is not None
    shared.release()
    assert shared.network is network
    shared.release()
    assert shared.network is None and shared.bus is None
    shared.release()  # one too many: harmless


def test_node_ids_are_unique_on_a_bus(shared: SharedBus) -> None:
    shared.register(User("can head left", (1, 2)))
    with pytest.raises(
        ValueError, match=r"node id 2 of can head right is taken on virtual/.* by can head left"
    ):
        shared.register(User("can head right", (2, 3)))


def test_the_load_counts_every_registered_drive(shared: SharedBus) -> None:
    shared.register(User("left", (1, 2)))
    shared.register(User("right", (3, 4), (50, 50)))
    load = shared.load(0.002)
    assert load.drives == 4
    assert load.bits_per_s == pytest.approx((55 + 4 * 230) / 0.002 + 2 * 650 + 2 * 1300)
    shared.register(User("third", (5,), (100,), velocity_pdo=True))  # one asks for TPDO2: all map it
    assert shared.load(0.002).bits_per_s == pytest.approx((55 + 5 * 325) / 0.002 + 3 * 650 + 2 * 1300)


def test_one_sync_per_cycle_after_every_active_writer(shared: SharedBus, sniffer: can.BusABC) -> None:
    left, right = User("left", (1, 2)), User("right", (3, 4))
    for user in (left, right):
        shared.register(user)
        shared.set_active(user, True)
    shared.acquire()
    shared.cycle_written(left, 0.0)
    assert shared.sync[0] == 0 and sniffer.recv(0.05) is None
    shared.cycle_written(right, 0.0)
    sync = sniffer.recv(2.0)
    assert sync is not None and (sync.arbitration_id, bytes(sync.data)) == (0x080, b"")
    assert shared.sync == (1, 0.0)
    # A cycle the right head did not write in gets no SYNC; the next complete one does.
    shared.cycle_written(left, 0.001)
    shared.cycle_written(left, 0.002)
    shared.cycle_written(right, 0.002)
    assert shared.incomplete_cycles == 1
    assert shared.sync == (2, 0.002) and shared.syncs == 2
    # An inactive head is not waited for.
    shared.set_active(right, False)
    shared.cycle_written(left, 0.003)
    assert shared.sync == (3, 0.003)


def test_a_vanished_bus_is_one_link_broken_error_naming_the_drives_lost(shared: SharedBus) -> None:
    shared.register(User("left", (1, 2)))
    shared.acquire()
    assert shared.bus is not None
    shared.bus.shutdown()  # the interface goes away underneath: recv and send fail
    with pytest.raises(LinkBrokenError, match="cannot send") as info:
        shared.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    assert "\n" not in str(info.value)
    deadline = time.monotonic() + 5.0  # the reader sees it at its next recv (a bounded poll)
    while shared.error is None and time.monotonic() < deadline:
        time.sleep(0.005)
    with pytest.raises(
        LinkBrokenError,
        match=r"CAN bus virtual/.* broke \(Cannot operate on a closed bus\): lost left node 1, left node 2$",
    ):
        shared.check()


def test_malformed_slcan_lines_are_counted_and_reception_goes_on() -> None:
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    path = os.ttyname(slave)
    os.close(slave)
    slcan = SharedBus(
        CanAddress("slcan", path, 1_000_000),
        opener=lambda: BufferedSlcanBus(channel=path, bitrate=1_000_000, sleep_after_open=0),
    )
    try:
        received: list[bytes] = []
        slcan.acquire().subscribe(0x181, lambda can_id, data, timestamp: received.append(bytes(data)))
        for i in range(4):  # the reader thread receives: every frame, past every malformed line
            os.write(master, b"t1811%02X\r" % i + MALFORMED_LINES[i])
        deadline = time.monotonic() + 5.0
        while len(received) < 4 and time.monotonic() < deadline:
            time.sleep(0.005)
        slcan.use_polling()  # and so does poll(), in the caller's thread
        os.write(master, MALFORMED_LINES[4] + b"t181104\r")
        while len(received) < 5 and time.monotonic() < deadline:
            slcan.poll()
        assert received == [bytes([i]) for i in range(5)]
        assert slcan.error is None and slcan.malformed_lines == 5
        slcan.release()
        assert slcan.malformed_lines == 5  # kept once the bus is closed
    finally:
        slcan.release()
        os.close(master)
