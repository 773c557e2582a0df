"""The simulated board's output: the queues of messages towards the link, and the bytes on the wire.

``OutputQueues`` holds three queues: answers (ACK, NAK, CAPABILITIES, TIME_PONG, STATUS, in order),
FEATURE_FRAMEs and RAW_CHUNKs.  ``take(d, budget)`` gives at most ``budget`` bytes at device time ``d``;
a frame may span several calls (the link is a byte stream).  At each frame boundary the next frame is
chosen: first a due answer, then FEATURE_FRAMEs and RAW_CHUNKs, alternating when both wait.  Header time
and seq are assigned when a frame starts to leave (C3.3, C3.4), so seq has no gaps.

Bounds.  At most ``FEATURE_QUEUE`` FEATURE_FRAMEs wait: a further one drops the oldest (C7.9); a frame
that could not start before ``exposure + period`` is dropped (C7.4); both count in ``frames_dropped``.
A frame already started is always finished.  A dropped frame's REACQUIRING flags go out on the next
FEATURE_FRAME sent (C4.5).  Answers are bounded by the device, which checks ``answers_full`` before it
queues one; only heartbeats are queued regardless (``force``).

Times are device seconds, passed in; nothing here reads a clock.  The counters dict is the device's
(``frames_dropped``, ``frames_sent``, ``naks_sent`` are counted here).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.cpv_chip import pack_rows
from firmware_protocol import Message, MessageType, WindowFlags, encode

FEATURE_QUEUE = 2
ANSWER_QUEUE = 64

# Due times are compared this much later (s) so that float round trips between the transport's clock
# and the device clock never make a transport call a hair too early and find nothing.
_READY_EPSILON_S = 1e-9

_REACQUIRING = int(WindowFlags.REACQUIRING)


def microseconds(device_s: float) -> int:
    """A device time on the wire: whole microseconds, floor."""
    return math.floor(device_s * 1e6)


@dataclass
class Outgoing:
    """A message waiting to be sent: encoded (seq, header time) only when it starts to leave."""

    ready_at: float  # device time, s
    kind: MessageType
    fields: dict[str, Any]
    exposure_s: float | None = None  # FEATURE_FRAMEs: device exposure time, for the staleness rule
    period_s: float = 0.0


class OutputQueues:
    """The board's outgoing messages and the frame on the wire; see the module docstring."""

    def __init__(self, counters: dict[str, int]) -> None:
        self.answers: deque[Outgoing] = deque()
        self.features: deque[Outgoing] = deque()
        self.raw: deque[Outgoing] = deque()
        # per window: REACQUIRING of dropped frames, carried to the next FEATURE_FRAME sent (C4.5)
        self.carried_flags: list[int] = []
        self._counters = counters
        self._last_was_feature = False
        self._wire = memoryview(b"\x00")  # C6.1: one 0x00 after reset ends a receiver's partial frame
        self._seq = 0

    # ------------------------------------------------------------------ queueing

    def answers_full(self) -> bool:
        """No room for another answer: the device drops the frame it would answer (an overrun)."""
        return len(self.answers) >= ANSWER_QUEUE

    def queue_answer(
        self, d: float, kind: MessageType, fields: dict[str, Any], *, force: bool = False
    ) -> None:
        """An answer due at ``d``; dropped when the queue is full unless ``force`` (heartbeats)."""
        if self.answers_full() and not force:
            return  # callers check answers_full first; heartbeats (force) are never lost
        self.answers.append(Outgoing(d, kind, fields))

    def queue_feature(self, item: Outgoing) -> None:
        """A FEATURE_FRAME; the oldest waiting one is dropped if ``FEATURE_QUEUE`` already wait (C7.9)."""
        if len(self.features) >= FEATURE_QUEUE:
            self._drop(self.features.popleft())  # the link is behind: the oldest waiting frame (C7.9)
        self.features.append(item)

    def queue_raw(self, binary: NDArray[np.uint8], frame_id: int, ready: float) -> None:
        """RAW_CHUNKs of ``binary`` (C4.7): as many whole rows per chunk as the payload allows."""
        height, width = binary.shape
        row_bytes = (width + 7) // 8
        packed = pack_rows(binary)
        per_chunk = max(1, min(255, 245 // row_bytes))
        for first in range(0, height, per_chunk):
            rows = min(per_chunk, height - first)
            fields = {
                "frame_id": frame_id & 0xFFFFFFFF,
                "first_row": first,
                "rows": rows,
                "width_px": width,
                "data": packed[first * row_bytes : (first + rows) * row_bytes],
            }
            self.raw.append(Outgoing(ready, MessageType.RAW_CHUNK, fields))

    def end_features(self, *, flush: bool) -> None:
        """Streaming ends: waiting FEATURE_FRAMEs go before any later answer (``flush``) or are dropped."""
        if flush:
            self.answers.extend(self.features)
        else:
            self._counters["frames_dropped"] += len(self.features)
        self.features.clear()

    def ready_times(self) -> list[float]:
        """When each queue's next message is due, device s (queues that wait for nothing give none)."""
        return [q[0].ready_at for q in (self.answers, self.features, self.raw) if q]

    # ------------------------------------------------------------------ drops

    def _stale(self, item: Outgoing, d: float) -> bool:
        return item.exposure_s is not None and d > item.exposure_s + item.period_s

    def _drop_stale(self, queue: deque[Outgoing], d: float) -> None:
        while queue and self._stale(queue[0], d):
            self._drop(queue.popleft())

    def _drop(self, item: Outgoing) -> None:
        """A FEATURE_FRAME not sent (C7.9): counted, and its REACQUIRING flags carried (C4.5)."""
        self._counters["frames_dropped"] += 1
        for i, window in enumerate(item.fields["windows"][: len(self.carried_flags)]):
            self.carried_flags[i] |= window["flags"] & _REACQUIRING

    def _carry_flags(self, item: Outgoing) -> None:
        """Put the REACQUIRING flags of frames dropped since the last one sent on ``item`` (C4.5)."""
        for i, window in enumerate(item.fields["windows"][: len(self.carried_flags)]):
            window["flags"] |= self.carried_flags[i]
            self.carried_flags[i] = 0

    # ------------------------------------------------------------------ the wire

    def has_bytes(self, d: float) -> bool:
        """Whether ``take`` at ``d`` gives bytes (drops what has gone stale)."""
        return bool(self._wire) or self._ready_now(d)

    def take(self, d: float, budget: int) -> bytes:
        """At most ``budget`` bytes to send at device time ``d`` (``b""`` if nothing is due)."""
        out = bytearray()
        while len(out) < budget:
            if not self._wire and not self._start_next(d):
                break
            take = min(budget - len(out), len(self._wire))
            out += self._wire[:take]
            self._wire = self._wire[take:]
        return bytes(out)

    def _ready_now(self, d: float) -> bool:
        for queue in (self.answers, self.features, self.raw):
            self._drop_stale(queue, d)
            if queue and queue[0].ready_at <= d + _READY_EPSILON_S:
                return True
        return False

    def _start_next(self, d: float) -> bool:
        """Put the next due message on the wire; False if none is due."""
        self._drop_stale(self.answers, d)
        self._drop_stale(self.features, d)
        due = d + _READY_EPSILON_S
        item: Outgoing | None = None
        if self.answers and self.answers[0].ready_at <= due:
            item = self.answers.popleft()
        else:
            feature = bool(self.features) and self.features[0].ready_at <= due
            raw = bool(self.raw) and self.raw[0].ready_at <= due
            if feature and (not raw or not self._last_was_feature):
                item = self.features.popleft()
                self._last_was_feature = True
            elif raw:
                item = self.raw.popleft()
                self._last_was_feature = False
        if item is None:
            return False
        # Built directly, not through message(): the fields are ours and in range, and encode() still
        # packs every value with struct (which refuses anything out of range).  Saves ~40 us a frame.
        msg = Message(item.kind, item.fields, self._seq, microseconds(d))
        self._seq = (self._seq + 1) & 0xFFFF
        if item.kind == MessageType.FEATURE_FRAME:
            self._carry_flags(item)
            self._counters["frames_sent"] += 1
        elif item.kind == MessageType.NAK:
            self._counters["naks_sent"] += 1
        self._wire = memoryview(encode(msg))
        return True
