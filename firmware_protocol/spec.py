"""The generated parts of SPEC.md: byte-layout tables from the schema, clause lists from ``clauses.py``.

SPEC.md marks each generated region::

    <!-- BEGIN GENERATED: messages -->
    ...
    <!-- END GENERATED -->

``render(text)`` replaces every region's body with freshly generated text;
``stale_regions(text)`` names the regions that differ (a test asserts there
are none).  Regenerate in place with ``python -m firmware_protocol.spec``
(``--check`` only reports).
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from pathlib import Path

from firmware_protocol.c_header import COBS_C, CRC_C
from firmware_protocol.clauses import SECTIONS, section_clauses
from firmware_protocol.schema import (
    CRC_BYTES,
    HEADER_BYTES,
    MAX_ENCODED_BYTES,
    MAX_FRAME_BYTES,
    MAX_PAYLOAD_BYTES,
    MAX_WINDOWS,
    MESSAGES,
    MIN_FRAME_BYTES,
    NO_POINT,
    PROTOCOL_VERSION,
    VERSION_BYTE,
    DeviceState,
    Direction,
    Field,
    MessageSpec,
    NakCode,
    WindowFlags,
)

SPEC_PATH = Path(__file__).with_name("SPEC.md")

_REGION = re.compile(
    r"(<!-- BEGIN GENERATED: (?P<name>[\w.-]+) -->\n)(?P<body>.*?)(<!-- END GENERATED -->)", re.S
)

_ARROW = {Direction.HOST_TO_DEVICE: "host → device", Direction.DEVICE_TO_HOST: "device → host"}


def _table(header: tuple[str, ...], rows: list[tuple[object, ...]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def constants() -> str:
    rows = [
        (
            "protocol version",
            f"{PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]} (version byte 0x{VERSION_BYTE:02X})",
        ),
        ("header", f"{HEADER_BYTES} bytes"),
        ("CRC", f"{CRC_BYTES} bytes"),
        ("largest payload", f"{MAX_PAYLOAD_BYTES} bytes"),
        ("smallest decoded frame", f"{MIN_FRAME_BYTES} bytes (header + CRC)"),
        ("largest decoded frame", f"{MAX_FRAME_BYTES} bytes (header + payload + CRC)"),
        ("largest encoded frame", f"{MAX_ENCODED_BYTES} bytes (COBS, without the 0x00 delimiter)"),
        ("largest frame on the wire", f"{MAX_ENCODED_BYTES + 1} bytes (with the delimiter)"),
        ("windows per FEATURE_FRAME", f"at most {MAX_WINDOWS}"),
        ("no frontier point", f"0x{NO_POINT:04X}"),
    ]
    return _table(("constant", "value"), rows)


def header() -> str:
    rows = [
        (
            0,
            1,
            "version",
            "u8",
            f"major << 4 | minor; 0x{VERSION_BYTE:02X} for v{PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]}",
        ),
        (1, 1, "type", "u8", "message type id (§4)"),
        (2, 2, "seq", "u16", "sender's sequence number, +1 per frame, wraps"),
        (
            4,
            8,
            "time_us",
            "u64",
            "sender's clock at send, µs (device clock from the device, host clock from the host)",
        ),
        ("12", "0..256", "payload", "", "the message's fields (§4)"),
        ("12 + n", 4, "crc", "u32", "CRC-32 of bytes 0 .. 12 + n - 1"),
    ]
    return _table(("offset", "bytes", "field", "type", "meaning"), rows)


def type_ids() -> str:
    rows = [(f"0x{int(s.type):02X}", s.name, _ARROW[s.direction], s.reply) for s in MESSAGES]
    return _table(("id", "message", "direction", "answer"), rows)


def _field_row(offset: object, f: Field) -> tuple[object, ...]:
    doc = f.doc
    if f.values and f.unit == "enum":
        doc += " (" + ", ".join(f"{k} {v}" for k, v in f.values.items()) + ")"
    return (offset, f.size, f.name, f.wire_name, f.unit, doc)


def message_table(spec: MessageSpec) -> str:
    """The section of one message: what it is for, its answer and its byte layout."""
    head = ("offset", "bytes", "field", "type", "unit", "meaning")
    out = [f"### 0x{int(spec.type):02X} {spec.name} ({_ARROW[spec.direction]})\n", spec.doc + "\n"]
    out.append(f"Answer: {spec.reply}.\n")
    if not (spec.fields or spec.group or spec.blob):
        out.append("Payload: empty (0 bytes).\n")
        return "\n".join(out)
    rows: list[tuple[object, ...]] = []
    offset = 0
    for f in spec.fields:
        rows.append(_field_row(offset, f))
        offset += f.size
    g, b = spec.group, spec.blob
    if g:
        rows.append(
            (offset, 1, g.count_field, "u8", "", f"number of {g.name}, {g.min_count} .. {g.max_count}")
        )
        offset += 1
    if b:
        rows.append(
            (offset, 2, b.length_field, "u16", "bytes", f"length of {b.name}, 0 .. {spec.max_blob_bytes}")
        )
        offset += 2
    if g:
        rows.append((offset, f"{g.count_field} * {g.item_size}", g.name, "items", "", g.doc))
    if b:
        at = f"{offset} + {g.count_field} * {g.item_size}" if g else offset
        rows.append((at, b.length_field, b.name, "bytes", "", b.doc))
    out.append(_table(head, rows))
    if g:
        item_rows = []
        o = 0
        for f in g.fields:
            item_rows.append(_field_row(f"+{o}", f))
            o += f.size
        out.append(f"Each of {g.name} ({g.item_size} bytes):\n")
        out.append(_table(head, item_rows))
    out.append(f"Payload: {_payload_size(spec)}.\n")
    return "\n".join(out)


def _bytes(n: int) -> str:
    return f"{n} byte" if n == 1 else f"{n} bytes"


def _payload_size(spec: MessageSpec) -> str:
    """The payload's size in this version, and in each older minor version that had fewer fields."""
    if spec.min_payload == spec.max_payload:
        size = _bytes(spec.min_payload)
    else:
        size = f"{spec.min_payload} to {_bytes(spec.max_payload)}"
    older = []
    for minor in range(PROTOCOL_VERSION[1]):
        appended = sum(f.size for f in spec.fields if f.since > minor)
        if appended:
            older.append(f"{_bytes(spec.min_payload - appended)} in {PROTOCOL_VERSION[0]}.{minor}")
    return size + (f" ({', '.join(older)})" if older else "")


def messages() -> str:
    return "\n".join(message_table(s) for s in MESSAGES)


def nak_codes() -> str:
    docs = {
        NakCode.BAD_CRC: "the frame was damaged: CRC mismatch or COBS violation",
        NakCode.UNKNOWN_TYPE: "unknown type id, a device-to-host type, or a feature the device lacks",
        NakCode.BAD_LENGTH: "frame under 16 bytes, or payload not fitting its layout",
        NakCode.BAD_VALUE: "a field out of range or inconsistent (C6.4, C6.7), or a count above its maximum",
        NakCode.BAD_STATE: "not allowed in the device's current state (§6)",
        NakCode.UNSUPPORTED_VERSION: "the header's major version is not the device's",
        NakCode.OVERSIZED: "the frame exceeded the largest encoded size before its delimiter",
        NakCode.BUSY: "the device cannot do this now (a raw transfer is in progress)",
    }
    return _table(("code", "name", "meaning"), [(int(c), c.name, docs[c]) for c in NakCode])


def window_flags() -> str:
    rows = [(int(f), f.name) for f in WindowFlags if f.value]
    return _table(("bit value", "flag"), rows)


def device_states() -> str:
    docs = {
        DeviceState.AWAIT_HELLO: "after reset, until a HELLO of the device's major version",
        DeviceState.IDLE: "handshake done, not configured",
        DeviceState.CONFIGURED: "configured, not streaming",
        DeviceState.STREAMING: "sending a FEATURE_FRAME per captured frame",
        DeviceState.FAULT: "an internal failure; only HELLO and TIME_PING are served",
    }
    return _table(("value", "state", "meaning"), [(int(s), s.name, docs[s]) for s in DeviceState])


def clause_list(section: int) -> str:
    return "\n".join(f"- **{c.id} {c.title}.** {c.text}" for c in section_clauses(section)) + "\n"


def generators() -> dict[str, Callable[[], str]]:
    """Region name -> function producing its body."""
    gens: dict[str, Callable[[], str]] = {
        "constants": constants,
        "header": header,
        "type-ids": type_ids,
        "messages": messages,
        "nak-codes": nak_codes,
        "window-flags": window_flags,
        "device-states": device_states,
        "c-crc": lambda: "```c\n" + CRC_C + "```\n",
        "c-cobs": lambda: "```c\n" + COBS_C + "```\n",
    }
    for s in SECTIONS:
        gens[f"clauses-{s}"] = lambda s=s: clause_list(s)
    return gens


def render(text: str) -> str:
    """``text`` with the body of every generated region replaced (KeyError on an unknown region name)."""
    gens = generators()
    return _REGION.sub(lambda m: m.group(1) + gens[m.group("name")]() + m.group(4), text)


def stale_regions(text: str) -> list[str]:
    """Names of regions whose body differs from the generated one, or that are missing from ``text``."""
    gens = generators()
    found = {m.group("name"): m.group("body") for m in _REGION.finditer(text)}
    missing = [name for name in gens if name not in found]
    unknown = [name for name in found if name not in gens]
    differ = [name for name, body in found.items() if name in gens and body != gens[name]()]
    return missing + unknown + differ


def main(argv: list[str]) -> int:
    text = SPEC_PATH.read_text(encoding="utf-8")
    stale = stale_regions(text)
    if "--check" in argv:
        print("SPEC.md is up to date" if not stale else f"stale regions: {', '.join(stale)}")
        return 1 if stale else 0
    SPEC_PATH.write_text(render(text), encoding="utf-8")
    print(f"regenerated {SPEC_PATH} ({', '.join(stale) or 'nothing changed'})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
