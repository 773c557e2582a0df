"""Fault injection for any transport: a damaged byte stream and an unplugged link.

``FaultyDevice`` wraps a ``ByteDevice`` and damages what it sends to the host
(the device -> host stream; what the host sends passes untouched), at seeded
rates, at two levels:

* frame level: a *frame* is a run of bytes ending in ``delimiter`` (0x00 by
  default, the one protocol fact used here).  A frame may be dropped whole,
  truncated (a random part of its end is lost, the delimiter is kept, so the
  receiver sees a short frame), duplicated (sent twice in a row) or delayed
  (held ``delay_s`` before it may leave; the stream keeps its order, as a
  serial link does, so what follows waits behind it);
* byte level, applied after the frame level to every byte on the wire,
  delimiters included: ``byte_drop`` loses a byte, ``corrupt`` flips one
  random bit of it, ``byte_duplicate`` repeats it.

Each probability is per frame or per byte, independent of the others.
Determinism: for a seed, a configuration and the inner device's byte stream
the output is the same however the stream is chunked (each frame draws five
numbers, each byte four, from generators spawned from ``SeedSequence(seed)``).
With every frame-level rate at zero the stream is not split into frames at
all, so a device without delimiters passes through with no added latency.

``LinkSchedule`` says when the link is up; the pty and TCP servers and the
simulated USB device consult it ("unplug the cable from t=2 to t=3").
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from sim_backends.links.device import ByteDevice

_FRAME_DRAWS = 5  # drop, duplicate, truncate, truncation point, delay
_BYTE_DRAWS = 4  # drop, corrupt, bit to flip, duplicate


@dataclass
class FaultCounts:
    """What a ``FaultyDevice`` did so far (frames only counted in frame mode)."""

    frames_in: int = 0
    frames_dropped: int = 0
    frames_truncated: int = 0
    frames_duplicated: int = 0
    frames_delayed: int = 0
    bytes_in: int = 0
    bytes_dropped: int = 0
    bytes_corrupted: int = 0
    bytes_duplicated: int = 0
    bytes_out: int = 0


def _probability(name: str, value: float) -> float:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
    return float(value)


class FaultyDevice:
    """A ``ByteDevice`` whose device -> host stream is damaged at seeded rates.

    ``drop``, ``truncate``, ``duplicate``, ``delay`` are per-frame
    probabilities; ``delay_s`` is how long a delayed frame is held (with
    ``delay=1`` it is a constant extra latency).  ``corrupt``,
    ``byte_drop``, ``byte_duplicate`` are per-byte probabilities.
    ``max_frame`` bounds the bytes buffered while waiting for a delimiter;
    a longer run is passed on as it is (with byte faults only), so a stream
    of garbage cannot grow memory.  ``counts`` tells what was done.

    ``transmit`` honours its budget: bytes the faults add (duplicates) wait
    for a later call rather than exceed it.
    """

    def __init__(
        self,
        inner: ByteDevice,
        seed: int,
        *,
        drop: float = 0.0,
        corrupt: float = 0.0,
        duplicate: float = 0.0,
        delay_s: float = 0.0,
        truncate: float = 0.0,
        delay: float = 0.0,
        byte_drop: float = 0.0,
        byte_duplicate: float = 0.0,
        delimiter: bytes = b"\x00",
        max_frame: int = 65536,
    ) -> None:
        if len(delimiter) != 1:
            raise ValueError(f"delimiter must be one byte, got {delimiter!r}")
        if delay_s < 0:
            raise ValueError(f"delay_s must be >= 0, got {delay_s}")
        if max_frame < 1:
            raise ValueError(f"max_frame must be >= 1, got {max_frame}")
        self.inner = inner
        self.drop = _probability("drop", drop)
        self.truncate = _probability("truncate", truncate)
        self.duplicate = _probability("duplicate", duplicate)
        self.delay = _probability("delay", delay)
        self.delay_s = float(delay_s)
        self.corrupt = _probability("corrupt", corrupt)
        self.byte_drop = _probability("byte_drop", byte_drop)
        self.byte_duplicate = _probability("byte_duplicate", byte_duplicate)
        self.delimiter = bytes(delimiter)
        self.max_frame = int(max_frame)
        self.counts = FaultCounts()
        # One generator per level, so enabling byte faults does not change
        # which frames are dropped for the same seed.
        frame_seq, byte_seq = np.random.SeedSequence(seed).spawn(2)
        self._frame_rng = np.random.Generator(np.random.PCG64(frame_seq))
        self._byte_rng = np.random.Generator(np.random.PCG64(byte_seq))
        self._framed = any(p > 0 for p in (self.drop, self.truncate, self.duplicate, self.delay))
        self._byte_faults = any(p > 0 for p in (self.corrupt, self.byte_drop, self.byte_duplicate))
        self._partial = bytearray()  # the start of a frame whose delimiter has not come yet
        # (earliest time the bytes may leave, bytes); FIFO, times non-decreasing.
        self._queue: deque[tuple[float, bytearray]] = deque()
        self._last_ready = -math.inf

    # -- ByteDevice ---------------------------------------------------------

    def receive(self, data: bytes, now: float) -> None:
        """Pass host bytes to the inner device unchanged."""
        self.inner.receive(data, now)

    def transmit(self, now: float, budget: int) -> bytes:
        """Up to ``budget`` damaged bytes that may leave at ``now``."""
        # Pull from the inner device until enough is ready; the cap stops an
        # endless source whose every frame is dropped from looping forever.
        cap = 16 * max(budget, self.max_frame)
        pulled = 0
        while self._ready_bytes(now) < budget and pulled < cap:
            chunk = self.inner.transmit(now, max(budget, 1))
            if not chunk:
                break
            pulled += len(chunk)
            self._ingest(chunk, now)
        out = bytearray()
        while self._queue and len(out) < budget and self._queue[0][0] <= now:
            _, data = self._queue[0]
            take = budget - len(out)
            out += data[:take]
            del data[:take]
            if not data:
                self._queue.popleft()
        self.counts.bytes_out += len(out)
        return bytes(out)

    def next_event(self, now: float) -> float | None:
        """The earlier of the queued bytes' release time and the inner device's next event."""
        inner = self.inner.next_event(now)
        if self._queue:
            head = self._queue[0][0]
            return head if inner is None else min(head, inner)
        return inner

    # -- internals ----------------------------------------------------------

    def _ready_bytes(self, now: float) -> int:
        total = 0
        for ready, data in self._queue:
            if ready > now:
                break
            total += len(data)
        return total

    def _ingest(self, chunk: bytes, now: float) -> None:
        self.counts.bytes_in += len(chunk)
        if not self._framed:
            self._emit(bytes(chunk), now, delayed=False)
            return
        self._partial += chunk
        delim = self.delimiter[0]
        while True:
            end = self._partial.find(delim)
            if end < 0:
                break
            frame = bytes(self._partial[: end + 1])
            del self._partial[: end + 1]
            self._frame(frame, now)
        if len(self._partial) > self.max_frame:
            # No delimiter in sight: not a frame, pass it on as it is.
            self._emit(bytes(self._partial), now, delayed=False)
            self._partial.clear()

    def _frame(self, frame: bytes, now: float) -> None:
        c = self.counts
        c.frames_in += 1
        u = self._frame_rng.random(_FRAME_DRAWS)
        if u[0] < self.drop:
            c.frames_dropped += 1
            return
        body = frame[:-1]
        if u[2] < self.truncate and body:
            # Keep 0 .. len-1 bytes of the body, then the delimiter.
            keep = min(int(u[3] * len(body)), len(body) - 1)
            frame = body[:keep] + self.delimiter
            c.frames_truncated += 1
        delayed = u[4] < self.delay
        if delayed:
            c.frames_delayed += 1
        copies = 1
        if u[1] < self.duplicate:
            c.frames_duplicated += 1
            copies = 2
        self._emit(frame * copies, now, delayed=delayed)

    def _emit(self, data: bytes, now: float, *, delayed: bool) -> None:
        if self._byte_faults and data:
            data = self._damage_bytes(data)
        if not data:
            return
        ready = now + self.delay_s if delayed else now
        # Order is kept: nothing may overtake a delayed frame.
        ready = max(ready, self._last_ready)
        self._last_ready = ready
        if self._queue and self._queue[-1][0] == ready:
            self._queue[-1][1].extend(data)
        else:
            self._queue.append((ready, bytearray(data)))

    def _damage_bytes(self, data: bytes) -> bytes:
        c = self.counts
        raw = np.frombuffer(data, dtype=np.uint8)
        u = self._byte_rng.random((len(raw), _BYTE_DRAWS))
        keep = u[:, 0] >= self.byte_drop
        flip = (u[:, 1] < self.corrupt) & keep
        bits = np.minimum((u[:, 2] * 8).astype(np.uint8), 7)
        damaged = raw ^ np.where(flip, np.left_shift(np.uint8(1), bits), 0).astype(np.uint8)
        repeat = np.where(keep, np.where(u[:, 3] < self.byte_duplicate, 2, 1), 0)
        c.bytes_dropped += int(np.count_nonzero(~keep))
        c.bytes_corrupted += int(np.count_nonzero(flip))
        c.bytes_duplicated += int(np.count_nonzero(repeat == 2))
        return np.repeat(damaged, repeat).tobytes()


class LinkSchedule:
    """When a link is up, in the serving transport's clock; thread-safe.

    Built from outages ``(start, end)`` (``end`` may be ``math.inf``), from a
    seeded random plan (``LinkSchedule.random``), or changed while running
    with ``unplug``/``replug`` from any thread: a transport that
    ``subscribe``\\ d is woken at once, so a test can pull the cable and put
    it back without waiting for a poll.

    Outage intervals are half-open: the link is down for
    ``start <= now < end``.
    """

    def __init__(self, outages: Iterable[tuple[float, float]] = ()) -> None:
        self._lock = threading.Lock()
        self._outages: list[tuple[float, float]] = []
        self._listeners: list[Callable[[], None]] = []
        for start, end in outages:
            self._add(float(start), float(end))

    @classmethod
    def random(
        cls, seed: int, *, start: float, horizon_s: float, mean_up_s: float, mean_down_s: float
    ) -> LinkSchedule:
        """Exponentially distributed up and down spells from ``start`` for ``horizon_s`` seconds (seeded)."""
        if mean_up_s <= 0 or mean_down_s <= 0 or horizon_s < 0:
            raise ValueError("mean_up_s and mean_down_s must be > 0 and horizon_s >= 0")
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))
        outages = []
        t = start
        while True:
            t += float(rng.exponential(mean_up_s))
            if t >= start + horizon_s:
                break
            down = float(rng.exponential(mean_down_s))
            outages.append((t, t + down))
            t += down
        return cls(outages)

    def _add(self, start: float, end: float) -> None:
        if not end > start:
            raise ValueError(f"an outage must end after it starts, got ({start}, {end})")
        merged: list[tuple[float, float]] = []
        for s, e in sorted([*self._outages, (start, end)]):
            if merged and s <= merged[-1][1]:  # overlapping or touching: one outage
                merged[-1] = (merged[-1][0], max(e, merged[-1][1]))
            else:
                merged.append((s, e))
        self._outages = merged

    def _notify(self) -> None:
        for callback in list(self._listeners):
            callback()

    def outages(self) -> list[tuple[float, float]]:
        """The outages, sorted and merged."""
        with self._lock:
            return list(self._outages)

    def link_up(self, now: float) -> bool:
        """True unless ``now`` falls in an outage."""
        with self._lock:
            return not any(s <= now < e for s, e in self._outages)

    def next_change(self, now: float) -> float | None:
        """The first time after ``now`` at which ``link_up`` changes, or ``None``."""
        with self._lock:
            for s, e in self._outages:
                if s > now:
                    return s
                if s <= now < e:
                    return e if math.isfinite(e) else None
            return None

    def unplug(self, now: float, duration_s: float | None = None) -> None:
        """Take the link down from ``now`` for ``duration_s`` (``None``: until ``replug``)."""
        end = math.inf if duration_s is None else now + duration_s
        with self._lock:
            self._add(now, end)
        self._notify()

    def replug(self, now: float) -> None:
        """End any outage in progress at ``now`` (later planned outages stay)."""
        with self._lock:
            kept = []
            for s, e in self._outages:
                if s <= now < e:
                    if s < now:
                        kept.append((s, now))
                else:
                    kept.append((s, e))
            self._outages = kept
        self._notify()

    def subscribe(self, callback: Callable[[], None]) -> Callable[[], None]:
        """Call ``callback`` (from the changing thread) after each change; returns the unsubscriber."""
        with self._lock:
            self._listeners.append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._listeners:
                    self._listeners.remove(callback)

        return unsubscribe
