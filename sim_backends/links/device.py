"""The contract between a simulated device and the transport that serves it.

A transport (a pty, a TCP socket, the simulated USB backend) owns a clock and
moves opaque bytes; a simulated device owns the behaviour.  The device never
reads a clock and never blocks: the transport passes ``now`` (its monotonic
clock, seconds) into every call and asks ``next_event`` when to come back, so
the same device runs unchanged on every transport and under a virtual clock.

Nothing here knows the wire protocol: bytes in, bytes out.
"""

from __future__ import annotations

import importlib
from collections import deque
from collections.abc import Callable, Iterable
from typing import Protocol, runtime_checkable

DeviceFactory = Callable[[], "ByteDevice"]
"""Builds a fresh device for one session (a host connection, a USB plug-in)."""


@runtime_checkable
class ByteDevice(Protocol):
    """A simulated device seen as a full-duplex byte stream.

    Contract (every transport relies on it):

    * ``receive(data, now)``: ``data`` (non-empty) arrived from the host at
      ``now``.  Must not block; may change what ``transmit`` and
      ``next_event`` return.
    * ``transmit(now, budget)``: the bytes the device sends at ``now``,
      at most ``budget`` bytes (``budget >= 1``); ``b""`` if it has nothing.
      Bytes returned are gone from the device: the transport delivers them
      (or, if the link is down, loses them as a wire would).
    * ``next_event(now)``: the earliest time at which ``transmit`` may return
      bytes: a time ``<= now`` if it has bytes to send right now, a later
      time if it will have some then (a frame due at its frame rate), or
      ``None`` if it sends nothing until it receives something.  A device
      that answers ``<= now`` must return bytes from ``transmit(now, b)`` for
      any ``b >= 1``; the transports back off if it does not, but a device
      that breaks this wastes their time.

    ``now`` never decreases from one call to the next within one session.
    """

    def receive(self, data: bytes, now: float) -> None:
        """Accept ``data`` from the host at time ``now``."""
        ...

    def transmit(self, now: float, budget: int) -> bytes:
        """Return at most ``budget`` bytes to send at ``now`` (``b""`` if none)."""
        ...

    def next_event(self, now: float) -> float | None:
        """When ``transmit`` will next have bytes; ``<= now`` means now; ``None`` means never unprompted."""
        ...


class EchoDevice:
    """Sends back every byte it receives, ``latency_s`` after it arrived.

    ``received`` keeps every byte ever received (for tests); the echo itself
    is a FIFO, so order is preserved across chunks.
    """

    def __init__(self, latency_s: float = 0.0) -> None:
        if latency_s < 0:
            raise ValueError(f"latency_s must be >= 0, got {latency_s}")
        self.latency_s = latency_s
        self.received = bytearray()
        # (time the bytes may leave, the bytes not yet sent)
        self._queue: deque[tuple[float, bytearray]] = deque()

    def receive(self, data: bytes, now: float) -> None:
        """Queue ``data`` to be echoed at ``now + latency_s``."""
        self.received += data
        self._queue.append((now + self.latency_s, bytearray(data)))

    def transmit(self, now: float, budget: int) -> bytes:
        """Up to ``budget`` echoed bytes whose latency has elapsed."""
        out = bytearray()
        while self._queue and len(out) < budget and self._queue[0][0] <= now:
            _, chunk = self._queue[0]
            take = budget - len(out)
            out += chunk[:take]
            del chunk[:take]
            if not chunk:
                self._queue.popleft()
        return bytes(out)

    def next_event(self, now: float) -> float | None:
        """The due time of the oldest unsent bytes, or ``None`` if all were sent."""
        return self._queue[0][0] if self._queue else None


class ScriptedDevice:
    """Sends a fixed script and records what the host sends.

    ``script`` is a sequence of ``(offset_s, data)``: ``data`` becomes due at
    ``start + offset_s``, where ``start`` is the ``now`` of the first call the
    device sees unless given.  Offsets need not be sorted; equal offsets keep
    their order.  ``push`` queues more bytes later (also relative to
    ``start``).  ``received`` keeps every byte received.
    """

    def __init__(self, script: Iterable[tuple[float, bytes]] = (), *, start: float | None = None) -> None:
        self.start = start
        self.received = bytearray()
        # Stable sort: equal offsets keep their given order.
        self._due: list[tuple[float, bytearray]] = sorted(
            ((float(t), bytearray(d)) for t, d in script if d), key=lambda item: item[0]
        )

    def _anchor(self, now: float) -> float:
        if self.start is None:
            self.start = now
        return self.start

    def push(self, data: bytes, offset_s: float = 0.0) -> None:
        """Queue ``data`` due at ``start + offset_s`` (after anything due at the same time)."""
        if not data:
            return
        index = len(self._due)
        while index > 0 and self._due[index - 1][0] > offset_s:
            index -= 1
        self._due.insert(index, (offset_s, bytearray(data)))

    def receive(self, data: bytes, now: float) -> None:
        """Record ``data``; the script does not react to it."""
        self._anchor(now)
        self.received += data

    def transmit(self, now: float, budget: int) -> bytes:
        """Up to ``budget`` bytes of the script that are due at ``now``."""
        start = self._anchor(now)
        out = bytearray()
        while self._due and len(out) < budget and start + self._due[0][0] <= now:
            chunk = self._due[0][1]
            take = budget - len(out)
            out += chunk[:take]
            del chunk[:take]
            if not chunk:
                self._due.pop(0)
        return bytes(out)

    def next_event(self, now: float) -> float | None:
        """The due time of the next unsent bytes, or ``None`` when the script is done."""
        if not self._due:
            return None
        return self._anchor(now) + self._due[0][0]

    @property
    def done(self) -> bool:
        """True once every scripted and pushed byte has been sent."""
        return not self._due


def resolve_factory(spec: str) -> Callable[..., ByteDevice]:
    """Import ``"package.module:attribute"`` and return the attribute (a device factory).

    Raises ``ValueError`` for a spec without exactly one ``:``, and lets
    ``ImportError``/``AttributeError`` name what is missing.
    """
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr or ":" in attr:
        raise ValueError(f"expected 'package.module:factory', got {spec!r}")
    factory = getattr(importlib.import_module(module_name), attr)
    if not callable(factory):
        raise TypeError(f"{spec} is not callable")
    return factory
