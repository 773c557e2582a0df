"""The CAN head on SocketCAN: the lab's usual interface.  Where the kernel has no SocketCAN (this
project's CI machine: no vcan module, AF_CAN refused) the end-to-end test is skipped, visibly, and
what a user there gets is checked instead: one line naming the bus, no traceback.  (The
end-to-end test has not run on the CI machine for that reason.)"""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Iterator
from dataclasses import replace

import canopen
import pytest

from drivers.cia402.address import open_bus, parse_can_address
from drivers.cia402.head import open_can_head
from drivers.cia402.settings import CanHeadConfig, CanSettings
from drivers.errors import BackendUnavailableError, DeviceNotFoundError
from drivers.registry import parse_address
from drivers.types import HeadSetpoint
from sim_backends.cia402 import AxisPhysics, DriveRack
from tests.sim_contexts import mock_context

VCAN = "vcan0"


def _socketcan_state() -> str | None:
    """None when vcan0 is usable, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as err:
        return f"the kernel refuses AF_CAN sockets ({err.strerror}): no SocketCAN on this machine"
    if not os.path.exists(f"/sys/class/net/{VCAN}"):
        return f"no {VCAN} interface (modprobe vcan; ip link add {VCAN} type vcan; ip link set up {VCAN})"
    return None


NO_SOCKETCAN = _socketcan_state()


@pytest.fixture(autouse=True)
def quick_rack_close(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(canopen.Network, "NOTIFIER_CYCLE", 0.05)


@pytest.mark.skipif(NO_SOCKETCAN is None, reason=f"{VCAN} exists here: the end-to-end test runs instead")
def test_without_socketcan_opening_the_bus_is_one_clear_error() -> None:
    with pytest.raises((BackendUnavailableError, DeviceNotFoundError)) as info:
        open_bus(parse_can_address(parse_address(f"can://socketcan/{VCAN}")))
    text = str(info.value)
    assert text.startswith(f"CAN bus can://socketcan/{VCAN}: ") and "\n" not in text


@pytest.fixture
def drives() -> Iterator[DriveRack]:
    with DriveRack({1: AxisPhysics(), 2: AxisPhysics()}, interface="socketcan", channel=VCAN) as rack:
        yield rack


@pytest.mark.skipif(NO_SOCKETCAN is not None, reason=f"SocketCAN end to end: {NO_SOCKETCAN}")
def test_the_head_follows_a_sine_over_vcan(drives: DriveRack) -> None:
    config = CanHeadConfig(can=CanSettings(heartbeat_timeout_s=1.0))
    context = replace(mock_context("left"), settings=config, shared={})
    head = open_can_head(parse_address(f"can://socketcan/{VCAN}"), context)
    try:
        head.configure()
        head.activate()
        period = context.period
        start = time.monotonic()
        for k in range(200):
            t = k * period
            time.sleep(max(0.0, start + t - time.monotonic()))  # real time: the drives are on a real bus
            state = head.read(t, period)
            assert state.fault is None
            head.write(t, period, HeadSetpoint(0.05 * math.sin(2 * math.pi * t), 0.0))
        assert head.counters()["tpdos"] > 0
    finally:
        head.close()
