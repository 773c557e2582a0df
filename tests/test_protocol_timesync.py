"""Offset and drift from ping/pong samples (SPEC.md C9.1, C9.2)."""

from __future__ import annotations

import random

import pytest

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
