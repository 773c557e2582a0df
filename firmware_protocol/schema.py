"""The message catalogue of the CPV wire protocol, declared once.

Everything else is derived from this module: the Python codec
(``codec.py``), the byte-layout tables of SPEC.md (``spec.py``), the test
vectors (``vectors.py``) and the C header (``c_header.py``).  To change the
protocol, change it here and regenerate; the tests fail until SPEC.md, the
vectors and the C round trip agree again.

Payload layout of every message, in this order (SPEC.md §4):

1. the fixed fields, in the order declared;
2. if the message has a repeated group: its count, a ``u8``;
3. if the message has a blob: its length in bytes, a ``u16``;
4. the group's items, each the group's fields in the order declared;
5. the blob's bytes.

The count and the length are derived on encode and are not part of a
``Message``'s fields.  A later minor version may only append fields after all
of these, so a receiver that knows less reads what it knows and ignores the
rest (SPEC.md C5.2).  A field appended in minor version ``m`` is declared with
``since=m``, after every older field; only messages without a group or a blob
have such fields (so they directly follow the fixed fields).  A frame of an
older minor version carries only the fields its version had
(``MessageSpec.fields_for``).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from types import MappingProxyType

# ---------------------------------------------------------------- constants

#: (major, minor) of the protocol this package speaks.
PROTOCOL_VERSION: tuple[int, int] = (1, 1)

#: version byte of the header: major in the high nibble, minor in the low one.
VERSION_BYTE: int = PROTOCOL_VERSION[0] << 4 | PROTOCOL_VERSION[1]

#: header: version u8, type u8, seq u16, device_time_us u64, little-endian.
HEADER = struct.Struct("<BBHQ")
HEADER_BYTES: int = HEADER.size  # 12
CRC_BYTES: int = 4
#: largest payload a frame may carry.
MAX_PAYLOAD_BYTES: int = 256
#: largest decoded frame (header + payload + CRC): 272 bytes = 2176 bits, of
#: which 2144 are covered by the CRC (HD = 5 up to 2974 data bits).
MAX_FRAME_BYTES: int = HEADER_BYTES + MAX_PAYLOAD_BYTES + CRC_BYTES
#: smallest decoded frame: a header and a CRC with an empty payload.
MIN_FRAME_BYTES: int = HEADER_BYTES + CRC_BYTES
#: largest COBS-encoded frame, without its 0x00 delimiter: COBS adds one code
#: byte plus one per 254 data bytes.
MAX_ENCODED_BYTES: int = MAX_FRAME_BYTES + 1 + MAX_FRAME_BYTES // 254
#: the most windows one FEATURE_FRAME can carry within MAX_PAYLOAD_BYTES.
MAX_WINDOWS: int = 4
#: a frontier-point coordinate meaning "no point" (2D mode, or no target pixel).
NO_POINT: int = 0xFFFF


# ---------------------------------------------------------------- enumerations


class Direction(IntEnum):
    """Who sends a message.  Bit 6 of the type id says it: 0 host, 1 device."""

    HOST_TO_DEVICE = 0
    DEVICE_TO_HOST = 1


class MessageType(IntEnum):
    """Message type ids (the header's ``type`` byte).

    Ranges: 0x00 reserved (a zeroed frame is never valid); 0x01-0x3F host to
    device; 0x40-0x7F device to host; 0x80-0xEF reserved for later versions of
    this protocol; 0xF0-0xFF vendor-specific (a receiver that does not know
    them treats them as unknown).
    """

    HELLO = 0x01
    CONFIGURE = 0x02
    START = 0x03
    STOP = 0x04
    TIME_PING = 0x05
    MASK_UPDATE = 0x10
    REACQUIRE = 0x11
    RAW_REQUEST = 0x12
    ACK = 0x40
    NAK = 0x41
    CAPABILITIES = 0x42
    STATUS = 0x43
    TIME_PONG = 0x44
    FEATURE_FRAME = 0x50
    RAW_CHUNK = 0x51


class NakCode(IntEnum):
    """Why a device refused a frame (NAK's ``code``)."""

    BAD_CRC = 1  # the frame was damaged: CRC mismatch or a COBS violation
    UNKNOWN_TYPE = 2  # the type id is not one the device accepts
    BAD_LENGTH = 3  # the payload is shorter or (same minor) longer than its layout, or too short a frame
    BAD_VALUE = 4  # a field is out of range or inconsistent
    BAD_STATE = 5  # the message is not allowed in the device's current state
    UNSUPPORTED_VERSION = 6  # the header's major version is not the device's
    OVERSIZED = 7  # the frame exceeded MAX_ENCODED_BYTES before its delimiter
    BUSY = 8  # the device cannot take this now (e.g. a raw transfer is running)


class WindowFlags(IntFlag):
    """Per-window status bits of FEATURE_FRAME (same values as gazeloop's drivers.types)."""

    NONE = 0
    SATURATED = 1  # a moment accumulator overflowed; the moments are not trustworthy
    LOST = 2  # the window holds no target pixel (m00 == 0)
    MASKED = 4  # the 3D self-window mask (MASK_UPDATE) was applied to this window
    REACQUIRING = 8  # the window was reset to the full frame this frame


class DeviceState(IntEnum):
    """The device's state (STATUS's ``state``); SPEC.md §6."""

    AWAIT_HELLO = 0
    IDLE = 1
    CONFIGURED = 2
    STREAMING = 3
    FAULT = 4


class PixelFormat(IntEnum):
    BINARY = 0
    GREY8 = 1


class SelfWindowMode(IntEnum):
    NONE = 0
    MODE_2D = 1
    MODE_3D = 2


#: The modes by the names a rig file and a board address use (``tracking.self_window``, ``?mode=``).
SELF_WINDOW_MODE_NAMES = {
    "none": SelfWindowMode.NONE,
    "2d": SelfWindowMode.MODE_2D,
    "3d": SelfWindowMode.MODE_3D,
}


class Features(IntFlag):
    """Optional abilities a device declares in CAPABILITIES."""

    NONE = 0
    SELF_WINDOW_2D = 1
    SELF_WINDOW_3D = 2
    RAW_FRAMES = 4


# ---------------------------------------------------------------- declarations

#: struct codes allowed for fields, with their C type and wire size.
C_TYPES: Mapping[str, str] = MappingProxyType(
    {"B": "uint8_t", "H": "uint16_t", "I": "uint32_t", "Q": "uint64_t", "f": "float"}
)
#: wire type names used in SPEC.md's tables.
WIRE_NAMES: Mapping[str, str] = MappingProxyType({"B": "u8", "H": "u16", "I": "u32", "Q": "u64", "f": "f32"})


@dataclass(frozen=True)
class Field:
    """One fixed-size field.

    ``code`` is a ``struct`` code: ``B H I Q`` (unsigned integers), ``f``
    (IEEE 754 binary32) or ``Ns`` (text: UTF-8, NUL-padded to N bytes; in
    Python a ``str`` without trailing NULs).  ``values`` names the meaning of
    enumerated values (for SPEC.md and for ``codec.check_values``).
    """

    name: str
    code: str
    unit: str = ""
    doc: str = ""
    values: Mapping[int, str] | None = None
    since: int = 0  # the minor version that appended the field (0: in every 1.x)

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.code)

    @property
    def is_text(self) -> bool:
        return self.code.endswith("s")

    @property
    def wire_name(self) -> str:
        return f"char[{self.size}]" if self.is_text else WIRE_NAMES[self.code]


@dataclass(frozen=True)
class Group:
    """A repeated group: a ``u8`` count on the wire, then ``count`` items."""

    name: str
    count_field: str
    fields: tuple[Field, ...]
    max_count: int
    doc: str = ""
    #: the fewest items a valid message has (a device refuses fewer BAD_VALUE, C6.4); the codec
    #: itself decodes 0 .. max_count, as C4.2 says.
    min_count: int = 0

    @property
    def item_size(self) -> int:
        return sum(f.size for f in self.fields)


@dataclass(frozen=True)
class Blob:
    """A trailing byte string: a ``u16`` length on the wire, then the bytes."""

    name: str
    length_field: str
    doc: str = ""


@dataclass(frozen=True)
class MessageSpec:
    """One message type: its id, direction, layout and what it is for."""

    type: MessageType
    direction: Direction
    doc: str
    reply: str
    fields: tuple[Field, ...] = ()
    group: Group | None = None
    blob: Blob | None = None

    @property
    def name(self) -> str:
        return self.type.name

    def fields_for(self, minor: int) -> tuple[Field, ...]:
        """The fixed fields a frame of minor version ``minor`` carries (newer minors: all known)."""
        return tuple(f for f in self.fields if f.since <= minor)

    @property
    def fixed_size(self) -> int:
        """Bytes before the group items and the blob (fields, count, length)."""
        return sum(f.size for f in self.fields) + (1 if self.group else 0) + (2 if self.blob else 0)

    @property
    def max_blob_bytes(self) -> int:
        return MAX_PAYLOAD_BYTES - self.fixed_size if self.blob else 0

    @property
    def min_payload(self) -> int:
        return self.fixed_size

    @property
    def max_payload(self) -> int:
        group = self.group.max_count * self.group.item_size if self.group else 0
        return self.fixed_size + group + self.max_blob_bytes


def _f(
    name: str,
    code: str,
    unit: str = "",
    doc: str = "",
    values: Mapping[int, str] | None = None,
    since: int = 0,
) -> Field:
    return Field(name, code, unit, doc, MappingProxyType(dict(values)) if values else None, since)


_STATE_VALUES = {int(s): s.name for s in DeviceState}
_FLAG_BITS = {1: "SATURATED", 2: "LOST", 4: "MASKED", 8: "REACQUIRING"}
_FEATURE_BITS = {1: "SELF_WINDOW_2D", 2: "SELF_WINDOW_3D", 4: "RAW_FRAMES"}

_WINDOW_RECT = (
    _f("x0", "H", "px", "first column of the window"),
    _f("y0", "H", "px", "first row of the window"),
    _f("x1", "H", "px", "one past the last column (x0 < x1 <= sensor_width)"),
    _f("y1", "H", "px", "one past the last row (y0 < y1 <= sensor_height)"),
)

_WINDOW_FEATURES = (
    _f("flags", "B", "bits", "WindowFlags: 1 SATURATED, 2 LOST, 4 MASKED, 8 REACQUIRING", _FLAG_BITS),
    _f("m00", "Q", "px", "sum of I(u, v) over the window (a pixel count for a binary image)"),
    _f("m10", "Q", "px^2", "sum of u * I(u, v); u = column, origin at the top-left pixel"),
    _f("m01", "Q", "px^2", "sum of v * I(u, v); v = row"),
    _f("m20", "Q", "px^3", "sum of u^2 * I(u, v)"),
    _f("m11", "Q", "px^3", "sum of u * v * I(u, v)"),
    _f("m02", "Q", "px^3", "sum of v^2 * I(u, v)"),
    _f("f_max_u", "H", "px", "frontier point of largest angle about the epipole, column (0xFFFF none)"),
    _f("f_max_v", "H", "px", "its row (0xFFFF none)"),
    _f("f_min_u", "H", "px", "frontier point of smallest angle about the epipole, column (0xFFFF none)"),
    _f("f_min_v", "H", "px", "its row (0xFFFF none)"),
)

_NAK_VALUES = {int(c): c.name for c in NakCode}

#: STATUS's counters of intact frames refused, appended in 1.1: (field name without ``rx_``, NAK code).
_REFUSAL_COUNTERS = (
    ("unknown_type", "UNKNOWN_TYPE"),
    ("bad_length", "BAD_LENGTH"),
    ("bad_value", "BAD_VALUE"),
    ("bad_state", "BAD_STATE"),
    ("bad_version", "UNSUPPORTED_VERSION"),
    ("busy", "BUSY"),
)
#: STATUS field counting the intact frames refused with each NAK code (1.1; C6.11).
REFUSAL_COUNTER: Mapping[NakCode, str] = MappingProxyType(
    {NakCode[code]: f"rx_{name}" for name, code in _REFUSAL_COUNTERS}
)

MESSAGES: tuple[MessageSpec, ...] = (
    MessageSpec(
        MessageType.HELLO,
        Direction.HOST_TO_DEVICE,
        "Opens a session: the host names the protocol version it speaks. Valid in every state; "
        "it stops streaming and clears the configuration.",
        "CAPABILITIES, or NAK UNSUPPORTED_VERSION",
        (
            _f("protocol_major", "B", "", "major version the host speaks: the header's major (1)"),
            _f("protocol_minor", "B", "", "minor version the host speaks: the header's minor (1)"),
            _f("host_time_us", "Q", "us", "host clock at send (equal to the header's time field)"),
        ),
    ),
    MessageSpec(
        MessageType.CONFIGURE,
        Direction.HOST_TO_DEVICE,
        "Sets the acquisition parameters and the tracking windows. Allowed in IDLE and CONFIGURED.",
        "ACK, or NAK BAD_VALUE / BAD_STATE",
        (
            _f("threshold", "B", "grey level", "a pixel is set when its grey value >= threshold"),
            _f("frame_rate_hz", "H", "Hz", "frames per second, 1 .. max_frame_rate_hz"),
            _f(
                "self_window_mode",
                "B",
                "enum",
                "the self-windowing applied (`docs/tracking-math.md` sections 8 and 9);"
                " NONE keeps the windows fixed",
                {0: "NONE", 1: "2D", 2: "3D"},
            ),
            _f("dilation_px", "B", "px", "2D self-window dilation r: W_t = dilate(T_t-1, r)"),
        ),
        Group(
            "windows",
            "window_count",
            _WINDOW_RECT,
            MAX_WINDOWS,
            "the windows, 1 .. max_windows; their order is the order of FEATURE_FRAME's windows. "
            "With a self-window mode each is the initial (and re-acquisition) window.",
            min_count=1,
        ),
    ),
    MessageSpec(
        MessageType.START,
        Direction.HOST_TO_DEVICE,
        "Starts streaming FEATURE_FRAMEs. Idempotent: START while streaming is acknowledged and changes "
        "nothing.",
        "ACK, or NAK BAD_STATE",
    ),
    MessageSpec(
        MessageType.STOP,
        Direction.HOST_TO_DEVICE,
        "Stops streaming; the configuration is kept. Idempotent: STOP when not streaming is acknowledged.",
        "ACK (after the last FEATURE_FRAME), or NAK BAD_STATE before HELLO",
    ),
    MessageSpec(
        MessageType.TIME_PING,
        Direction.HOST_TO_DEVICE,
        "Time-sync probe; the device answers with TIME_PONG at once.",
        "TIME_PONG",
        (_f("host_time_us", "Q", "us", "host clock at send; echoed back in TIME_PONG"),),
    ),
    MessageSpec(
        MessageType.MASK_UPDATE,
        Direction.HOST_TO_DEVICE,
        "The 3D self-window wedge for one window (`docs/tracking-math.md` section 9): the wedge at the"
        " epipole between two epipolar lines, on the side that holds the window's centroid. Lines are"
        " a*u + b*v + c = 0 in this board's pixel coordinates. Sent every cycle; it is not acknowledged"
        " unless refused.",
        "none; NAK BAD_VALUE / BAD_STATE if refused",
        (
            _f("window", "B", "index", "window index, 0 .. window_count - 1"),
            _f("applies_from_frame", "I", "frame id", "first frame the mask applies to"),
            _f("epipole_u", "f", "px", "epipole, column (may lie outside the image)"),
            _f("epipole_v", "f", "px", "epipole, row"),
            _f("line1_a", "f", "", "first tangent epipolar line, coefficient of u"),
            _f("line1_b", "f", "", "coefficient of v"),
            _f("line1_c", "f", "px", "constant term"),
            _f("line2_a", "f", "", "second tangent epipolar line, coefficient of u"),
            _f("line2_b", "f", "", "coefficient of v"),
            _f("line2_c", "f", "px", "constant term"),
            _f("dilation_px", "B", "px", "each line is moved this far outward before masking"),
        ),
    ),
    MessageSpec(
        MessageType.REACQUIRE,
        Direction.HOST_TO_DEVICE,
        "Resets a self-window to its configured window for the next frame (that frame carries "
        "REACQUIRING), and drops its 3D mask. Not acknowledged unless refused.",
        "none; NAK BAD_VALUE / BAD_STATE if refused",
        (_f("window", "B", "index", "window index, or 0xFF for every window"),),
    ),
    MessageSpec(
        MessageType.RAW_REQUEST,
        Direction.HOST_TO_DEVICE,
        "Asks for the next captured frame as a bit-packed binary image (debugging); the device answers "
        "with RAW_CHUNKs covering every row, interleaved with the FEATURE_FRAMEs if streaming.",
        "RAW_CHUNKs, or NAK BUSY / BAD_STATE / UNKNOWN_TYPE (no RAW_FRAMES feature)",
    ),
    MessageSpec(
        MessageType.ACK,
        Direction.DEVICE_TO_HOST,
        "The device accepted and carried out a CONFIGURE, START or STOP.",
        "none",
        (
            _f("acked_seq", "H", "", "the header seq of the accepted message"),
            _f("acked_type", "B", "type id", "its type id"),
        ),
    ),
    MessageSpec(
        MessageType.NAK,
        Direction.DEVICE_TO_HOST,
        "The device refused a frame and changed nothing. For a damaged frame seq and type are those "
        "found in it (a hint, they failed the CRC) or 0xFFFF and 0x00 when it was shorter than 4 bytes.",
        "none",
        (
            _f("offending_seq", "H", "", "header seq of the refused frame"),
            _f("offending_type", "B", "type id", "its type id"),
            _f("code", "B", "enum", "why (NAK codes table)", _NAK_VALUES),
        ),
    ),
    MessageSpec(
        MessageType.CAPABILITIES,
        Direction.DEVICE_TO_HOST,
        "The device's answer to HELLO: what it is and what it can do.",
        "none",
        (
            _f("protocol_major", "B", "", "major version the device speaks"),
            _f("protocol_minor", "B", "", "minor version the device speaks"),
            _f("sensor_width", "H", "px", "columns"),
            _f("sensor_height", "H", "px", "rows"),
            _f("pixel_format", "B", "enum", "what I(u, v) is in the moments", {0: "BINARY", 1: "GREY8"}),
            _f("max_frame_rate_hz", "H", "Hz", "highest frame rate CONFIGURE may ask for"),
            _f("max_windows", "B", "", "windows the device can track, 1 .. 4"),
            _f("moment_bytes", "B", "bytes", "width of the on-chip moment accumulators (4 or 8)"),
            _f(
                "features",
                "B",
                "bits",
                "Features: 1 2D self-window, 2 3D self-window, 4 raw frames",
                _FEATURE_BITS,
            ),
            _f("firmware_major", "B", "", "firmware version, major"),
            _f("firmware_minor", "B", "", "firmware version, minor"),
            _f("firmware_patch", "B", "", "firmware version, patch"),
            _f("firmware_name", "16s", "text", "firmware name, UTF-8, NUL-padded"),
            _f("board_serial", "16s", "text", "board serial number, UTF-8, NUL-padded"),
            _f("hello_seq", "H", "", "the header seq of the HELLO this answers (1.1)", since=1),
        ),
    ),
    MessageSpec(
        MessageType.STATUS,
        Direction.DEVICE_TO_HOST,
        "Heartbeat with the device's state and error counters (since reset, wrapping at 2^32).",
        "none",
        (
            _f("state", "B", "enum", "the device's state (§6)", _STATE_VALUES),
            _f("rx_crc_errors", "I", "frames", "received frames that failed the CRC"),
            _f(
                "rx_framing_errors",
                "I",
                "frames",
                "received frames with a COBS violation, too short or oversized",
            ),
            _f("frames_dropped", "I", "frames", "captured frames whose FEATURE_FRAME was not sent"),
            _f("naks_sent", "I", "frames", "NAKs sent"),
            _f("overruns", "I", "events", "receive-buffer overflows (bytes from the host were lost)"),
            *(
                _f(f"rx_{name}", "I", "frames", f"intact received frames NAKed {code} (1.1)", since=1)
                for name, code in _REFUSAL_COUNTERS
            ),
        ),
    ),
    MessageSpec(
        MessageType.TIME_PONG,
        Direction.DEVICE_TO_HOST,
        "Answer to TIME_PING. The header's time field is the device clock when the pong was sent.",
        "none",
        (
            _f("host_time_us", "Q", "us", "TIME_PING's host_time_us, echoed"),
            _f("device_rx_time_us", "Q", "us", "device clock when the ping's delimiter was received"),
        ),
    ),
    MessageSpec(
        MessageType.FEATURE_FRAME,
        Direction.DEVICE_TO_HOST,
        "The features of one captured frame, one entry per configured window, in configured order.",
        "none",
        (
            _f("frame_id", "I", "", "+1 per captured frame since START (gaps are lost frames); wraps"),
            _f("exposure_time_us", "Q", "us", "device clock at the middle of the exposure"),
        ),
        Group(
            "windows",
            "window_count",
            _WINDOW_FEATURES,
            MAX_WINDOWS,
            "one per configured window",
            min_count=1,
        ),
    ),
    MessageSpec(
        MessageType.RAW_CHUNK,
        Direction.DEVICE_TO_HOST,
        "Rows of a binary frame, bit-packed row-major: each row is ceil(width_px / 8) bytes, bit 0 "
        "(LSB) of a row's first byte is its leftmost pixel; padding bits are 0.",
        "none",
        (
            _f("frame_id", "I", "", "frame the rows belong to"),
            _f("first_row", "H", "row", "row index of the first row in this chunk"),
            _f("rows", "B", "rows", "rows in this chunk, >= 1"),
            _f("width_px", "H", "px", "pixels per row (the sensor width)"),
        ),
        blob=Blob("data", "data_len", "rows * ceil(width_px / 8) bytes of pixels"),
    ),
)

#: the catalogue by type.
SPECS: Mapping[MessageType, MessageSpec] = MappingProxyType({s.type: s for s in MESSAGES})
#: the catalogue by type id (the header byte), for the decoder.
SPECS_BY_ID: Mapping[int, MessageSpec] = MappingProxyType({int(s.type): s for s in MESSAGES})


def spec_for(kind: MessageType | str | int) -> MessageSpec:
    """The spec of a message type given as a ``MessageType``, its name or its id (KeyError if none)."""
    if isinstance(kind, str):
        return SPECS[MessageType[kind.upper()]]
    return SPECS_BY_ID[int(kind)]


def _check_catalogue() -> None:
    """Import-time checks, so a schema edit that breaks an invariant fails at once."""
    for s in MESSAGES:
        expected = Direction.DEVICE_TO_HOST if int(s.type) & 0x40 else Direction.HOST_TO_DEVICE
        assert s.direction == expected, f"{s.name}: direction does not match bit 6 of its id"
        assert 0x01 <= s.type <= 0x7F, f"{s.name}: id outside the standard ranges"
        assert s.max_payload <= MAX_PAYLOAD_BYTES, f"{s.name}: can exceed MAX_PAYLOAD_BYTES"
        names = [f.name for f in s.fields]
        if s.group:
            names += [s.group.name, s.group.count_field]
        if s.blob:
            names += [s.blob.name, s.blob.length_field]
        assert len(set(names)) == len(names), f"{s.name}: duplicate field name"
        since = [f.since for f in s.fields]
        assert since == sorted(since), f"{s.name}: an appended field before an older one"
        assert not (since and since[-1] and (s.group or s.blob)), (
            f"{s.name}: fields appended to a message with a group or blob"
        )
        assert all(f.since <= PROTOCOL_VERSION[1] for f in s.fields), f"{s.name}: field from the future"
        for f in (*s.fields, *(s.group.fields if s.group else ())):
            assert f.is_text or f.code in C_TYPES, f"{s.name}.{f.name}: unsupported code {f.code}"
    assert set(SPECS) == set(MessageType), "every MessageType needs a spec"


_check_catalogue()
