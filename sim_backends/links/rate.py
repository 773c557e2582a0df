"""Link bandwidth: a token bucket that keeps a served device at its wire rate.

pyserial's ``loop://`` charges ``10 / baud`` seconds per byte; the transports
here do the same with a ``RateLimiter`` per direction, so a simulated board
can never stream faster than the link it pretends to sit behind.

The bucket starts empty when first asked (a byte is on the wire only once its
transmit time has elapsed) and holds at most ``burst`` bytes, the granularity
at which a transport hands bytes over.  So in the first ``T`` seconds after
the start at most ``rate * T`` bytes pass, and in any later interval of
length ``T`` at most ``rate * T + burst``.  The default burst is one
millisecond of traffic (a full-speed USB frame), at least one byte.
"""

from __future__ import annotations

import math

USB_FULL_SPEED_RATE = 1_000_000.0
"""Bytes/s of a full-speed USB CDC or bulk link (12 Mbit/s less protocol overhead)."""

UNLIMITED_CHUNK = 65536
"""The budget an unlimited limiter grants per call (bounds one transfer's memory)."""


def uart_rate(baud: int, bits_per_char: int = 10) -> float:
    """Bytes/s of a UART at ``baud`` with ``bits_per_char`` bits per byte (8N1 is 10: start, 8 data, stop)."""
    if baud <= 0 or bits_per_char <= 0:
        raise ValueError(f"baud and bits_per_char must be positive, got {baud}, {bits_per_char}")
    return baud / bits_per_char


class RateLimiter:
    """A token bucket of ``rate`` bytes/s and capacity ``burst`` bytes.

    ``rate=None`` means unlimited: ``budget`` is always ``UNLIMITED_CHUNK``.
    Time is whatever clock the caller passes as ``now`` (seconds); it must not
    go backwards.  Not thread-safe: one limiter belongs to one transport loop.
    """

    def __init__(self, rate: float | None, *, burst: int | None = None) -> None:
        if rate is not None and not (rate > 0 and math.isfinite(rate)):
            raise ValueError(f"rate must be a positive number of bytes/s or None, got {rate}")
        self.rate = rate
        if burst is None:
            burst = UNLIMITED_CHUNK if rate is None else max(1, math.ceil(rate * 1e-3))
        if burst < 1:
            raise ValueError(f"burst must be >= 1 byte, got {burst}")
        self.burst = int(burst)
        self._tokens = 0.0
        self._last: float | None = None

    def _refill(self, now: float) -> None:
        if self._last is None:
            self._last = now  # the bucket starts empty at the first question
            return
        if now > self._last and self.rate is not None:
            self._tokens = min(float(self.burst), self._tokens + (now - self._last) * self.rate)
        self._last = max(self._last, now)

    def reset(self) -> None:
        """Forget all history: the next call starts an empty bucket (a new session)."""
        self._tokens = 0.0
        self._last = None

    def budget(self, now: float) -> int:
        """Whole bytes that may be sent at ``now`` (0 up to ``burst``)."""
        if self.rate is None:
            return self.burst
        self._refill(now)
        # The epsilon absorbs float error so n/rate seconds really buys n bytes.
        return int(self._tokens + 1e-9)

    def consume(self, n: int, now: float) -> None:
        """Charge ``n`` sent bytes; ``ValueError`` if ``n`` exceeds ``budget(now)``."""
        if n < 0:
            raise ValueError(f"cannot consume {n} bytes")
        if self.rate is None:
            if n > self.burst:
                raise ValueError(f"{n} bytes exceed the per-call chunk of {self.burst}")
            return
        available = self.budget(now)
        if n > available:
            raise ValueError(f"{n} bytes exceed the budget of {available} at t={now}")
        self._tokens = max(0.0, self._tokens - n)

    def time_until(self, n: int, now: float) -> float:
        """Seconds from ``now`` until ``budget`` reaches ``min(n, burst)`` (0 if it already has)."""
        if self.rate is None:
            return 0.0
        self._refill(now)
        deficit = min(n, self.burst) - self._tokens
        return max(0.0, deficit / self.rate)

    @property
    def wake_quantum(self) -> int:
        """Bytes worth waking up for when throttled: half the bucket, so late wake-ups lose no throughput."""
        return max(1, self.burst // 2)
