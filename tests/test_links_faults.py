"""FaultyDevice: the rates are right statistically, deterministic per seed; LinkSchedule's timetable."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_backends.links import EchoDevice, FaultyDevice, LinkSchedule, ScriptedDevice

N_FRAMES = 20_000


def frames(n: int = N_FRAMES) -> bytes:
    """``n`` distinct frames ``[i, i >> 8, 1..6, 0]``: 9 bytes each, the id in the first two bytes."""
    out = bytearray()
    for i in range(n):
        out += bytes([i & 0xFF or 1, (i >> 8) & 0xFF or 1, 1, 2, 3, 4, 5, 6, 0])
    return bytes(out)


def drain(dev: FaultyDevice, budget: int = 4096, now: float = 0.0) -> bytes:
    """Everything ``dev`` sends at ``now``, asserting the budget is honoured on every call."""
    out = bytearray()
    while True:
        chunk = dev.transmit(now, budget)
        assert len(chunk) <= budget
        if not chunk:
            return bytes(out)
        out += chunk


def within(count: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    """``count`` is a plausible Binomial(n, p) draw (within ``sigmas`` standard deviations)."""
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


def split_frames(data: bytes) -> list[bytes]:
    parts = data.split(b"\x00")
    assert parts[-1] == b""
    return parts[:-1]


def test_no_faults_is_the_identity_and_adds_no_latency() -> None:
    stream = frames(500) + b"tail without delimiter"
    dev = FaultyDevice(ScriptedDevice([(0.0, stream)]), seed=1)
    assert drain(dev, budget=100) == stream


@pytest.mark.parametrize("p", [0.05, 0.3])
def test_frame_drop_rate(p: float) -> None:
    dev = FaultyDevice(ScriptedDevice([(0.0, frames())]), seed=7, drop=p)
    out = split_frames(drain(dev))
    assert dev.counts.frames_in == N_FRAMES
    assert len(out) == N_FRAMES - dev.counts.frames_dropped
    assert within(dev.counts.frames_dropped, N_FRAMES, p)
    assert all(len(f) == 8 for f in out)  # dropped whole, the others intact


def test_frame_duplicate_and_truncate_rates() -> None:
    dev = FaultyDevice(ScriptedDevice([(0.0, frames())]), seed=3, duplicate=0.1, truncate=0.2)
    out = split_frames(drain(dev, budget=5))  # a small budget: duplicates must wait, not overflow it
    c = dev.counts
    assert within(c.frames_duplicated, N_FRAMES, 0.1)
    assert within(c.frames_truncated, N_FRAMES, 0.2)
    assert len(out) == N_FRAMES + c.frames_duplicated
    short = [f for f in out if len(f) < 8]
    # A truncated frame that was also duplicated appears short twice.
    assert len(short) >= c.frames_truncated
    # What is left of a truncated frame is a prefix of it.
    assert all(f[2:] == bytes([1, 2, 3, 4, 5, 6])[: max(0, len(f) - 2)] for f in short)


def test_byte_corruption_flips_one_bit_at_the_rate() -> None:
    stream = frames()
    p = 0.01
    dev = FaultyDevice(ScriptedDevice([(0.0, stream)]), seed=11, corrupt=p)
    out = drain(dev)
    assert len(out) == len(stream)
    diff = np.frombuffer(out, np.uint8) ^ np.frombuffer(stream, np.uint8)
    changed = diff[diff != 0]
    assert len(changed) == dev.counts.bytes_corrupted
    assert within(len(changed), len(stream), p)
    assert set(np.unique(changed).tolist()) <= {1, 2, 4, 8, 16, 32, 64, 128}  # exactly one bit each


def test_byte_drop_and_duplicate_rates() -> None:
    stream = frames()
    dev = FaultyDevice(ScriptedDevice([(0.0, stream)]), seed=5, byte_drop=0.02, byte_duplicate=0.03)
    out = drain(dev)
    c = dev.counts
    assert within(c.bytes_dropped, len(stream), 0.02)
    # Only kept bytes can be repeated.
    assert within(c.bytes_duplicated, len(stream) - c.bytes_dropped, 0.03)
    assert len(out) == len(stream) - c.bytes_dropped + c.bytes_duplicated == c.bytes_out


def faulty(seed: int) -> FaultyDevice:
    return FaultyDevice(
        ScriptedDevice([(0.0, frames(3000))]),
        seed,
        drop=0.1,
        duplicate=0.1,
        truncate=0.1,
        corrupt=0.01,
        byte_drop=0.01,
        byte_duplicate=0.01,
    )


def test_deterministic_per_seed_and_independent_of_chunking() -> None:
    reference = drain(faulty(42), budget=4096)
    assert drain(faulty(42), budget=4096) == reference
    assert drain(faulty(42), budget=7) == reference  # chunking does not change the draws
    assert drain(faulty(43), budget=4096) != reference


def test_enabling_byte_faults_keeps_the_frame_level_draws() -> None:
    only_frames = FaultyDevice(ScriptedDevice([(0.0, frames(2000))]), 9, drop=0.2)
    both = FaultyDevice(ScriptedDevice([(0.0, frames(2000))]), 9, drop=0.2, corrupt=0.05)
    drain(only_frames), drain(both)
    assert only_frames.counts.frames_dropped == both.counts.frames_dropped


def test_delayed_frame_holds_back_the_stream_in_order() -> None:
    inner = ScriptedDevice([(0.0, b"A\x00"), (0.1, b"B\x00")], start=0.0)
    dev = FaultyDevice(inner, seed=0, delay=1.0, delay_s=0.5)
    assert dev.transmit(0.0, 100) == b""
    assert dev.next_event(0.0) == pytest.approx(0.1)  # B is due from the inner device before A may leave
    assert dev.transmit(0.1, 100) == b""
    assert dev.next_event(0.2) == pytest.approx(0.5)  # A leaves after its delay
    assert dev.transmit(0.5, 100) == b"A\x00"
    assert dev.transmit(0.55, 100) == b""
    assert dev.transmit(0.6, 100) == b"B\x00"
    assert dev.counts.frames_delayed == 2


def test_receive_passes_through_and_an_undelimited_run_is_bounded() -> None:
    echo = EchoDevice()
    dev = FaultyDevice(echo, seed=0, drop=0.5, max_frame=16)
    dev.receive(b"x" * 40, 0.0)
    assert echo.received == b"x" * 40
    out = drain(dev)
    assert out == b"x" * 40  # no delimiter: passed on once past max_frame, never dropped as a frame


def test_invalid_parameters() -> None:
    with pytest.raises(ValueError, match="probability"):
        FaultyDevice(EchoDevice(), 0, drop=1.5)
    with pytest.raises(ValueError, match="one byte"):
        FaultyDevice(EchoDevice(), 0, delimiter=b"")


def test_link_schedule_outages() -> None:
    link = LinkSchedule([(2.0, 3.0), (2.5, 4.0), (10.0, 11.0)])
    assert link.outages() == [(2.0, 4.0), (10.0, 11.0)]  # merged
    assert link.link_up(1.9) and not link.link_up(2.0) and not link.link_up(3.9) and link.link_up(4.0)
    assert link.next_change(0.0) == 2.0
    assert link.next_change(2.5) == 4.0
    assert link.next_change(11.0) is None


def test_link_schedule_unplug_replug_notify() -> None:
    link = LinkSchedule()
    calls: list[int] = []
    unsubscribe = link.subscribe(lambda: calls.append(1))
    link.unplug(5.0)
    assert not link.link_up(1e9) and link.next_change(6.0) is None
    link.replug(7.0)
    assert link.link_up(7.0) and not link.link_up(6.0)
    link.unplug(8.0, duration_s=0.5)
    assert link.next_change(8.1) == pytest.approx(8.5)
    assert len(calls) == 3
    unsubscribe()
    link.replug(8.2)
    assert len(calls) == 3


def test_random_link_schedule_is_seeded() -> None:
    a = LinkSchedule.random(1, start=0.0, horizon_s=100.0, mean_up_s=5.0, mean_down_s=1.0)
    b = LinkSchedule.random(1, start=0.0, horizon_s=100.0, mean_up_s=5.0, mean_down_s=1.0)
    c = LinkSchedule.random(2, start=0.0, horizon_s=100.0, mean_up_s=5.0, mean_down_s=1.0)
    assert a.outages() == b.outages() != c.outages()
    down = sum(e - s for s, e in a.outages())
    assert 0 < down < 100
