"""Encode and decode messages, driven by the catalogue in ``schema.py``.

A ``Message`` is a frozen value: its ``type`` (a ``MessageType``), its
``fields`` (a read-only mapping of field name to value), the header's
``seq`` and ``device_time_us``, and the ``version`` it is (or was) encoded
in.  Field values are ``int`` for the integer codes, ``float`` for ``f32``
(already rounded to binary32, so a decoded message equals the one built),
``str`` for text and ``bytes`` for a blob; a repeated group is a tuple of
read-only mappings.  The group's count and the blob's length are derived and
never appear in ``fields``.

Build messages with ``message(name, seq=..., device_time_us=..., **fields)``,
which checks every field; ``encode`` checks again (a ``Message`` built by
hand is allowed) and raises ``FieldValueError`` for anything that does not
fit.  ``decode_frame`` raises only ``ProtocolError`` subclasses.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from firmware_protocol import cobs
from firmware_protocol.errors import (
    CrcError,
    FieldValueError,
    LengthError,
    OversizedError,
    ProtocolError,
    TruncatedError,
    UnknownTypeError,
    VersionError,
)
from firmware_protocol.schema import (
    CRC_BYTES,
    HEADER,
    HEADER_BYTES,
    MAX_ENCODED_BYTES,
    MAX_FRAME_BYTES,
    MAX_PAYLOAD_BYTES,
    MIN_FRAME_BYTES,
    PROTOCOL_VERSION,
    SPECS,
    Field,
    MessageSpec,
    MessageType,
    spec_for,
)

#: CRC-32/ISO-HDLC (IEEE 802.3, polynomial 0x04C11DB7 reflected, init and
#: final xor 0xFFFFFFFF): exactly ``zlib.crc32``, which runs at C speed.
crc32: Callable[[bytes], int] = zlib.crc32

_CRC = struct.Struct("<I")
_EMPTY: Mapping[str, Any] = MappingProxyType({})


@dataclass(frozen=True, repr=False)
class Message:
    """One protocol message (see the module docstring for the value types).

    Not hashable (its fields are a mapping); compare with ``==``.
    ``msg["name"]`` is ``msg.fields["name"]``.
    """

    type: MessageType
    fields: Mapping[str, Any] = field(default_factory=lambda: _EMPTY)
    seq: int = 0
    device_time_us: int = 0
    version: tuple[int, int] = PROTOCOL_VERSION

    @property
    def name(self) -> str:
        return self.type.name

    def __getitem__(self, name: str) -> Any:
        return self.fields[name]

    def __repr__(self) -> str:
        body = ", ".join(f"{k}={_plain(v)!r}" for k, v in self.fields.items())
        return f"Message({self.type.name}, seq={self.seq}, device_time_us={self.device_time_us}, {{{body}}})"


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [dict(v) for v in value]
    return value


# ---------------------------------------------------------------- compiled layouts


class _Layout:
    """A message spec compiled to ``struct`` objects for one minor version, built once at import."""

    def __init__(self, spec: MessageSpec, minor: int) -> None:
        self.spec = spec
        self.minor = minor
        self.fields = spec.fields_for(minor)
        self.names = tuple(f.name for f in self.fields)
        codes = "".join(f.code for f in self.fields)
        codes += "B" if spec.group else ""
        codes += "H" if spec.blob else ""
        self.fixed = struct.Struct("<" + codes)
        self.text = {f.name: f.size for f in self.fields if f.is_text}  # name -> bytes
        self.floats = frozenset(f.name for f in self.fields if f.code == "f")
        group = spec.group
        self.item_names = tuple(f.name for f in group.fields) if group else ()
        self.item_codes = "".join(f.code for f in group.fields) if group else ""
        self.item_size = group.item_size if group else 0
        self.item_floats = frozenset(f.name for f in group.fields if f.code == "f") if group else frozenset()
        self._items: dict[int, struct.Struct] = {}
        self.plain = not (self.text or self.floats or group or spec.blob)  # every field a plain integer

    def items(self, n: int) -> struct.Struct:
        """A Struct for ``n`` consecutive group items (cached: at most max_count + 1 of them)."""
        s = self._items.get(n)
        if s is None:
            s = self._items[n] = struct.Struct("<" + self.item_codes * n)
        return s


#: (type id, minor version) -> layout, for every minor version up to this package's.
_LAYOUTS: dict[tuple[int, int], _Layout] = {
    (int(t), minor): _Layout(s, minor) for t, s in SPECS.items() for minor in range(PROTOCOL_VERSION[1] + 1)
}


def _layout(type_id: int, minor: int) -> _Layout | None:
    """The layout of a frame of ``minor`` (a newer minor is read as far as this version knows, C5.2)."""
    return _LAYOUTS.get((type_id, min(minor, PROTOCOL_VERSION[1])))


# ---------------------------------------------------------------- building messages


def _check_field(f: Field, value: Any, where: str) -> Any:
    """The normalised value of field ``f`` (FieldValueError if it does not fit)."""
    if f.is_text:
        if not isinstance(value, str):
            raise FieldValueError(f"{where}: expected str, got {type(value).__name__}")
        raw = value.encode("utf-8")
        if len(raw) > f.size or b"\x00" in raw:
            raise FieldValueError(f"{where}: {value!r} is longer than {f.size} UTF-8 bytes or holds NUL")
        return value
    if f.code == "f":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise FieldValueError(f"{where}: expected a number, got {type(value).__name__}")
        try:
            return struct.unpack("<f", struct.pack("<f", value))[0]
        except OverflowError:
            raise FieldValueError(f"{where}: {value!r} overflows binary32") from None
    if isinstance(value, bool) or not isinstance(value, int):
        raise FieldValueError(f"{where}: expected int, got {type(value).__name__}")
    if not 0 <= value < 1 << (8 * f.size):
        raise FieldValueError(f"{where}: {value} is outside u{8 * f.size}")
    return int(value)


def message(
    kind: MessageType | str | int,
    *,
    seq: int = 0,
    device_time_us: int = 0,
    version: tuple[int, int] | None = None,
    **fields: Any,
) -> Message:
    """Build a checked ``Message`` of type ``kind`` (a MessageType, its name or its id).

    Every field the type has in ``version`` must be given, and no other (a
    field appended in a later minor version is not part of an older one's
    message); a repeated group is an iterable of mappings, a blob is
    ``bytes``.  Raises ``FieldValueError`` for anything that does not fit its
    wire type or the payload limit.  ``version`` defaults to the newest one
    this package speaks whose fields are the ones given: a caller written for
    1.0, which does not know the fields 1.1 appended, still builds (and
    encodes) the 1.0 message it always did.
    """
    try:
        spec = spec_for(kind)
    except KeyError:
        raise FieldValueError(f"no message type {kind!r}") from None
    if version is None:
        version = _version_of(spec, fields)
    own = spec.fields_for(min(version[1], PROTOCOL_VERSION[1]))
    if not 0 <= seq <= 0xFFFF:
        raise FieldValueError(f"seq {seq} is outside u16")
    if not 0 <= device_time_us < 1 << 64:
        raise FieldValueError(f"device_time_us {device_time_us} is outside u64")
    expected = [f.name for f in own]
    expected += [spec.group.name] if spec.group else []
    expected += [spec.blob.name] if spec.blob else []
    missing = [n for n in expected if n not in fields]
    unknown = [n for n in fields if n not in expected]
    if missing or unknown:
        raise FieldValueError(f"{spec.name}: missing fields {missing}, unknown fields {unknown}")
    values: dict[str, Any] = {}
    for f in own:
        values[f.name] = _check_field(f, fields[f.name], f"{spec.name}.{f.name}")
    size = spec.fixed_size - sum(f.size for f in spec.fields if f not in own)
    if spec.group:
        g = spec.group
        items = []
        for i, item in enumerate(fields[g.name]):
            if not isinstance(item, Mapping) or set(item) != {f.name for f in g.fields}:
                raise FieldValueError(
                    f"{spec.name}.{g.name}[{i}]: expected a mapping of {[f.name for f in g.fields]}"
                )
            items.append(
                MappingProxyType(
                    {f.name: _check_field(f, item[f.name], f"{g.name}[{i}].{f.name}") for f in g.fields}
                )
            )
        if len(items) > g.max_count:
            raise FieldValueError(f"{spec.name}: {len(items)} {g.name}, at most {g.max_count}")
        values[g.name] = tuple(items)
        size += len(items) * g.item_size
    if spec.blob:
        blob = fields[spec.blob.name]
        if not isinstance(blob, bytes | bytearray | memoryview):
            raise FieldValueError(f"{spec.name}.{spec.blob.name}: expected bytes")
        values[spec.blob.name] = bytes(blob)
        size += len(blob)
    if size > MAX_PAYLOAD_BYTES:
        raise FieldValueError(f"{spec.name}: payload of {size} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return Message(spec.type, MappingProxyType(values), seq, device_time_us, version)


def _version_of(spec: MessageSpec, fields: Mapping[str, Any]) -> tuple[int, int]:
    """The newest version whose fixed fields are those of ``fields`` (this package's if none is)."""
    given = {f.name for f in spec.fields if f.name in fields}
    for minor in range(PROTOCOL_VERSION[1], -1, -1):
        if given == {f.name for f in spec.fields_for(minor)}:
            return (PROTOCOL_VERSION[0], minor)
    return PROTOCOL_VERSION


def _layout_of(msg: Message) -> _Layout:
    layout = _layout(int(msg.type), msg.version[1])
    assert layout is not None  # every MessageType has a spec
    return layout


# ---------------------------------------------------------------- encoding


def encode_payload(msg: Message) -> bytes:
    """The payload bytes of ``msg`` in its version's layout (FieldValueError if a value does not fit)."""
    layout = _layout_of(msg)
    spec = layout.spec
    f = msg.fields
    try:
        values: list[Any] = [f[n] for n in layout.names]
        if layout.text:
            values = [
                v.encode("utf-8") if n in layout.text else v
                for n, v in zip(layout.names, values, strict=True)
            ]
            if any(len(values[i]) > layout.text[n] for i, n in enumerate(layout.names) if n in layout.text):
                raise TypeError("text too long")
        tail = b""
        if spec.group:
            items = f[spec.group.name]
            values.append(len(items))
            flat = [item[n] for item in items for n in layout.item_names]
            tail = layout.items(len(items)).pack(*flat)
        if spec.blob:
            blob = f[spec.blob.name]
            values.append(len(blob))
            tail += blob
        payload = layout.fixed.pack(*values) + tail
    except (struct.error, KeyError, TypeError, AttributeError, OverflowError) as err:
        # a hand-built Message: let message() name the offending field
        message(
            msg.type, seq=msg.seq, device_time_us=msg.device_time_us, version=msg.version, **dict(msg.fields)
        )
        raise FieldValueError(f"{spec.name}: {err}") from err
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise FieldValueError(f"{spec.name}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return payload


def encode_frame(msg: Message) -> bytes:
    """The decoded frame of ``msg``: header, payload and CRC-32 (no COBS, no delimiter)."""
    major, minor = msg.version
    if not (0 <= major <= 15 and 0 <= minor <= 15):
        raise FieldValueError(f"version {msg.version} does not fit the header's nibbles")
    if not 0 <= msg.seq <= 0xFFFF or not 0 <= msg.device_time_us < 1 << 64:
        raise FieldValueError(f"seq {msg.seq} or device_time_us {msg.device_time_us} out of range")
    body = HEADER.pack(major << 4 | minor, int(msg.type), msg.seq, msg.device_time_us) + encode_payload(msg)
    return body + _CRC.pack(crc32(body))


def encode(msg: Message) -> bytes:
    """The bytes of ``msg`` on the wire: the COBS-encoded frame followed by its 0x00 delimiter."""
    return cobs.encode(encode_frame(msg)) + b"\x00"


# ---------------------------------------------------------------- decoding


def decode_frame(data: bytes) -> Message:
    """Decode one COBS-encoded frame (the bytes between two delimiters, without the 0x00).

    Checks, in this order (SPEC.md §8): encoded size (``OversizedError`` if
    longer than MAX_ENCODED_BYTES, whatever its COBS), COBS (``CobsError``),
    decoded size (``LengthError`` if shorter than header + CRC,
    ``OversizedError`` if longer than MAX_FRAME_BYTES), CRC (``CrcError``), major version
    (``VersionError``), type (``UnknownTypeError``), payload length
    (``LengthError``; extra bytes are allowed only from a newer minor
    version and are ignored) and counts (``FieldValueError``).
    """
    if len(data) > MAX_ENCODED_BYTES:
        raise OversizedError(f"encoded frame of {len(data)} bytes exceeds {MAX_ENCODED_BYTES}")
    return parse_frame(cobs.decode(data))


def _hint(raw: bytes) -> dict[str, int | None]:
    if len(raw) >= 4:
        return {"seq": raw[2] | raw[3] << 8, "type_id": raw[1]}
    return {"seq": None, "type_id": None}


def parse_frame(raw: bytes) -> Message:
    """Decode a decoded frame (header, payload, CRC), as ``decode_frame`` does after COBS."""
    n = len(raw)
    if n < MIN_FRAME_BYTES:
        raise TruncatedError(
            f"frame of {n} bytes is shorter than header + CRC ({MIN_FRAME_BYTES})", **_hint(raw)
        )
    if n > MAX_FRAME_BYTES:
        raise OversizedError(f"frame of {n} bytes exceeds {MAX_FRAME_BYTES}", **_hint(raw))
    body_end = n - CRC_BYTES
    if crc32(raw[:body_end]) != _CRC.unpack_from(raw, body_end)[0]:
        raise CrcError("CRC mismatch", **_hint(raw))
    version, type_id, seq, time_us = HEADER.unpack_from(raw)
    major, minor = version >> 4, version & 0x0F
    if major != PROTOCOL_VERSION[0]:
        raise VersionError(
            f"protocol major version {major}, this is {PROTOCOL_VERSION[0]}", seq=seq, type_id=type_id
        )
    layout = _layout(type_id, minor)
    if layout is None:
        raise UnknownTypeError(f"unknown message type 0x{type_id:02x}", seq=seq, type_id=type_id)
    spec = layout.spec
    size = body_end - HEADER_BYTES
    fixed = layout.fixed
    if size < fixed.size:
        raise LengthError(
            f"{spec.name}: payload of {size} bytes, needs {fixed.size}", seq=seq, type_id=type_id
        )
    values = fixed.unpack_from(raw, HEADER_BYTES)
    if layout.plain:
        fields: dict[str, Any] = dict(zip(layout.names, values, strict=True))
        known = fixed.size
    else:
        fields, known = _parse_variable(layout, raw, values, size, seq, type_id)
    if size != known and (size < known or minor <= PROTOCOL_VERSION[1]):
        raise LengthError(
            f"{spec.name}: payload of {size} bytes, layout needs {known} (v{major}.{minor})",
            seq=seq,
            type_id=type_id,
        )
    return Message(spec.type, MappingProxyType(fields), seq, time_us, (major, minor))


def _parse_variable(
    layout: _Layout, raw: bytes, values: tuple[Any, ...], size: int, seq: int, type_id: int
) -> tuple[dict[str, Any], int]:
    """Fields of a message with text, a group or a blob, and the payload length its layout needs."""
    spec = layout.spec
    names = layout.names
    fields = dict(zip(names, values, strict=False))
    for n in layout.text:
        fields[n] = fields[n].rstrip(b"\x00").decode("utf-8", "replace")
    rest = values[len(names) :]
    offset = HEADER_BYTES + layout.fixed.size
    known = layout.fixed.size
    count = 0
    if spec.group:
        count = rest[0]
        if count > spec.group.max_count:
            raise FieldValueError(
                f"{spec.name}: {count} {spec.group.name}, at most {spec.group.max_count}",
                seq=seq,
                type_id=type_id,
            )
        known += count * layout.item_size
    blob_len = rest[-1] if spec.blob else 0
    known += blob_len
    if size < known:
        raise LengthError(
            f"{spec.name}: payload of {size} bytes, layout needs {known}", seq=seq, type_id=type_id
        )
    if spec.group:
        flat = layout.items(count).unpack_from(raw, offset)
        k = len(layout.item_names)
        item_names = layout.item_names
        fields[spec.group.name] = tuple(
            MappingProxyType(dict(zip(item_names, flat[i : i + k], strict=True)))
            for i in range(0, len(flat), k)
        )
        offset += count * layout.item_size
    if spec.blob:
        fields[spec.blob.name] = raw[offset : offset + blob_len]
    return fields, known


# ---------------------------------------------------------------- semantic checks


def check_values(msg: Message) -> list[str]:
    """Problems with enumerated fields and finite floats of ``msg`` (empty when none).

    The codec is structural; a device uses this (and its own limits) to
    answer NAK BAD_VALUE.  Bit fields (``flags``, ``features``) are not checked:
    unknown bits are reserved and ignored.
    """
    problems = []
    fields: Iterable[tuple[Field, Any]] = ((f, msg.fields[f.name]) for f in _layout_of(msg).fields)
    for f, v in fields:
        if f.values is not None and f.unit == "enum" and v not in f.values:
            problems.append(f"{f.name}={v} is not one of {dict(f.values)}")
        if f.code == "f" and not math.isfinite(v):
            problems.append(f"{f.name}={v} is not finite")
    return problems


class Sender:
    """Numbers and stamps the messages of one sender: seq +1 per message (wrapping), time from ``clock_us``.

    ``clock_us`` returns the sender's clock in microseconds (the device clock
    on a device; the host clock on the host, SPEC.md C3.3).
    """

    def __init__(self, clock_us: Callable[[], int], first_seq: int = 0) -> None:
        self._clock_us = clock_us
        self._seq = first_seq & 0xFFFF

    def message(self, kind: MessageType | str | int, **fields: Any) -> Message:
        """The next message: ``message(kind, **fields)`` with this sender's seq and clock."""
        msg = message(kind, seq=self._seq, device_time_us=self._clock_us(), **fields)
        self._seq = (self._seq + 1) & 0xFFFF
        return msg

    def encode(self, kind: MessageType | str | int, **fields: Any) -> bytes:
        """The next message's bytes on the wire."""
        return encode(self.message(kind, **fields))


__all__ = [
    "Message",
    "ProtocolError",
    "Sender",
    "check_values",
    "crc32",
    "decode_frame",
    "encode",
    "encode_frame",
    "encode_payload",
    "message",
    "parse_frame",
]
