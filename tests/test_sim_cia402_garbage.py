"""Garbage from the host: the simulated drive and the simulated slcan adapter in front of it drop
and count what they cannot use, and go on serving.

The drive's frames are handed to its network's ``notify`` directly, not through canopen's listener
(which logs and swallows whatever a callback raises), so anything the drive raised would fail the
test; its answers are read from a ``DirectLink``.
"""

from __future__ import annotations

import queue
import random
import struct
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest
import serial
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.cia402.slcan import BufferedSlcanBus, format_slcan_frame
from sim_backends.cia402 import EDS_PATH, AxisPhysics, DriveRack
from sim_backends.cia402.direct_link import DirectLink
from sim_backends.links.pty_server import spawn_device_process

ROOT = Path(__file__).resolve().parents[1]
NODE = 1
SDO_REQUEST, SDO_RESPONSE = 0x600 + NODE, 0x580 + NODE
READ_DEVICE_TYPE = b"\x40\x00\x10\x00\x00\x00\x00\x00"  # SDO upload of 0x1000
DEVICE_TYPE = 0x00020192
RESET_NODE = bytes([0x81, NODE])


@pytest.fixture(scope="module")
def drives() -> Iterator[tuple[DriveRack, DirectLink]]:
    link = DirectLink()
    try:
        with DriveRack({NODE: AxisPhysics()}, bus=link.drives) as rack:
            link.attach(rack.network)
            yield rack, link
    finally:
        link.close()


def _deliver(rack: DriveRack, can_id: int, data: bytes) -> None:
    assert rack.network is not None
    rack.network.notify(can_id, bytearray(data), 0.0)


def _sdo_answers(link: DirectLink) -> list[bytes]:
    """The SDO responses the drive sent since the last call (its heartbeats and PDOs skipped)."""
    answers = []
    while True:
        try:
            msg = link.from_drives.get_nowait()
        except queue.Empty:
            return answers
        if msg.arbitration_id == SDO_RESPONSE:
            answers.append(bytes(msg.data))


def _reads_device_type(rack: DriveRack, link: DirectLink) -> bool:
    _sdo_answers(link)
    _deliver(rack, SDO_REQUEST, READ_DEVICE_TYPE)
    return _sdo_answers(link) == [b"\x43\x00\x10\x00" + struct.pack("<I", DEVICE_TYPE)]


def test_sdo_requests_and_nmt_commands_of_a_wrong_length_are_dropped_and_counted(
    drives: tuple[DriveRack, DirectLink],
) -> None:
    rack, link = drives
    drive = rack[NODE]
    before = drive.malformed_frames
    _sdo_answers(link)
    wrong = [(SDO_REQUEST, b""), (SDO_REQUEST, b"\x40"), (SDO_REQUEST, READ_DEVICE_TYPE[:7])]
    wrong += [(0x000, b""), (0x000, b"\x81"), (0x000, RESET_NODE + b"\x00")]
    for can_id, data in wrong:
        _deliver(rack, can_id, data)
    assert drive.malformed_frames == before + len(wrong)
    assert _sdo_answers(link) == []  # nothing answered: a short request is no request
    assert drive.nmt_state == "PRE-OPERATIONAL"  # the 3-byte reset did not reset
    assert _reads_device_type(rack, link)


def test_a_fresh_drive_drops_and_counts_a_request_its_sdo_server_cannot_abort() -> None:
    # A first request canopen's server refuses (command specifier 7) would be aborted with the
    # index of a previous request, and there is none.
    link = DirectLink()
    try:
        with DriveRack({NODE: AxisPhysics()}, bus=link.drives) as rack:
            link.attach(rack.network)
            _deliver(rack, SDO_REQUEST, b"\xe0" + bytes(7))
            assert rack[NODE].malformed_frames == 1
            assert _reads_device_type(rack, link)
    finally:
        link.close()


# Frames for the drive's own COB-IDs (NMT, SYNC, its RPDOs, its SDO server) and any other.
FRAMES = st.tuples(
    st.sampled_from([0x000, 0x080, 0x200 + NODE, 0x300 + NODE, 0x400 + NODE, 0x500 + NODE, SDO_REQUEST])
    | st.integers(0, 0x7FF),
    st.binary(max_size=8),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(FRAMES, max_size=30))
def test_no_frame_a_master_sends_makes_the_drive_raise(
    drives: tuple[DriveRack, DirectLink], frames: list[tuple[int, bytes]]
) -> None:
    rack, link = drives
    for can_id, data in frames:
        _deliver(rack, can_id, data)
    _deliver(rack, 0x000, RESET_NODE)  # whatever the frames did (NMT stopped, say), a reset undoes it
    assert _reads_device_type(rack, link)


def test_random_bytes_from_a_host_leave_the_pantilt_simulator_serving() -> None:
    # The whole path: a host writes random bytes and then, with the channel open, frame-like lines
    # (frame commands of any length, SDO requests of every length, NMT commands of every length
    # but 2) to the simulated adapter's pty; adapter and drive answer or drop each.  The adapter
    # still answers at the end, and in the next session the drive still answers SDO (a session of
    # its own: the drive's answers to the garbage cannot pass for the answer to that request).
    rng = random.Random(11)
    garbage = [rng.randbytes(4096), b"\rC\rZ0\rS8\rO\r"]  # whatever the bytes set, open at 1 Mbit/s
    for _ in range(100):
        digits = "".join(rng.choices("0123456789ABCDEF", k=rng.randrange(20)))
        garbage.append(f"{rng.choice('tTrR')}{digits}\r".encode())
    for _ in range(300):
        can_id, length = rng.choice([(SDO_REQUEST, rng.randrange(9)), (0x000, rng.choice([0, 1, 3, 8]))])
        msg = can.Message(arbitration_id=can_id, data=rng.randbytes(length), is_extended_id=False)
        garbage.append(format_slcan_frame(msg))
    argv = [sys.executable, "-m", "runtime.cli", "sim", "pantilt", "--slcan-pty", "--nodes", str(NODE)]
    with spawn_device_process([*argv, "--stdin-eof-stops"], cwd=ROOT) as sim:
        with serial.Serial(sim.path, timeout=0.05) as port:
            port.write(b"".join(garbage) + b"\rV\r")
            answered = bytearray()  # the adapter answers V after every line before it
            deadline = time.monotonic() + 10.0
            while b"V1013\r" not in answered and time.monotonic() < deadline:
                answered += port.read(4096)
            assert b"V1013\r" in answered
        bus = BufferedSlcanBus(channel=sim.path, bitrate=1_000_000, sleep_after_open=0)
        network = canopen.Network(bus)
        try:
            network.connect()
            node = network.add_node(NODE, str(EDS_PATH))
            assert struct.unpack("<I", node.sdo.upload(0x1000, 0))[0] == DEVICE_TYPE
            assert sim.process.poll() is None
        finally:
            network.disconnect()
    # leaving the block stopped the simulator: it exited with status 0 (or spawn_device_process raises)
