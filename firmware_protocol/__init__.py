"""The CPV wire protocol v1 (1.1): one source of truth for host, simulator and firmware.

Self-contained on purpose: it imports no other gazeloop package, so a
firmware team can vendor this directory alone.  SPEC.md is the normative
text; ``schema.py`` declares the message catalogue from which the codec,
SPEC.md's tables, the test vectors and the C header are generated.

    >>> from firmware_protocol import message, encode, StreamDecoder
    >>> wire = encode(message("START", seq=1, device_time_us=1000))
    >>> StreamDecoder().feed(b"garbage\\x00" + wire)[0].name
    'START'
"""

from firmware_protocol.clauses import CLAUSES, Clause, clause
from firmware_protocol.codec import (
    Message,
    Sender,
    check_values,
    crc32,
    decode_frame,
    encode,
    encode_frame,
    message,
    parse_frame,
)
from firmware_protocol.errors import (
    CobsError,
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
    MAX_ENCODED_BYTES,
    MAX_FRAME_BYTES,
    MAX_PAYLOAD_BYTES,
    MAX_WINDOWS,
    MESSAGES,
    NO_POINT,
    PROTOCOL_VERSION,
    REFUSAL_COUNTER,
    SELF_WINDOW_MODE_NAMES,
    DeviceState,
    Direction,
    Features,
    MessageType,
    NakCode,
    PixelFormat,
    SelfWindowMode,
    WindowFlags,
    spec_for,
)
from firmware_protocol.stream import COUNTERS, StreamDecoder
from firmware_protocol.timesync import ClockFit, fit_clock, sync_sample

__all__ = [
    "CLAUSES",
    "COUNTERS",
    "MAX_ENCODED_BYTES",
    "MAX_FRAME_BYTES",
    "MAX_PAYLOAD_BYTES",
    "MAX_WINDOWS",
    "MESSAGES",
    "NO_POINT",
    "PROTOCOL_VERSION",
    "REFUSAL_COUNTER",
    "SELF_WINDOW_MODE_NAMES",
    "Clause",
    "ClockFit",
    "CobsError",
    "CrcError",
    "DeviceState",
    "Direction",
    "Features",
    "FieldValueError",
    "LengthError",
    "Message",
    "MessageType",
    "NakCode",
    "OversizedError",
    "PixelFormat",
    "ProtocolError",
    "SelfWindowMode",
    "Sender",
    "StreamDecoder",
    "TruncatedError",
    "UnknownTypeError",
    "VersionError",
    "WindowFlags",
    "check_values",
    "clause",
    "crc32",
    "decode_frame",
    "encode",
    "encode_frame",
    "fit_clock",
    "message",
    "parse_frame",
    "spec_for",
    "sync_sample",
]
