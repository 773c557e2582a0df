"""Offset and drift from ping/pong samples (SPEC.md C9.1, C9.2)."""

from __future__ import annotations

import random

import pytest

from drivers.cpv_board_clock import fit_samples
from firmware_protocol.timesync import fit_clock, sync_sample


def test_fit_recovers_offset_and_drift_despite_jitter_and_delayed_pongs() -> None:
    rng = random.Random(1)
    offset, rate = 123_456_789.0, 1 + 42e-6  # device = offset + rate * host
    samples = []
    host = 1_700_000_000_000_000
    for _ in range(64):
        host += 100_000
        up, down = 80 + rng.random() * 10, 80 + rng.random() * 10
        if rng.random() < 0.2:
            down += 5000  # a pong stuck behind other traffic
        rx = round(offset + rate * (host + up))
        tx = rx + 30
        recv = round(host + up + 30 / rate + down)
        samples.append(sync_sample(host, recv, rx, tx))
    fit = fit_clock(samples)
    assert fit.drift_ppm == pytest.approx(42, abs=0.5)
    assert fit.to_host(offset + rate * (host + 1000)) == pytest.approx(host + 1000, abs=10)
    assert fit.samples_used < 64 and fit.residual_rms_us < 10


def test_one_sample_gives_rate_one_and_no_samples_is_an_error() -> None:
    fit = fit_clock([sync_sample(1000, 1200, 5100, 5100)])
    assert fit.rate == 1 and fit.to_device(1100) == 5100
    with pytest.raises(ValueError):
        fit_clock([])


def test_a_short_burst_kept_alone_gives_an_offset_and_no_rate() -> None:
    """A quiet handshake burst, then pings delayed by a busy link: only the burst passes the filter.

    Its 3 ms span gave the driver rates 0.2-1.3 % off (frames placed tens of ms wrong a second
    later); the span of what was kept, not of everything offered, decides whether a rate is fitted.
    """
    rng = random.Random(2)
    samples = []
    for i in range(10):  # the burst: 300 us apart, 230-320 us round trips, 20 us of asymmetry
        host = 10_000_000 + 300 * i
        up = 115 + rng.random() * 45
        samples.append(
            sync_sample(host, host + 2 * up, round(host + up - 40 + rng.random() * 20), round(host + up))
        )
    for i in range(1, 21):  # 2 s of pings at 10 Hz whose pongs waited behind frames
        host = 10_000_000 + 100_000 * i
        samples.append(sync_sample(host, host + 3000, host + 1500, host + 1500))
    fit = fit_clock(samples, min_span_us=2e6)
    assert fit.rate == 1 and fit.samples_used == 10
    assert fit.to_host(12_000_000) == pytest.approx(12_000_000, abs=60)
    assert fit_samples(samples) == fit
    blind = fit_clock(samples)  # no span required: the burst's jitter becomes a rate
    assert abs(blind.to_host(12_000_000) - 12_000_000) > 300
