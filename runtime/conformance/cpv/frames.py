"""Frames for the suite's probes, built from raw header values and payloads; seq arithmetic.

A probe carries exactly the fault under test (a payload of the wrong length, another version byte,
a type the host may not send) in an otherwise intact frame with a correct CRC.
"""

from __future__ import annotations

import struct

from firmware_protocol import Message, crc32, encode_frame
from firmware_protocol import cobs as _cobs

# ---------------------------------------------------------------- frame builders (probes)


def _wire(frame: bytes) -> bytes:
    return _cobs.encode(frame) + b"\x00"


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", crc32(body))


def raw_frame(version: int, type_id: int, seq: int, time_us: int, payload: bytes) -> bytes:
    """A frame on the wire from raw header values and payload, with a correct CRC (probes are intact)."""
    return _wire(_with_crc(struct.pack("<BBHQ", version, type_id, seq, time_us) + payload))


def _payload(msg: Message) -> bytes:
    return encode_frame(msg)[12:-4]


# ---------------------------------------------------------------- sequence numbers


def _seq_gap(a: Message, b: Message) -> int:
    """Frames lost between two consecutive received messages (0: none)."""
    return (b.seq - a.seq - 1) & 0xFFFF
