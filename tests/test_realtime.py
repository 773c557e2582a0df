"""runtime.realtime: each setting takes effect inside the block, is undone after it, and falls back
with one warning (never an exception) where the OS refuses it."""

from __future__ import annotations

import gc
import logging
import os
import struct
import sys
from pathlib import Path

import pytest

from drivers.errors import ConfigurationError
from runtime import realtime
from runtime.config import RealtimeSettings

PERIOD_NS = 1_000_000


def test_switch_interval_and_gc_are_set_inside_and_restored_after() -> None:
    before = sys.getswitchinterval()
    gc_was = gc.isenabled()
    settings = RealtimeSettings(lock_memory=False, disable_gc=True, gil_switch_us=50.0)
    with realtime.realtime_process(settings, PERIOD_NS) as applied:
        assert sys.getswitchinterval() == pytest.approx(50e-6, abs=1.5e-6)  # CPython keeps whole us
        assert not gc.isenabled()
        assert applied == ["gc off", "GIL switch 50 us"]
    assert sys.getswitchinterval() == before
    assert gc.isenabled() == gc_was


def test_refused_fifo_falls_back_with_one_warning(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def refuse(*_: object) -> None:
        raise PermissionError("Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    settings = RealtimeSettings(priority=80, lock_memory=False, disable_gc=False)
    with (
        caplog.at_level(logging.WARNING, "gazeloop.realtime"),
        realtime.realtime_process(settings, PERIOD_NS) as applied,
    ):
        assert not any(a.startswith("SCHED_FIFO") for a in applied)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "SCHED_FIFO priority 80 not available" in warnings[0]


def test_fifo_with_a_whole_period_busy_wait_warns_about_rt_throttling(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    calls: list[int] = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, policy, param: calls.append(policy))
    monkeypatch.setattr(realtime, "_rt_throttling_on", lambda: True)
    settings = RealtimeSettings(priority=10, spin_us=1000.0, lock_memory=False, disable_gc=False)
    with (
        caplog.at_level(logging.WARNING, "gazeloop.realtime"),
        realtime.realtime_process(settings, PERIOD_NS) as applied,
    ):
        assert "SCHED_FIFO 10" in applied
    assert calls[0] == os.SCHED_FIFO and len(calls) == 2  # set, then restored
    assert any("RT throttling" in r.getMessage() for r in caplog.records)


def test_unknown_cpu_falls_back_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    affinity = os.sched_getaffinity(0)
    settings = RealtimeSettings(cpu=4095, lock_memory=False, disable_gc=False)
    with (
        caplog.at_level(logging.WARNING, "gazeloop.realtime"),
        realtime.realtime_process(settings, PERIOD_NS) as applied,
    ):
        assert not any(a.startswith("CPU") for a in applied)
    assert os.sched_getaffinity(0) == affinity
    assert any("cannot pin to CPU 4095" in r.getMessage() for r in caplog.records)


def _pm_qos_now() -> int:
    """The kernel's current CPU latency limit: reading /dev/cpu_dma_latency gives it as an int32."""
    with open(realtime._PM_QOS, "rb") as f:
        return int(struct.unpack("=i", f.read(4))[0])


@pytest.mark.skipif(
    not os.access(realtime._PM_QOS, os.R_OK | os.W_OK),
    reason=f"{realtime._PM_QOS} is not readable and writable here (needs root on Linux)",
)
def test_cpu_latency_request_holds_inside_the_block_and_is_withdrawn_after() -> None:
    """The real PM QoS device: the kernel's limit is 0 inside the block and back to before after it."""
    before = _pm_qos_now()
    settings = RealtimeSettings(cpu_dma_latency_us=0, lock_memory=False, disable_gc=False)
    with realtime.realtime_process(settings, PERIOD_NS) as applied:
        assert "CPU latency 0 us" in applied
        assert _pm_qos_now() == 0
    assert _pm_qos_now() == before


def test_cpu_latency_unavailable_falls_back_with_a_warning(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(realtime, "_PM_QOS", str(tmp_path / "no-such-device"))
    settings = RealtimeSettings(cpu_dma_latency_us=0, lock_memory=False, disable_gc=False)
    with (
        caplog.at_level(logging.WARNING, "gazeloop.realtime"),
        realtime.realtime_process(settings, PERIOD_NS) as applied,
    ):
        assert not any(a.startswith("CPU latency") for a in applied)
    assert any("cannot hold" in r.getMessage() and "no-such-device" in r.getMessage() for r in caplog.records)


def test_cpu_latency_below_minus_one_is_refused() -> None:
    with pytest.raises(ConfigurationError, match="cpu_dma_latency_us = -2"):
        RealtimeSettings(cpu_dma_latency_us=-2)
