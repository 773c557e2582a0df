"""The simulated CPV board over real transports: a pty (pyserial), TCP (pyserial socket://), USB (pyusb)."""

from __future__ import annotations

import itertools
import sys
import time
from collections.abc import Callable

import pytest
import serial
import usb.core
import usb.util

from firmware_protocol import Message, MessageType, StreamDecoder, encode, message
from sim_backends.cpv_firmware import make_device
from sim_backends.links.pty_server import PtyServer, spawn_device_process
from sim_backends.links.tcp_server import TcpServer
from sim_backends.links.usb import SimUsbBackend, SimUsbDevice

FULL = {"x0": 0, "y0": 0, "x1": 128, "y1": 128}


def session(
    write: Callable[[bytes], object], read: Callable[[], bytes], frames_wanted: int = 100
) -> list[Message]:
    """Handshake, configure, start, ``frames_wanted`` FEATURE_FRAMEs, stop; every message received."""
    decoder = StreamDecoder()
    got: list[Message] = []
    seq = 0

    def send(kind: str, **fields: object) -> None:
        nonlocal seq
        write(encode(message(kind, seq=seq, device_time_us=time.monotonic_ns() // 1000, **fields)))
        seq += 1

    def until(done: Callable[[], bool], timeout: float = 3.0) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            assert time.monotonic() < deadline, [m.name for m in got[-5:]]
            got.extend(decoder.feed(read()))

    def count(kind: MessageType) -> int:
        return sum(m.type == kind for m in got)

    write(b"\x00")  # C8.1
    send("HELLO", protocol_major=1, protocol_minor=0, host_time_us=0)
    until(lambda: count(MessageType.CAPABILITIES) == 1)
    send("CONFIGURE", threshold=128, frame_rate_hz=500, self_window_mode=1, dilation_px=3, windows=[FULL])
    until(lambda: count(MessageType.ACK) == 1)
    send("START")
    until(lambda: count(MessageType.FEATURE_FRAME) >= frames_wanted)
    send("STOP")
    until(lambda: count(MessageType.ACK) == 3)
    assert decoder.counters["crc_errors"] == decoder.counters["cobs_errors"] == 0
    caps = next(m for m in got if m.type == MessageType.CAPABILITIES)
    assert caps["firmware_name"] == "gazeloop-sim"
    frames = [m for m in got if m.type == MessageType.FEATURE_FRAME]
    ids = [m["frame_id"] for m in frames]
    # frame ids count from 0 at START; gaps only where frames were dropped (a loaded machine can
    # drop the first ones too: a frame that cannot start in its period is dropped, C7.4)
    assert ids[0] < 10 and all(b > a for a, b in itertools.pairwise(ids))
    seqs = [m.seq for m in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing lost on the link
    kinds = [m.type for m in got]
    last_ack = len(kinds) - 1 - kinds[::-1].index(MessageType.ACK)
    assert MessageType.FEATURE_FRAME not in kinds[last_ack:]  # C7.5: no frame after STOP's ACK
    span_s = (frames[-1]["exposure_time_us"] - frames[0]["exposure_time_us"]) / 1e6
    assert abs(span_s / (ids[-1] - ids[0]) - 1 / 500) < 2e-5  # the device clock paces the frames
    return got


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="pty behaviour checked on Linux")
def test_over_a_pty_with_pyserial() -> None:
    with (
        PtyServer(lambda: make_device("seed=1")) as server,
        serial.serial_for_url(server.path, timeout=0.05) as port,
    ):
        session(port.write, lambda: port.read(4096))


def test_over_tcp_with_pyserial() -> None:
    with (
        TcpServer(lambda: make_device("seed=2")) as server,
        serial.serial_for_url(server.url, timeout=0.05) as port,
    ):
        session(port.write, lambda: port.read(4096))


def test_over_usb_with_pyusb() -> None:
    sim = SimUsbDevice(lambda: make_device("seed=3"), serial="SIM-USB-3")
    try:
        dev = usb.core.find(idVendor=sim.vid, idProduct=sim.pid, backend=SimUsbBackend([sim]))
        assert dev is not None and dev.serial_number == "SIM-USB-3"
        dev.set_configuration()
        intf = dev.get_active_configuration()[(0, 0)]
        usb.util.claim_interface(dev, intf)
        out, inp = (
            usb.util.find_descriptor(
                intf, custom_match=lambda e, d=d: usb.util.endpoint_direction(e.bEndpointAddress) == d
            )
            for d in (usb.util.ENDPOINT_OUT, usb.util.ENDPOINT_IN)
        )

        def read() -> bytes:
            try:
                return bytes(inp.read(4096, timeout=50))
            except usb.core.USBTimeoutError:
                return b""

        session(out.write, read)
        usb.util.dispose_resources(dev)
    finally:
        sim.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="pty behaviour checked on Linux")
def test_cli_serves_on_a_pty_in_a_child_process() -> None:
    argv = [sys.executable, "-m", "sim_backends.cpv_firmware", "--pty", "seed=4", "--stdin-eof-stops"]
    with spawn_device_process(argv) as child, serial.serial_for_url(child.path, timeout=0.05) as port:
        assert child.path.startswith("/dev/")
        session(port.write, lambda: port.read(4096), frames_wanted=20)
    assert child.returncode == 143  # stopped by SIGTERM: 128 + 15, as every command reports it
