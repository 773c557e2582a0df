"""Host-side clock mapping from TIME_PING / TIME_PONG (SPEC.md §9, clauses C9.1 and C9.2).

Pure standard library, integers in, floats out.  Times are microseconds.
The fit is done on values centred on their means, because raw clock values
(~1e12 us) squared would lose the precision a microsecond-level fit needs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple


class SyncSample(NamedTuple):
    """One ping/pong exchange reduced to a midpoint pair and its round trip (C9.1)."""

    host_mid_us: float
    device_mid_us: float
    round_trip_us: float


class ClockFit(NamedTuple):
    """device_time = offset_us + rate * host_time (C9.2); ``drift_ppm`` = (rate - 1) * 1e6."""

    offset_us: float
    rate: float
    residual_rms_us: float
    samples_used: int

    @property
    def drift_ppm(self) -> float:
        return (self.rate - 1.0) * 1e6

    def to_host(self, device_time_us: float) -> float:
        """The host time of a device timestamp."""
        return (device_time_us - self.offset_us) / self.rate

    def to_device(self, host_time_us: float) -> float:
        """The device time of a host timestamp."""
        return self.offset_us + self.rate * host_time_us


def sync_sample(host_send_us: int, host_recv_us: int, device_rx_us: int, device_tx_us: int) -> SyncSample:
    """The C9.1 sample of one exchange: ping sent at ``host_send_us``, pong received at ``host_recv_us``.

    ``device_rx_us`` is the pong's ``device_rx_time_us``, ``device_tx_us`` its header time.
    """
    return SyncSample(
        (host_send_us + host_recv_us) / 2,
        (device_rx_us + device_tx_us) / 2,
        (host_recv_us - host_send_us) - (device_tx_us - device_rx_us),
    )


def fit_clock(samples: Sequence[SyncSample], *, min_span_us: float = 0.0) -> ClockFit:
    """Least-squares line ``device_mid = offset + rate * host_mid`` over ``samples`` (C9.2).

    Samples whose round trip exceeds twice the smallest are left out (a
    delayed pong has an unknown split of its delay).  The rate is fitted only
    when the samples kept span at least ``min_span_us`` of host time and are
    two or more; otherwise it is taken as 1 and only the offset is fitted: a
    rate fitted over a short span is that span's jitter divided by it (20 us
    over a 3 ms burst is 0.7 %, or 7 ms of error a second later).  Raises
    ``ValueError`` on no samples.
    """
    if not samples:
        raise ValueError("no time-sync samples")
    best = min(s.round_trip_us for s in samples)
    kept = [s for s in samples if s.round_trip_us <= 2 * max(best, 1.0)]
    n = len(kept)
    hm = sum(s.host_mid_us for s in kept) / n
    dm = sum(s.device_mid_us for s in kept) / n
    sxx = sum((s.host_mid_us - hm) ** 2 for s in kept)
    span = max(s.host_mid_us for s in kept) - min(s.host_mid_us for s in kept)
    if n < 2 or sxx == 0.0 or span < min_span_us:
        rate = 1.0
    else:
        rate = sum((s.host_mid_us - hm) * (s.device_mid_us - dm) for s in kept) / sxx
    offset = dm - rate * hm
    ss = sum((s.device_mid_us - offset - rate * s.host_mid_us) ** 2 for s in kept)
    return ClockFit(offset, rate, (ss / n) ** 0.5, n)
