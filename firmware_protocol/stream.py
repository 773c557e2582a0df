"""The receiving side of a byte stream: split at 0x00, decode, count what went wrong.

``StreamDecoder.feed`` takes whatever bytes the link delivered (any split,
any garbage) and returns the messages completed by them.  It never raises on
any input: every bad frame is counted and skipped, and decoding resumes at
the next 0x00.  Its buffer holds at most one partial frame of
``MAX_ENCODED_BYTES``: a frame that grows past that is discarded as it
arrives (counted once as ``oversized``), up to its delimiter.
"""

from __future__ import annotations

from firmware_protocol.codec import Message, decode_frame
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
from firmware_protocol.schema import MAX_ENCODED_BYTES

#: counter names, in the order SPEC.md lists them.
COUNTERS: tuple[str, ...] = (
    "bytes",  # bytes fed
    "frames",  # frames decoded into messages
    "crc_errors",  # frames whose CRC did not match
    "cobs_errors",  # frames that were not valid COBS
    "oversized",  # frames longer than MAX_ENCODED_BYTES, discarded up to their delimiter
    "truncated",  # frames shorter than header + CRC (e.g. cut by a reset)
    "unknown_type",  # intact frames of a type not in the catalogue
    "bad_length",  # intact frames whose payload does not fit their layout
    "bad_version",  # intact frames of another major version
    "bad_value",  # intact frames with a group count beyond its maximum
    "resyncs",  # times a good frame followed one or more damaged ones
    "discarded_bytes",  # bytes of frames that did not decode, delimiters excluded
)

_COUNTER_OF: dict[type[ProtocolError], str] = {
    CrcError: "crc_errors",
    CobsError: "cobs_errors",
    TruncatedError: "truncated",
    LengthError: "bad_length",
    OversizedError: "oversized",
    UnknownTypeError: "unknown_type",
    VersionError: "bad_version",
    FieldValueError: "bad_value",
}

_DAMAGE = (CrcError, CobsError, OversizedError, TruncatedError)  # frames a resync recovers from


class StreamDecoder:
    """Incremental decoder of a COBS/0x00-delimited stream of frames.

    ``feed(data)`` returns the messages completed by ``data``;
    ``feed_events(data)`` returns them interleaved with the ``ProtocolError``
    of every frame that failed, in stream order (a device uses those to NAK).
    ``counters`` maps each name of ``COUNTERS`` to a count since creation or
    ``reset()``.  Empty frames (consecutive 0x00 bytes) are not errors: a
    sender may send a 0x00 to flush a receiver's partial frame.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._discarding = False  # inside an oversized frame, until the next 0x00
        self._damaged = False  # the last non-empty frame was damaged
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)

    @property
    def buffered(self) -> int:
        """Bytes held of the current partial frame (never more than MAX_ENCODED_BYTES)."""
        return len(self._buf)

    def reset(self) -> None:
        """Drop the partial frame (e.g. after a reconnect) and zero the counters."""
        self._buf.clear()
        self._discarding = False
        self._damaged = False
        self.counters = dict.fromkeys(COUNTERS, 0)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message]:
        """The messages completed by ``data``; bad frames are counted in ``counters``, never raised."""
        return [e for e in self.feed_events(data) if isinstance(e, Message)]

    def feed_events(self, data: bytes | bytearray | memoryview) -> list[Message | ProtocolError]:
        """Like ``feed``, with the error of each bad frame in place of the frame."""
        data = bytes(data)
        c = self.counters
        c["bytes"] += len(data)
        out: list[Message | ProtocolError] = []
        start = 0
        n = len(data)
        buf = self._buf
        while start < n:
            end = data.find(0, start)
            if end < 0:  # no delimiter: keep the partial frame, if it may still be valid
                tail = n - start
                if self._discarding:
                    c["discarded_bytes"] += tail
                elif len(buf) + tail > MAX_ENCODED_BYTES:
                    self._oversized(len(buf) + tail, out, until_delimiter=True)
                else:
                    buf += data[start:]
                break
            if self._discarding:
                c["discarded_bytes"] += end - start
                self._discarding = False
            else:
                if buf:
                    frame = bytes(buf) + data[start:end]
                    buf.clear()
                else:
                    frame = data[start:end]
                if len(frame) > MAX_ENCODED_BYTES:
                    self._oversized(len(frame), out, until_delimiter=False)
                elif frame:
                    out.append(self._decode(frame))
            start = end + 1
        return out

    def _oversized(self, size: int, out: list[Message | ProtocolError], *, until_delimiter: bool) -> None:
        self._buf.clear()
        self._discarding = until_delimiter  # the rest of the frame is still to come
        self._damaged = True
        self.counters["oversized"] += 1
        self.counters["discarded_bytes"] += size
        out.append(OversizedError(f"frame exceeded {MAX_ENCODED_BYTES} encoded bytes"))

    def _decode(self, frame: bytes) -> Message | ProtocolError:
        c = self.counters
        try:
            msg = decode_frame(frame)
        except ProtocolError as err:
            c["discarded_bytes"] += len(frame)
            c[_COUNTER_OF[type(err)]] += 1
            self._damaged = self._damaged or isinstance(err, _DAMAGE)
            return err
        c["frames"] += 1
        if self._damaged:
            c["resyncs"] += 1
            self._damaged = False
        return msg
