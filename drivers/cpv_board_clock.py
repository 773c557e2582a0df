"""The CPV board driver's clock tracking: the device-to-host clock fit of one session's TIME_PONGs.

``ClockTracker.add`` takes a TIME_PONG with the host time it arrived (us, ``time.monotonic``) and gives
the fit over the last ``SYNC_WINDOW`` samples (SPEC.md §9), or None when the pong is no sample (a pong
of another ping, or a round trip that is nonsense).  The fit (``fit_samples``) is offset-only until the
samples its round-trip filter keeps span ``DRIFT_MIN_SPAN_S``; after that, offset and drift.  Nothing
here reads a clock or sends a ping: the driver does both.
"""

from __future__ import annotations

from collections import deque

from firmware_protocol import ClockFit, Message, fit_clock, sync_sample
from firmware_protocol.timesync import SyncSample

SYNC_WINDOW = 64
"""Samples the running clock fit uses (SPEC.md §9)."""
DRIFT_MIN_SPAN_S = 2.0
"""The fit estimates drift only once its samples span this long; before, offset only."""


def fit_samples(samples: list[SyncSample]) -> ClockFit:
    """The driver's clock fit: offset only until the samples the fit keeps span ``DRIFT_MIN_SPAN_S``."""
    return fit_clock(samples, min_span_us=DRIFT_MIN_SPAN_S * 1e6)


class ClockTracker:
    """The sync samples of one session and the fit they give."""

    def __init__(self) -> None:
        self.samples: deque[SyncSample] = deque(maxlen=SYNC_WINDOW)

    def add(self, pong: Message, t3: int) -> ClockFit | None:
        """The fit with TIME_PONG ``pong``, received at host time ``t3`` (us); None if it is no sample."""
        sample = sync_sample(pong["host_time_us"], t3, pong["device_rx_time_us"], pong.device_time_us)
        if sample.round_trip_us < 0 or sample.round_trip_us > 1e6:
            return None  # a pong of another ping, or nonsense: not a sample
        self.samples.append(sample)
        return fit_samples(list(self.samples))
