"""The ByteDevice test doubles and the link bandwidth model, in virtual time."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_backends.links import ByteDevice, EchoDevice, RateLimiter, ScriptedDevice, uart_rate
from sim_backends.links.device import resolve_factory
from sim_backends.links.rate import UNLIMITED_CHUNK, USB_FULL_SPEED_RATE


def test_doubles_satisfy_the_protocol() -> None:
    assert isinstance(EchoDevice(), ByteDevice)
    assert isinstance(ScriptedDevice(), ByteDevice)


def test_echo_keeps_order_respects_budget_and_latency() -> None:
    dev = EchoDevice(latency_s=0.01)
    assert dev.next_event(0.0) is None
    dev.receive(b"abc", 0.0)
    dev.receive(b"defg", 0.005)
    assert dev.next_event(0.0) == pytest.approx(0.01)
    assert dev.transmit(0.009, 100) == b""  # latency not yet elapsed
    assert dev.transmit(0.010, 2) == b"ab"  # budget honoured
    assert dev.transmit(0.010, 100) == b"c"  # the second chunk is not due yet
    assert dev.next_event(0.010) == pytest.approx(0.015)
    assert dev.transmit(0.02, 100) == b"defg"
    assert dev.next_event(0.02) is None
    assert dev.received == b"abcdefg"


def test_scripted_device_sends_at_offsets_from_its_first_call() -> None:
    dev = ScriptedDevice([(0.5, b"late"), (0.0, b"first"), (0.5, b"!")])
    assert dev.next_event(10.0) == 10.0  # anchored at the first call
    assert dev.transmit(10.0, 3) == b"fir"
    assert dev.transmit(10.0, 100) == b"st"
    assert dev.next_event(10.0) == 10.5
    dev.push(b"pushed", 0.25)
    assert dev.transmit(10.3, 100) == b"pushed"
    assert dev.transmit(10.5, 100) == b"late!"  # equal offsets keep their order
    assert dev.done and dev.next_event(11.0) is None
    dev.receive(b"hi", 11.0)
    assert dev.received == b"hi"


def test_resolve_factory() -> None:
    assert resolve_factory("sim_backends.links.device:EchoDevice") is EchoDevice
    with pytest.raises(ValueError, match=r"package\.module:factory"):
        resolve_factory("sim_backends.links.device.EchoDevice")
    with pytest.raises(AttributeError):
        resolve_factory("sim_backends.links.device:NoSuchThing")


def test_rate_presets() -> None:
    assert uart_rate(115200) == 11520.0
    assert uart_rate(9600, bits_per_char=11) == pytest.approx(872.7, abs=0.1)
    assert RateLimiter(USB_FULL_SPEED_RATE).burst == 1000  # one full-speed frame (1 ms)
    assert RateLimiter(uart_rate(115200)).burst == 12
    with pytest.raises(ValueError):
        uart_rate(0)
    with pytest.raises(ValueError):
        RateLimiter(0.0)


def test_bucket_starts_empty_fills_at_rate_and_caps_at_burst() -> None:
    lim = RateLimiter(1000.0, burst=10)
    assert lim.budget(5.0) == 0  # the first question starts an empty bucket
    assert lim.budget(5.004) == 4
    lim.consume(4, 5.004)
    assert lim.budget(5.004) == 0
    assert lim.time_until(3, 5.004) == pytest.approx(0.003)
    assert lim.budget(5.004 + lim.time_until(3, 5.004)) == 3  # time_until is enough, not just close
    assert lim.budget(100.0) == 10  # capped
    assert lim.time_until(50, 100.0) == 0.0  # asks are capped at burst too
    with pytest.raises(ValueError, match="exceed"):
        lim.consume(11, 100.0)
    lim.reset()
    assert lim.budget(200.0) == 0


def test_unlimited_limiter_grants_a_chunk_per_call() -> None:
    lim = RateLimiter(None)
    assert lim.budget(0.0) == UNLIMITED_CHUNK
    lim.consume(UNLIMITED_CHUNK, 0.0)
    assert lim.budget(0.0) == UNLIMITED_CHUNK
    assert lim.time_until(10**9, 0.0) == 0.0


@settings(max_examples=200, deadline=None)
@given(
    rate=st.floats(10.0, 1e6),
    burst=st.integers(1, 5000),
    steps=st.lists(st.tuples(st.floats(0.0, 0.01), st.floats(0.0, 1.0)), min_size=1, max_size=60),
)
def test_never_more_than_rate_times_elapsed(
    rate: float, burst: int, steps: list[tuple[float, float]]
) -> None:
    """Whatever the caller does, bytes granted by t are at most rate * (t - start) (pyserial's bound)."""
    lim = RateLimiter(rate, burst=burst)
    start = now = 1.0
    lim.budget(now)
    total = 0
    for dt, fraction in steps:
        now += dt
        take = math.floor(lim.budget(now) * fraction)
        lim.consume(take, now)
        total += take
        assert total <= rate * (now - start) + 1e-6
