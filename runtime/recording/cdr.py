"""Hand-packed CDR (little-endian, XCDR1) for the messages a recording writes every cycle.

Each encoder packs one message type with ``struct`` formats laid out once, padding included,
because a frame id or a joint name list is the same in every message of a topic: ~1-2 us a
message against ~11 us for ``rosbags``' generic serialiser.  ``rosbags`` serialises the rare
ones (logs, diagnostics) and, in the tests, every type, byte for byte against these.

CDR rules used: a 4-byte encapsulation header (``00 01 00 00``, CDR little-endian); every
primitive aligned to its size, counted from the end of that header; a string is a uint32 byte
count including its NUL, the bytes and the NUL; a sequence is a uint32 element count and the
elements; a fixed array is its elements alone.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

from drivers.types import (
    AxisState,
    BoardRequest,
    FeatureFrame,
    HeadState,
    Moments,
    TargetTruth,
    WindowFeatures,
    WindowFlags,
)

ENCAPSULATION = b"\x00\x01\x00\x00"
_SIZES = {"?": 1, "B": 1, "I": 4, "i": 4, "q": 8, "Q": 8, "d": 8}
_NO_FRONTIER = (-1, -1, -1, -1)
_UNKNOWN_VARIANCE = 1e6  # a covariance entry for what the estimate does not know (m^2 or rad^2)


def layout(offset: int, codes: str) -> tuple[struct.Struct, int]:
    """A little-endian ``struct`` for the primitive ``codes`` starting at CDR ``offset``, padding
    each to its alignment, and the offset after the last."""
    fmt = "<"
    for code in codes:
        size = _SIZES[code]
        pad = -offset % size
        fmt += "x" * pad + code
        offset += pad + size
    return struct.Struct(fmt), offset


def cdr_string(text: str) -> bytes:
    data = text.encode("utf-8") + b"\x00"
    return struct.pack("<I", len(data)) + data


def stamp(seconds: float) -> tuple[int, int]:
    """``builtin_interfaces/Time`` (sec, nanosec) of a time in seconds, to the nearest ns."""
    sec, nanosec = divmod(round(seconds * 1e9), 1_000_000_000)
    return sec, nanosec


class _Header:
    """The ``std_msgs/Header`` of a topic with a fixed ``frame_id``: bytes before the body, and the
    CDR offset the body starts at."""

    _STAMP = struct.Struct("<iI")

    def __init__(self, frame_id: str) -> None:
        self._frame = cdr_string(frame_id)
        self.end = 8 + len(self._frame)

    def pack(self, seconds: float) -> bytes:
        return ENCAPSULATION + self._STAMP.pack(*stamp(seconds)) + self._frame


class FeatureFrameEncoder:
    """``gazeloop_msgs/msg/FeatureFrame``."""

    def __init__(self, frame_id: str) -> None:
        self.header = _Header(frame_id)
        self._body, end = layout(self.header.end, "Q?qdI")
        # Window is 72 bytes from an 8-aligned start, so every element after the first is aligned too
        self._pad = b"\x00" * (-end % 8)
        self._window, _ = layout(0, "qqqqqqI?iiii")

    def encode(self, time: float, cycle: int, frame: FeatureFrame | None) -> bytes:
        if frame is None:
            return self.header.pack(time) + self._body.pack(cycle, False, 0, 0.0, 0)
        parts = [
            self.header.pack(time),
            self._body.pack(cycle, True, frame.frame_id, frame.exposure_time, len(frame.windows)),
        ]
        if frame.windows:
            parts.append(self._pad)
        for w in frame.windows:
            parts.append(
                self._window.pack(
                    *w.moments, int(w.flags), w.frontier is not None, *(w.frontier or _NO_FRONTIER)
                )
            )
        return b"".join(parts)


class HeadStateEncoder:
    """``gazeloop_msgs/msg/HeadState``."""

    def __init__(self, frame_id: str) -> None:
        self.header = _Header(frame_id)
        self._body, self._end = layout(self.header.end, "Qddddd?")

    def encode(self, time: float, cycle: int, s: HeadState) -> bytes:
        fault = s.fault
        body = self._body.pack(
            cycle,
            s.stamp,
            s.pan.position,
            s.pan.velocity,
            s.tilt.position,
            s.tilt.velocity,
            fault is not None,
        )
        return self.header.pack(time) + body + b"\x00" * (-self._end % 4) + cdr_string(fault or "")


class BoardRequestEncoder:
    """``gazeloop_msgs/msg/BoardRequest``."""

    def __init__(self, frame_id: str) -> None:
        self.header = _Header(frame_id)
        self._body, _ = layout(self.header.end, "Q??" + "d" * 8 + "B")

    def encode(self, time: float, cycle: int, request: BoardRequest) -> bytes:
        mask = request.mask
        if mask is None:
            body = self._body.pack(cycle, request.reacquire, False, *(0.0,) * 8, 0)
        else:
            body = self._body.pack(
                cycle, request.reacquire, True, *mask.epipole, *mask.line1, *mask.line2, mask.dilation_px
            )
        return self.header.pack(time) + body


class JointStateEncoder:
    """``sensor_msgs/msg/JointState`` of a fixed list of joints: positions, velocities (optional),
    no efforts."""

    def __init__(self, frame_id: str, names: Sequence[str]) -> None:
        self.header = _Header(frame_id)
        self.n = len(names)
        names_cdr = struct.pack("<I", self.n)
        offset = self.header.end
        offset += -offset % 4
        pad_names = b"\x00" * (-self.header.end % 4)
        offset += 4
        for name in names:
            pad = b"\x00" * (-offset % 4)
            entry = cdr_string(name)
            names_cdr += pad + entry
            offset += len(pad) + len(entry)
        self._names = pad_names + names_cdr
        self._offset = offset

    def encode(self, time: float, positions: Sequence[float], velocities: Sequence[float] = ()) -> bytes:
        codes = "I" + "d" * self.n + "I" + "d" * len(velocities) + "I"
        body, _ = _cached_layout(self._offset, codes)
        return (
            self.header.pack(time)
            + self._names
            + body.pack(self.n, *positions, len(velocities), *velocities, 0)
        )


_LAYOUTS: dict[tuple[int, str], tuple[struct.Struct, int]] = {}


def _cached_layout(offset: int, codes: str) -> tuple[struct.Struct, int]:
    key = (offset, codes)
    found = _LAYOUTS.get(key)
    if found is None:
        found = _LAYOUTS[key] = layout(offset, codes)
    return found


class CycleTimingEncoder:
    """``gazeloop_msgs/msg/CycleTiming``."""

    def __init__(self, frame_id: str) -> None:
        self.header = _Header(frame_id)
        self._body, _ = layout(self.header.end, "Qqqq?")

    def encode(self, time: float, cycle: int, lateness: int, compute: int, total: int, missed: bool) -> bytes:
        return self.header.pack(time) + self._body.pack(cycle, lateness, compute, total, missed)


class TargetTruthEncoder:
    """``gazeloop_msgs/msg/TargetTruth``."""

    def __init__(self, frame_id: str) -> None:
        self.header = _Header(frame_id)
        self._body, _ = layout(self.header.end, "d" * 9)

    def encode(self, time: float, truth: TargetTruth) -> bytes:
        return self.header.pack(time) + self._body.pack(time, *truth.position, *truth.axis, *truth.semi_axes)


class TargetEstimateEncoder:
    """``gazeloop_msgs/msg/TargetEstimate``."""

    def __init__(self, frame_id: str) -> None:
        self.header = _Header(frame_id)
        self._body, _ = layout(self.header.end, "Q" + "d" * 15 + "I" + "d" * 4 + "?" + "d" * 13)

    def encode(
        self,
        cycle: int,
        estimate: Sequence[float],
        filtered: Sequence[float],
        samples: int,
        centroids: Sequence[float],
        covariance: Sequence[float] | None,
    ) -> bytes:
        """``estimate``: time, position (3), ray gap, semi-axes (2), axis (3) as the digest packs
        them; ``filtered``: axis (3), semi-axes (2); ``covariance``: time, position (3), the 3 x 3
        position covariance row-major (9), or None."""
        cov = (0.0,) * 13 if covariance is None else covariance
        return self.header.pack(estimate[0]) + self._body.pack(
            cycle, *estimate, *filtered, samples, *centroids, covariance is not None, *cov
        )


class PoseEncoder:
    """``geometry_msgs/msg/PoseStamped``, or with ``covariance=True``
    ``geometry_msgs/msg/PoseWithCovarianceStamped``: a position and the rotation that takes the
    x axis onto a symmetry axis (Foxglove draws a pose as an arrow along x)."""

    def __init__(self, frame_id: str, *, covariance: bool) -> None:
        self.header = _Header(frame_id)
        self.covariance = covariance
        self._body, _ = layout(self.header.end, "d" * (7 + (36 if covariance else 0)))

    def encode(
        self,
        time: float,
        position: Sequence[float],
        axis: Sequence[float],
        position_covariance: Sequence[float] | None = None,
    ) -> bytes:
        values = [*position, *x_onto(axis)]
        if self.covariance:
            cov = [0.0] * 36
            for i in range(3):
                cov[7 * (i + 3)] = _UNKNOWN_VARIANCE  # orientation: not estimated as a covariance
                for j in range(3):
                    if position_covariance is None:
                        cov[6 * i + j] = _UNKNOWN_VARIANCE if i == j else 0.0
                    else:
                        cov[6 * i + j] = position_covariance[3 * i + j]
            values += cov
        return self.header.pack(time) + self._body.pack(*values)


def x_onto(axis: Sequence[float]) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of the shortest rotation taking (1, 0, 0) onto unit ``axis``."""
    ax, ay, az = axis
    w = 1.0 + ax
    if w < 1e-9:  # axis = -x: half a turn about z
        return (0.0, 0.0, 1.0, 0.0)
    x, y, z = 0.0, -az, ay
    norm = math.sqrt(w * w + y * y + z * z)
    return (x / norm, y / norm, z / norm, w / norm)


# ---- decoding what the encoders above wrote (a replay reads its inputs back exactly)


def _body_start(data: bytes) -> int:
    """CDR offset of the body after a ``std_msgs/Header`` (its frame id's length decides); the
    bytes of CDR offset ``k`` are at ``4 + k`` of a message, after the encapsulation header."""
    (length,) = struct.unpack_from("<I", data, 4 + 8)
    return 8 + 4 + length


def decode_feature_frame(data: bytes) -> tuple[int, FeatureFrame | None]:
    """(cycle, frame or None) of a ``gazeloop_msgs/msg/FeatureFrame``."""
    start = _body_start(data)
    body, end = _cached_layout(start, "Q?qdI")
    cycle, present, frame_id, exposure, n = body.unpack_from(data, 4 + start)
    if not present:
        return cycle, None
    window, _ = _cached_layout(0, "qqqqqqI?iiii")
    at = 4 + end + (-end % 8)
    windows = []
    for _ in range(n):
        m00, m10, m01, m20, m11, m02, flags, has_frontier, *frontier = window.unpack_from(data, at)
        at += window.size
        windows.append(
            WindowFeatures(
                Moments(m00, m10, m01, m20, m11, m02),
                WindowFlags(flags),
                (frontier[0], frontier[1], frontier[2], frontier[3]) if has_frontier else None,
            )
        )
    return cycle, FeatureFrame(frame_id, exposure, tuple(windows))


def decode_head_state(data: bytes) -> tuple[int, HeadState]:
    """(cycle, state) of a ``gazeloop_msgs/msg/HeadState``."""
    start = _body_start(data)
    body, end = _cached_layout(start, "Qddddd?I")
    cycle, stamp, pp, pv, tp, tv, has_fault, length = body.unpack_from(data, 4 + start)
    at = 4 + end
    fault = data[at : at + length - 1].decode("utf-8") if has_fault else None
    return cycle, HeadState(stamp, AxisState(pp, pv), AxisState(tp, tv), fault)


def decode_target_truth(data: bytes) -> tuple[float, TargetTruth]:
    """(time, truth) of a ``gazeloop_msgs/msg/TargetTruth``."""
    start = _body_start(data)
    body, _ = _cached_layout(start, "d" * 9)
    v = body.unpack_from(data, 4 + start)
    return v[0], TargetTruth((v[1], v[2], v[3]), (v[4], v[5], v[6]), (v[7], v[8]))


def decode_target_estimate(data: bytes) -> tuple[int, tuple[float, ...]]:
    """(cycle, the 10 numbers the digest packs: time, position, ray gap, semi-axes, axis in camera 1)
    of a ``gazeloop_msgs/msg/TargetEstimate``."""
    start = _body_start(data)
    body, _ = _cached_layout(start, "Q" + "d" * 10)
    cycle, *values = body.unpack_from(data, 4 + start)
    return cycle, tuple(values)


def decode_cycle_timing(data: bytes) -> tuple[int, int, int, int, bool]:
    """(cycle, lateness, compute, cycle ns, missed) of a ``gazeloop_msgs/msg/CycleTiming``."""
    start = _body_start(data)
    body, _ = _cached_layout(start, "Qqqq?")
    return body.unpack_from(data, 4 + start)  # type: ignore[return-value]
