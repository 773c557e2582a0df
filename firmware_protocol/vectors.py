"""Test vectors: named messages with their field values and their exact bytes on the wire.

``test_vectors.json`` is generated from ``VECTORS`` by this module
(``python -m firmware_protocol.vectors`` rewrites it; a test checks that the
file equals what the code generates).  A firmware team feeds each vector's
``wire`` to its decoder and compares the fields, and encodes the fields and
compares the bytes.  ``invalid`` lists frames a receiver must refuse, with
the NAK code a device answers.

JSON forms: integers as numbers, f32 as the exact decimal of the binary32
value, text as strings, a blob as a hex string, a group as a list of objects.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path
from typing import Any

from firmware_protocol import cobs
from firmware_protocol.codec import (
    Message,
    crc32,
    decode_frame,
    encode,
    encode_frame,
    encode_payload,
    message,
)
from firmware_protocol.errors import ProtocolError
from firmware_protocol.schema import NO_POINT, PROTOCOL_VERSION, SPECS

VECTORS_PATH = Path(__file__).with_name("test_vectors.json")

_N = NO_POINT


def _window(
    flags: int, m: tuple[int, ...], fmax: tuple[int, int] = (_N, _N), fmin: tuple[int, int] = (_N, _N)
):
    return dict(
        flags=flags,
        m00=m[0],
        m10=m[1],
        m01=m[2],
        m20=m[3],
        m11=m[4],
        m02=m[5],
        f_max_u=fmax[0],
        f_max_v=fmax[1],
        f_min_u=fmin[0],
        f_min_v=fmin[1],
    )


def _raw_rows(rows: int, width: int) -> bytes:
    """A diagonal line, one set pixel per row, bit-packed LSB-first."""
    row_bytes = (width + 7) // 8
    out = bytearray(rows * row_bytes)
    for r in range(rows):
        u = (3 * r) % width
        out[r * row_bytes + u // 8] |= 1 << (u % 8)
    return bytes(out)


def vectors() -> list[tuple[str, Message]]:
    """The named valid messages (every type at least once, edge values included)."""
    t0 = 1_700_000_000_000_000  # a host clock in us
    d0 = 12_345_678  # a device clock in us
    disc = _window(0, (316, 20224, 18960, 1300000, 1138000, 1142000))  # a disc near (64, 60)
    capabilities = dict(
        protocol_major=1,
        sensor_width=128,
        sensor_height=128,
        pixel_format=0,
        max_frame_rate_hz=1000,
        max_windows=4,
        moment_bytes=8,
        features=7,
        firmware_major=1,
        firmware_minor=2,
        firmware_patch=3,
        firmware_name="cpv-fw",
        board_serial="SN-000042",
    )
    status = dict(state=3, rx_crc_errors=1, rx_framing_errors=2, frames_dropped=3, naks_sent=4, overruns=0)
    refusals = dict(
        rx_unknown_type=5, rx_bad_length=6, rx_bad_value=7, rx_bad_state=8, rx_bad_version=9, rx_busy=10
    )
    return [
        (
            "hello",
            message("HELLO", seq=0, device_time_us=t0, protocol_major=1, protocol_minor=1, host_time_us=t0),
        ),
        (
            "capabilities",
            message("CAPABILITIES", seq=0, device_time_us=d0, protocol_minor=1, hello_seq=0, **capabilities),
        ),
        (
            "capabilities_v1_0",  # a 1.0 device's answer: no hello_seq (a 1.1 receiver reads it all the same)
            message(
                "CAPABILITIES", seq=0, device_time_us=d0, version=(1, 0), protocol_minor=0, **capabilities
            ),
        ),
        (
            "configure_one_window_2d",
            message(
                "CONFIGURE",
                seq=1,
                device_time_us=t0 + 1000,
                threshold=128,
                frame_rate_hz=1000,
                self_window_mode=1,
                dilation_px=2,
                windows=[dict(x0=0, y0=0, x1=128, y1=128)],
            ),
        ),
        (
            "configure_four_windows_3d",
            message(
                "CONFIGURE",
                seq=2,
                device_time_us=t0 + 2000,
                threshold=40,
                frame_rate_hz=500,
                self_window_mode=2,
                dilation_px=3,
                windows=[dict(x0=x, y0=y, x1=x + 64, y1=y + 64) for y in (0, 64) for x in (0, 64)],
            ),
        ),
        ("start", message("START", seq=3, device_time_us=t0 + 3000)),
        ("stop", message("STOP", seq=4, device_time_us=t0 + 4000)),
        ("time_ping", message("TIME_PING", seq=5, device_time_us=t0 + 5000, host_time_us=t0 + 5000)),
        (
            "mask_update",
            message(
                "MASK_UPDATE",
                seq=6,
                device_time_us=t0 + 6000,
                window=0,
                applies_from_frame=101,
                epipole_u=-412.5,
                epipole_v=63.25,
                line1_a=0.125,
                line1_b=-1.0,
                line1_c=114.8125,
                line2_a=-0.0625,
                line2_b=-1.0,
                line2_c=37.46875,
                dilation_px=2,
            ),
        ),
        ("reacquire_all", message("REACQUIRE", seq=7, device_time_us=t0 + 7000, window=0xFF)),
        ("raw_request", message("RAW_REQUEST", seq=8, device_time_us=t0 + 8000)),
        ("ack_configure", message("ACK", seq=1, device_time_us=d0 + 900, acked_seq=1, acked_type=0x02)),
        (
            "nak_bad_crc",
            message("NAK", seq=2, device_time_us=d0 + 950, offending_seq=0xFFFF, offending_type=0, code=1),
        ),
        (
            "status_streaming",
            message("STATUS", seq=3, device_time_us=d0 + 100_000, **status, **refusals),
        ),
        (
            "status_v1_0",  # a 1.0 device's STATUS: no refusal counters
            message("STATUS", seq=3, device_time_us=d0 + 100_000, version=(1, 0), **status),
        ),
        (
            "time_pong",
            message(
                "TIME_PONG",
                seq=4,
                device_time_us=d0 + 5_031,
                host_time_us=t0 + 5000,
                device_rx_time_us=d0 + 5_012,
            ),
        ),
        (
            "feature_frame_one_window",
            message(
                "FEATURE_FRAME",
                seq=5,
                device_time_us=d0 + 6_000,
                frame_id=100,
                exposure_time_us=d0 + 5_500,
                windows=[disc],
            ),
        ),
        (
            "feature_frame_four_windows",
            message(
                "FEATURE_FRAME",
                seq=0xFFFF,
                device_time_us=2**40 + 7,
                frame_id=0xFFFFFFFF,
                exposure_time_us=2**40,
                windows=[
                    _window(4, (316, 20224, 18960, 1300000, 1138000, 1142000), (70, 52), (58, 69)),
                    _window(2, (0, 0, 0, 0, 0, 0)),
                    _window(1 | 8, (2**64 - 1,) * 6),
                    _window(0, (16384, 1040384, 1040384, 88723456, 66585600, 88723456)),
                ],
            ),
        ),
        (
            # 3D mode before the first MASK_UPDATE took effect: no epipole yet, so no frontier points
            # although the windows see the target (C4.4)
            "feature_frame_3d_before_first_mask",
            message(
                "FEATURE_FRAME",
                seq=6,
                device_time_us=d0 + 500,
                frame_id=0,
                exposure_time_us=d0,
                windows=[disc, _window(8, (316, 20224, 18960, 1300000, 1138000, 1142000))],
            ),
        ),
        (
            "raw_chunk_15_rows",
            message(
                "RAW_CHUNK",
                seq=7,
                device_time_us=d0 + 7_000,
                frame_id=100,
                first_row=0,
                rows=15,
                width_px=128,
                data=_raw_rows(15, 128),
            ),
        ),
        (
            "raw_chunk_last_rows",
            message(
                "RAW_CHUNK",
                seq=8,
                device_time_us=d0 + 7_100,
                frame_id=100,
                first_row=120,
                rows=8,
                width_px=128,
                data=_raw_rows(8, 128),
            ),
        ),
    ]


def _frame(version: int, type_id: int, seq: int, time_us: int, payload: bytes, crc_xor: int = 0) -> bytes:
    body = struct.pack("<BBHQ", version, type_id, seq, time_us) + payload
    return cobs.encode(body + struct.pack("<I", crc32(body) ^ crc_xor)) + b"\x00"


def invalid_vectors() -> list[tuple[str, bytes, str]]:
    """Frames a receiver must refuse or treat specially: (name, wire bytes, expected NAK code or 'accept')."""
    start = encode_frame(message("START", seq=9, device_time_us=1))
    ping_payload = struct.pack("<Q", 2)
    status_v1_0 = encode_payload(dict(vectors())["status_v1_0"])
    # non-zero bytes past the encoded limit whose last code also runs past the end: the size decides
    oversized_bad_cobs = b"\x02\x01" * 150 + b"\x09"
    return [
        ("bad_crc", _frame(0x10, 0x03, 9, 1, b"", crc_xor=1), "BAD_CRC"),
        ("cobs_code_past_end", b"\x05\x10\x03\x00", "BAD_CRC"),
        ("truncated_frame", cobs.encode(start[:10]) + b"\x00", "BAD_LENGTH"),
        ("unknown_type_0x3f", _frame(0x10, 0x3F, 11, 3, b"\x01\x02"), "UNKNOWN_TYPE"),
        ("major_version_2", _frame(0x20, 0x03, 12, 4, b""), "UNSUPPORTED_VERSION"),
        ("payload_too_short", _frame(0x10, 0x05, 13, 5, ping_payload[:7]), "BAD_LENGTH"),
        ("payload_too_long_same_minor", _frame(0x11, 0x05, 14, 6, ping_payload + b"\x00"), "BAD_LENGTH"),
        ("payload_too_long_older_minor", _frame(0x10, 0x05, 16, 6, ping_payload + b"\x00"), "BAD_LENGTH"),
        ("newer_minor_extra_bytes", _frame(0x12, 0x05, 10, 2, ping_payload + b"\xaa\xbb"), "accept"),
        ("status_v1_1_without_its_counters", _frame(0x11, 0x43, 17, 8, status_v1_0), "BAD_LENGTH"),
        ("oversized", cobs.encode(bytes(range(1, 256)) * 2) + b"\x00", "OVERSIZED"),
        ("oversized_and_bad_cobs", oversized_bad_cobs + b"\x00", "OVERSIZED"),
        (
            "window_count_5",
            _frame(0x10, 0x02, 15, 7, b"\x80\xe8\x03\x01\x02\x05" + b"\x00\x00\x01\x00" * 10),
            "BAD_VALUE",
        ),
    ]


def json_value(value: Any) -> Any:
    """The JSON form of a field value (see the module docstring)."""
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, tuple):
        return [{k: json_value(v) for k, v in item.items()} for item in value]
    return value


def generate() -> dict[str, Any]:
    """The content of test_vectors.json."""
    valid = []
    for name, msg in vectors():
        frame = encode_frame(msg)
        valid.append(
            {
                "name": name,
                "type": msg.type.name,
                "type_id": int(msg.type),
                "direction": SPECS[msg.type].direction.name,
                "version": list(msg.version),
                "seq": msg.seq,
                "time_us": msg.device_time_us,
                "fields": {k: json_value(v) for k, v in msg.fields.items()},
                "frame": frame.hex(),
                "wire": encode(msg).hex(),
            }
        )
    invalid = []
    for name, wire, expect in invalid_vectors():
        invalid.append({"name": name, "wire": wire.hex(), "expect": expect})
    return {
        "protocol_version": f"{PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]}",
        "about": "frame = header | payload | CRC-32 (decoded, hex); wire = COBS(frame) + 00 (hex). "
        "See firmware_protocol/SPEC.md.",
        "valid": valid,
        "invalid": invalid,
    }


def dumps() -> str:
    return json.dumps(generate(), indent=1) + "\n"


def check_invalid(wire: bytes) -> str:
    """What a receiver makes of ``wire`` (one frame and its delimiter): 'accept' or the NAK code's name."""
    try:
        decode_frame(wire[:-1])
    except ProtocolError as err:
        return err.code.name
    return "accept"


def main() -> int:
    VECTORS_PATH.write_text(dumps(), encoding="utf-8")
    print(f"wrote {VECTORS_PATH} ({len(vectors())} messages, {len(invalid_vectors())} invalid frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
