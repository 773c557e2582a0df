"""The host driver's side of SPEC.md 1.1 (drivers.cpv_board): what it sends and which answers it takes.

``_SimLink`` is a ``ByteLink`` in process around the simulated board: what the driver writes goes
to the board at once, a read returns what the board sends by then.  It records every write.
"""

from __future__ import annotations

import threading
import time

from drivers.cpv_board import CpvBoard
from drivers.registry import parse_address
from firmware_protocol import MessageType, StreamDecoder, encode
from firmware_protocol.vectors import vectors
from sim_backends.cpv_firmware import SimCpvFirmware, make_device


class _SimLink:
    """A ByteLink to ``device`` on the monotonic clock; ``first`` is read before anything the board sends."""

    name = "sim link"

    def __init__(self, device: SimCpvFirmware, first: bytes = b"") -> None:
        self.device = device
        self.writes: list[bytes] = []
        self._pending = bytearray(first)
        self._lock = threading.Lock()

    def write(self, data: bytes) -> None:
        with self._lock:
            self.writes.append(bytes(data))
            self.device.receive(bytes(data), time.monotonic())

    def read(self, max_bytes: int, timeout: float) -> bytes:
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                self._pending += self.device.transmit(time.monotonic(), max_bytes)
                if self._pending:
                    out = bytes(self._pending[:max_bytes])
                    del self._pending[:max_bytes]
                    return out
            if time.monotonic() >= deadline:
                return b""
            time.sleep(0.0005)

    def close(self) -> None:
        pass


def _board(link: _SimLink) -> CpvBoard:
    address = parse_address("serial:///dev/null")
    return CpvBoard("board", address, sensor_size=(128, 128), period=0.001, link_opener=lambda: link)


def test_every_frame_the_host_sends_follows_a_0x00() -> None:
    """C8.1 (1.1): a 0x00 before every frame, so a partial frame in the board costs only itself."""
    link = _SimLink(make_device())
    board = _board(link)
    board.configure()
    try:
        board.activate()
    finally:
        board.close()
    sent = [w for w in link.writes if w.strip(b"\x00")]
    assert len(sent) > 10  # HELLO, CONFIGURE, the pings, START, STOP
    assert all(w.startswith(b"\x00") for w in sent)
    kinds = [m.type for m in StreamDecoder().feed(b"".join(link.writes))]
    assert kinds[:2] == [MessageType.HELLO, MessageType.CONFIGURE] and MessageType.START in kinds


def test_a_capabilities_naming_another_hello_is_not_taken() -> None:
    """C8.2 (1.1): a CAPABILITIES left from another session (it names another HELLO) is not the answer."""
    stale = vectors()[1][1]  # a 128 x 128 board's CAPABILITIES ...
    fields = dict(stale.fields) | {"sensor_width": 64, "hello_seq": 4321}  # ... of another sensor
    link = _SimLink(make_device(), first=encode(type(stale)(stale.type, fields, 9, 0)))
    board = _board(link)
    board.configure()  # would refuse a 64-pixel sensor had it taken the stale answer
    board.close()
    assert board.capabilities is not None and board.capabilities["sensor_width"] == 128
