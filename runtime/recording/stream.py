"""The byte stream from the loop to the recording's writer process.

A stream is a sequence of records, each ``uint8 kind, uint32 length, payload`` (little-endian).
Kinds:

* ``H`` header, JSON: ``{"views": [...], "rate_hz": ...}``, first and once.
* ``C`` a cycle: its canonical bytes (``runtime.record``, the digest's form).
* ``X`` the cycle's estimate beyond the canonical bytes (``EXTRA``), after its ``C``.
* ``T`` a cycle's timing (``TIMING``): index, lateness, compute and cycle ns, missed.
* ``Q`` a ground-truth answer (``TRUTH``): time, position, axis, semi-axes.
* ``E`` an event, JSON: ``{"time", "level", "name", "msg"}`` (levels as rcl_interfaces/Log).
* ``D`` counters, JSON: ``{"time", "counters": {device: {name: value}}}``.
* ``M`` metadata, JSON: ``{"name", "data": {str: str}}``.
* ``A`` an attachment: uint16 name length, name, uint16 media-type length, media type, data.
* ``S`` the run's summary, JSON, last.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from typing import Any, NamedTuple

from drivers.types import (
    AxisState,
    BoardRequest,
    EpipolarMask,
    FeatureFrame,
    HeadSetpoint,
    HeadState,
    Moments,
    WindowFeatures,
    WindowFlags,
)
from runtime.record import NO_FRONTIER

READY = "ready"
"""The line the writer prints on its standard output once it can take records."""
_RECORD = struct.Struct("<BI")
EXTRA = struct.Struct("<5dI4dB13d")  # filtered axis (3), semi-axes (2), samples, centroids (4), covariance
TIMING = struct.Struct("<qqqq?")
TRUTH = struct.Struct("<9d")
_CYCLE = struct.Struct("<qd")
_FRAME = struct.Struct("<qdH")
_WINDOW = struct.Struct("<6qI4i")
_VIEW_OUT = struct.Struct("<5d2dB")
_MASK = struct.Struct("<8dB")
_ESTIMATE = struct.Struct("<10d")


def record(kind: bytes, payload: bytes) -> bytes:
    """One framed record."""
    return _RECORD.pack(kind[0], len(payload)) + payload


def json_record(kind: bytes, value: Any) -> bytes:
    return record(kind, json.dumps(value, separators=(",", ":")).encode())


def attachment_record(name: str, media_type: str, data: bytes) -> bytes:
    n, m = name.encode(), media_type.encode()
    return record(b"A", struct.pack("<H", len(n)) + n + struct.pack("<H", len(m)) + m + data)


def parse_attachment(payload: bytes) -> tuple[str, str, bytes]:
    (n,) = struct.unpack_from("<H", payload)
    name = payload[2 : 2 + n].decode()
    (m,) = struct.unpack_from("<H", payload, 2 + n)
    media = payload[4 + n : 4 + n + m].decode()
    return name, media, payload[4 + n + m :]


class Records:
    """Splits a byte stream that arrives in pieces into ``(kind, payload)`` records."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> Iterator[tuple[str, bytes]]:
        buffer = self._buffer
        buffer += data
        start = 0
        while len(buffer) - start >= _RECORD.size:
            kind, length = _RECORD.unpack_from(buffer, start)
            end = start + _RECORD.size + length
            if end > len(buffer):
                break
            yield chr(kind), bytes(buffer[start + _RECORD.size : end])
            start = end
        del buffer[:start]

    @property
    def pending(self) -> int:
        """Bytes of an unfinished record (a stream that ended mid-record lost them)."""
        return len(self._buffer)


class ViewCycle(NamedTuple):
    frame: FeatureFrame | None
    head: HeadState
    setpoint: HeadSetpoint
    request: BoardRequest


class CycleRecord(NamedTuple):
    """A cycle unpacked from its canonical bytes; ``estimate`` holds the 10 numbers the digest
    packs (time, position, ray gap, semi-axes, axis in camera 1) or is None."""

    index: int
    time: float
    views: tuple[ViewCycle, ...]
    estimate: tuple[float, ...] | None


def unpack_cycle(data: bytes, n_views: int) -> CycleRecord:
    """The inverse of ``runtime.record.pack_cycle`` (heads' faults are not in it: None)."""
    index, time = _CYCLE.unpack_from(data)
    at = _CYCLE.size
    views = []
    for _ in range(n_views):
        frame = None
        if data[at]:
            frame_id, exposure, n = _FRAME.unpack_from(data, at + 1)
            at += 1 + _FRAME.size
            windows = []
            for _ in range(n):
                *m, flags, f0, f1, f2, f3 = _WINDOW.unpack_from(data, at)
                at += _WINDOW.size
                frontier = (f0, f1, f2, f3)
                windows.append(
                    WindowFeatures(
                        Moments(*m), WindowFlags(flags), None if frontier == NO_FRONTIER else frontier
                    )
                )
            frame = FeatureFrame(frame_id, exposure, tuple(windows))
        else:
            at += 1
        stamp, pp, pv, tp, tv, sp, st, reacquire = _VIEW_OUT.unpack_from(data, at)
        at += _VIEW_OUT.size
        mask = None
        if data[at]:
            e0, e1, a1, b1, c1, a2, b2, c2, dilation = _MASK.unpack_from(data, at + 1)
            mask = EpipolarMask((e0, e1), (a1, b1, c1), (a2, b2, c2), dilation)
            at += 1 + _MASK.size
        else:
            at += 1
        head = HeadState(stamp, AxisState(pp, pv), AxisState(tp, tv))
        views.append(ViewCycle(frame, head, HeadSetpoint(sp, st), BoardRequest(bool(reacquire), mask)))
    estimate = _ESTIMATE.unpack_from(data, at + 1) if data[at] else None
    return CycleRecord(index, time, tuple(views), estimate)
