"""Cia402Head end to end: python-can's virtual bus, the simulated CiA 402 drives of sim_backends.cia402.

The test is the scheduler: cycle k runs at t = k * period, every head reads, then every head
writes.  After the writes the test waits (a bounded poll) until the drives' TPDOs answering that
cycle's SYNC have reached the head's reader thread, as they would within the period on a real bus.

The drives' heartbeats run on real time while the test's time runs as fast as the drives answer
(about twice real time here), so the heartbeat timeout below has a wide margin over the producer
period.
"""

from __future__ import annotations

import logging
import math
import re
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import replace

import canopen
import pytest

from drivers.cia402.bus import SharedBus
from drivers.cia402.head import Cia402Head, open_can_head
from drivers.cia402.settings import CanHeadConfig, CanSettings, Cia402AxisSettings
from drivers.errors import ConfigurationError, DeviceNotFoundError, LinkBrokenError
from drivers.registry import DeviceContext, open_head, parse_address
from drivers.types import AxisLimits, HeadSetpoint, HeadState
from sim_backends.cia402 import AxisPhysics, DriveRack, PowerState
from tests.sim_contexts import mock_context

PERIOD = 0.001
# One head per bus at 1 kHz is 70.6 % worst case with 100 ms heartbeats (test_cia402_busload); with
# the 10 ms heartbeats used here, 71.8 %.
CAN = CanSettings(heartbeat_producer_ms=10, heartbeat_timeout_s=0.5, max_bus_load=0.75, sdo_timeout_s=0.5)
LEFT = CanHeadConfig(can=CAN)
RIGHT = CanHeadConfig(can=CAN, pan=Cia402AxisSettings(node_id=3), tilt=Cia402AxisSettings(node_id=4))
TPDO_WAIT_S = 2.0


@pytest.fixture
def channel() -> str:
    return f"gazeloop-cia402-{uuid.uuid4().hex}"


def context(view: str, config: CanHeadConfig, shared: dict | None = None) -> DeviceContext:
    return replace(mock_context(view), settings=config, shared={} if shared is None else shared)


@pytest.fixture(autouse=True)
def quick_rack_close(monkeypatch: pytest.MonkeyPatch) -> None:
    """The rack's canopen notifier checks for its stop once per NOTIFIER_CYCLE (1 s): make it 50 ms."""
    monkeypatch.setattr(canopen.Network, "NOTIFIER_CYCLE", 0.05)


@pytest.fixture
def rack(channel: str) -> Iterator[DriveRack]:
    physics = {1: AxisPhysics(initial_position_rad=0.1), 2: AxisPhysics(initial_position_rad=-0.05)}
    with DriveRack(physics, interface="virtual", channel=channel) as drives:
        yield drives


@pytest.fixture(params=[False, True], ids=["velocity-from-positions", "velocity-pdo"])
def head(rack: DriveRack, channel: str, request: pytest.FixtureRequest) -> Iterator[Cia402Head]:
    """The left head, configured and active; velocity from position differences, or from TPDO2."""
    config = replace(LEFT, can=replace(CAN, velocity_pdo=request.param))
    device = open_can_head(parse_address(f"can://virtual/{channel}"), context("left", config))
    try:
        device.configure()
        device.activate()
        yield device
    finally:
        device.close()


def wait_until(predicate: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.0002)
    return True


def answered(head: Cia402Head, before: int) -> bool:
    """Whether both drives of ``head`` answered the last SYNC (received ``before`` TPDOs until then).

    While the head is active frames are received only when the bus is polled (the loop's read
    does it); the test polls here, as the next read would.
    """
    head._bus.poll()
    return head.counters()["tpdos_received"] >= before + 2 * (1 + head.config.can.velocity_pdo)


class Loop:
    """Cycles of the scheduler's read and write phases over some heads, test time k * PERIOD."""

    def __init__(self, *heads: Cia402Head) -> None:
        self.heads = heads
        self.k = 0

    def cycle(self, setpoint: Callable[[float], HeadSetpoint], *, wait: bool = True) -> list[HeadState]:
        t = self.k * PERIOD
        states = [h.read(t, PERIOD) for h in self.heads]
        before = [h.counters()["tpdos_received"] for h in self.heads]
        for h in self.heads:
            h.write(t, PERIOD, setpoint(t))
        if wait:  # each drive answers each SYNC with TPDO1 (and TPDO2 with can.velocity_pdo)
            wait_until(
                lambda: all(answered(h, n) for h, n in zip(self.heads, before, strict=True)), TPDO_WAIT_S
            )
        self.k += 1
        return states

    def until_fault(
        self, setpoint: Callable[[float], HeadSetpoint], cycles: int, **kwargs: bool
    ) -> HeadState:
        for _ in range(cycles):
            (state,) = self.cycle(setpoint, **kwargs)
            if state.fault is not None:
                return state
        pytest.fail(f"no fault within {cycles} cycles")


def hold(head: Cia402Head) -> Callable[[float], HeadSetpoint]:
    """The setpoint of a head that stays where it was at activation."""
    pan, tilt = head.pan.position, head.tilt.position
    return lambda t: HeadSetpoint(pan, tilt)


def test_configure_writes_and_reads_back_then_activates(rack: DriveRack, head: Cia402Head) -> None:
    for node_id in (1, 2):
        drive = rack[node_id]
        assert drive.nmt_state == "OPERATIONAL" and drive.state is PowerState.OPERATION_ENABLED
        values = {index: drive.node.get_data(index, 0) for index in (0x6060, 0x1017, 0x605A)}
        assert values == {
            0x6060: b"\x08",
            0x1017: (10).to_bytes(2, "little"),
            0x605A: (2).to_bytes(2, "little"),
        }
        assert drive.node.get_data(0x60C2, 2) == (-3).to_bytes(1, "little", signed=True)
    # The target was set to the actual position before enabling: no jump.
    assert head.pan.position == pytest.approx(0.1, abs=1e-4)
    assert head.tilt.position == pytest.approx(-0.05, abs=1e-4)


def test_a_sine_is_followed_and_stamped_with_its_sync(rack: DriveRack, head: Cia402Head) -> None:
    def sine(t: float) -> HeadSetpoint:
        return HeadSetpoint(
            0.1 + 0.2 * math.sin(2 * math.pi * 2 * t), -0.05 + 0.1 * math.sin(2 * math.pi * 3 * t)
        )

    loop = Loop(head)
    states = [loop.cycle(sine)[0] for _ in range(400)]
    assert states[0].stamp == 0.0  # before any TPDO: the read's time, the activation position
    assert states[0].pan.position == pytest.approx(0.1, abs=1e-4)
    worst = 0.0
    for k, state in enumerate(states[1:], start=1):
        assert state.fault is None
        assert state.stamp == pytest.approx((k - 1) * PERIOD, abs=1e-12)  # the SYNC of the cycle before
        # the position sampled at a SYNC is where the drive got with the target of the SYNC before
        wanted = sine(state.stamp - PERIOD)
        error = max(abs(state.pan.position - wanted.pan), abs(state.tilt.position - wanted.tilt))
        # The pan sine starts at 2.5 rad/s: the drive's 1000 rad/s^2 limit takes 2.5 ms to get there.
        assert error < 5e-3
        if k > 50:
            worst = max(worst, error)
        if k > 100:
            # The drive's velocity comes from count differences at its 8 kHz servo rate (one count
            # per step is 0.38 rad/s), low-pass filtered: good to a few tenths of a rad/s.
            velocity = 0.2 * 2 * math.pi * 2 * math.cos(2 * math.pi * 2 * state.stamp)
            assert state.pan.velocity == pytest.approx(velocity, abs=0.3)
    assert worst < 1e-3  # rad: a few tens of counts
    assert head.pan.position == pytest.approx(rack[1].position_rad, abs=2e-3)
    counters = head.counters()
    assert counters["setpoints"] == counters["bus_syncs"] == 400
    assert counters["missing_tpdos"] == counters["superseded_tpdos"] == counters["faults"] == 0
    head.deactivate()
    assert rack[1].state is PowerState.SWITCH_ON_DISABLED and rack[2].state is PowerState.SWITCH_ON_DISABLED
    assert wait_until(lambda: rack[1].nmt_state == rack[2].nmt_state == "PRE-OPERATIONAL", 2.0)
    head.deactivate()  # a no-op now
    head.activate()  # and back: operational, enabled, where the axes stopped
    assert rack[1].nmt_state == "OPERATIONAL" and rack[1].state is PowerState.OPERATION_ENABLED
    again = hold(head)
    for _ in range(10):
        assert loop.cycle(again)[0].fault is None


def test_activation_resets_a_drive_fault_and_forgets_what_came_before(rack: DriveRack, channel: str) -> None:
    rack[2].emit_emcy(0x2310, fault=True)
    assert wait_until(lambda: rack[2].state is PowerState.FAULT, 2.0)
    head = open_can_head(parse_address(f"can://virtual/{channel}"), context("left", LEFT))
    try:
        head.configure()
        head.activate()
        assert rack[2].state is PowerState.OPERATION_ENABLED
        loop = Loop(head)
        still = hold(head)
        for _ in range(5):
            assert loop.cycle(still)[0].fault is None
    finally:
        head.close()


def test_nan_and_out_of_limit_setpoints_never_reach_the_wire(rack: DriveRack, head: Cia402Head) -> None:
    loop = Loop(head)
    start = hold(head)
    for _ in range(5):
        loop.cycle(start)
    (state,) = loop.cycle(lambda t: HeadSetpoint(math.nan, math.inf))
    for _ in range(20):
        (state,) = loop.cycle(lambda t: HeadSetpoint(0.1, 7.0))  # tilt far beyond its 0.5 rad limit
    assert state.fault is None
    assert state.pan.position == pytest.approx(0.1, abs=1e-4)  # held through the NaN
    assert head.counters()["refused_setpoints"] == 2
    assert head.counters()["clamped_setpoints"] == 20
    assert rack[2].node.get_data(0x607A, 0) == (10431).to_bytes(4, "little", signed=True)  # 0.5 rad, rounded


def test_heartbeat_loss_is_a_fault_within_the_timeout(rack: DriveRack, head: Cia402Head) -> None:
    loop = Loop(head)
    still = hold(head)
    for _ in range(50):
        assert loop.cycle(still)[0].fault is None
    rack[2].update_faults(heartbeat_lost=True)
    lost_at = loop.k * PERIOD
    state = loop.until_fault(still, 1000)
    assert state.fault is not None and state.fault.startswith("left tilt (node 2): no heartbeat for ")
    assert "can.heartbeat_timeout_s = 0.5 s" in state.fault
    # Within the timeout, give or take the heartbeat period and the frames still in flight at the loss.
    assert loop.k * PERIOD - lost_at <= 0.5 + 0.01 + 0.05
    assert head.read(loop.k * PERIOD, PERIOD).fault == state.fault  # latched


def test_an_emcy_is_a_fault_with_its_decoded_meaning(rack: DriveRack, head: Cia402Head) -> None:
    loop = Loop(head)
    still = hold(head)
    for _ in range(10):
        loop.cycle(still)
    rack[1].emit_emcy(0x8611, b"\x01\x02", fault=True)
    state = loop.until_fault(still, 200)
    assert state.fault == (
        "left pan (node 1): EMCY 0x8611 following error [monitoring],"
        " error register 0x21 (generic, device profile specific), manufacturer data 01 02 00 00 00"
    )
    assert head.counters()["emcys"] == 1


def test_a_drive_leaving_operation_enabled_is_a_fault(rack: DriveRack, head: Cia402Head) -> None:
    loop = Loop(head)
    still = hold(head)
    loop.cycle(still)
    # A quick stop behind the head's back (another master, the drive's own stop input).
    rack[2].node.set_data(0x6040, 0, (0x0002).to_bytes(2, "little"))
    state = loop.until_fault(still, 50)
    assert state.fault is not None
    assert re.fullmatch(
        r"left tilt \(node 2\): the drive left 'operation enabled'"
        r" for '(quick stop active|switch on disabled)' \(statusword 0x[0-9A-F]{4}\)",
        state.fault,
    )


def test_lost_tpdos_are_counted_and_fault_after_the_timeout(rack: DriveRack, head: Cia402Head) -> None:
    loop = Loop(head)
    still = hold(head)
    for _ in range(5):
        loop.cycle(still)
    rack[1].update_faults(tpdo_drop_probability=1.0)
    state = loop.until_fault(still, 50, wait=False)
    # first the axis whose TPDOs are dropped; without waiting for TPDOs (wait=False) the tilt's
    # last one may be missing in the same read too, and is then named after it
    assert state.fault is not None and state.fault.startswith(
        "left pan (node 1): no position (TPDO1) for the last 6 SYNCs (can.tpdo_timeout_cycles = 5)"
    )
    assert head.counters()["missing_tpdos"] >= 5
    assert head.counters()["faults"] == 1


def test_both_axes_silent_in_one_read_are_named_in_one_fault(rack: DriveRack, head: Cia402Head) -> None:
    """A drives' process that dies silences both axes at once: the fault names both, once each."""
    loop = Loop(head)
    still = hold(head)
    for _ in range(5):
        loop.cycle(still)
    for node in (1, 2):
        rack[node].update_faults(tpdo_drop_probability=1.0)
    fault = loop.until_fault(still, 50, wait=False).fault
    assert fault is not None
    assert fault.startswith("left pan (node 1): no position (TPDO1)") and fault.count("left pan") == 1
    assert "; left tilt (node 2): no position (TPDO1)" in fault and fault.count("left tilt") == 1
    for _ in range(3):  # latched: later reads repeat it, they add nothing
        (state,) = loop.cycle(still, wait=False)
        assert state.fault == fault


def test_a_vanished_bus_is_a_link_broken_error_and_cleanup_still_works(head: Cia402Head) -> None:
    loop = Loop(head)
    still = hold(head)
    loop.cycle(still)
    bus = head._bus.bus
    assert bus is not None
    bus.shutdown()  # the adapter is unplugged
    with pytest.raises(LinkBrokenError) as info:
        head.write(loop.k * PERIOD, PERIOD, still(0.0))
    assert "\n" not in str(info.value)
    with pytest.raises(LinkBrokenError, match="broke"):  # the read's poll meets the dead bus
        head.read(loop.k * PERIOD, PERIOD)
    assert head._bus.error is not None
    head.deactivate()  # does not raise on a broken link
    head.close()
    head.close()  # idempotent


def test_two_heads_share_one_bus_and_one_sync_per_cycle(
    channel: str, caplog: pytest.LogCaptureFixture
) -> None:
    shared: dict = {}
    address = parse_address(f"can://virtual/{channel}")
    overload = replace(CAN, allow_overload=True)
    with DriveRack([1, 2, 3, 4], interface="virtual", channel=channel) as rack:
        left = open_can_head(address, context("left", replace(LEFT, can=overload), shared))
        right = open_can_head(address, context("right", replace(RIGHT, can=overload), shared))
        try:
            (bus,) = shared.values()
            assert isinstance(bus, SharedBus)
            with caplog.at_level(logging.WARNING, logger="drivers.cia402.head"):
                for h in (left, right):
                    h.configure()
            assert "100.1% of 1000 kbit/s" in caplog.text and "allowed by can.allow_overload" in caplog.text
            for h in (left, right):
                h.activate()
            loop = Loop(left, right)
            still = lambda t: HeadSetpoint(0.0, 0.0)  # noqa: E731
            for _ in range(50):
                assert all(state.fault is None for state in loop.cycle(still))
            assert left.counters()["bus_syncs"] == 50
            assert [rack[n].sync_count for n in (1, 2, 3, 4)] == [50] * 4
            left.close()
            assert bus.bus is not None  # the right head still uses it
            loop = Loop(right)
            loop.k = 50
            for _ in range(5):
                assert loop.cycle(still)[0].fault is None
        finally:
            left.close()
            right.close()
        assert bus.bus is None  # the last head shut it down


def test_configure_refuses_a_bus_over_its_load_limit_before_any_io(channel: str) -> None:
    with_velocity = CanHeadConfig(can=replace(CanSettings(), velocity_pdo=True))  # 70.6 % at 1 kHz
    head = open_can_head(parse_address(f"can://virtual/{channel}"), context("left", with_velocity))
    try:
        with pytest.raises(
            ConfigurationError, match=r"70\.6% of 1000 kbit/s.*exceeds can\.max_bus_load = 70%"
        ):
            head.configure()
    finally:
        head.close()


def test_configure_without_drives_is_device_not_found(channel: str) -> None:
    quick = CanHeadConfig(can=replace(CAN, sdo_timeout_s=0.05))
    head = open_can_head(parse_address(f"can://virtual/{channel}"), context("left", quick))
    try:
        with pytest.raises(
            DeviceNotFoundError, match=r"^left pan \(node 1\): no drive answers on can://virtual/"
        ):
            head.configure()
    finally:
        head.close()


def test_configure_lists_every_value_read_back_wrong(rack: DriveRack, channel: str) -> None:
    # Drives that store something else than they were sent (here: report it so).
    rack[1].node.add_read_callback(lambda index, subindex, od: 999 if index == 0x6065 else None)
    rack[2].node.add_read_callback(lambda index, subindex, od: 1 if index == 0x607F else None)
    head = open_can_head(parse_address(f"can://virtual/{channel}"), context("left", LEFT))
    try:
        with pytest.raises(ConfigurationError) as info:
            head.configure()
    finally:
        head.close()
    text = str(info.value)
    assert "read back 2 values other than written" in text
    assert "left pan (node 1) 0x6065:00 following error window: expected 1044, read 999" in text
    assert "left tilt (node 2) 0x607F:00 max profile velocity: expected 208608, read 1" in text


def test_factory_checks(channel: str) -> None:
    address = parse_address(f"can://virtual/{channel}")
    shared: dict = {}
    open_can_head(address, context("left", LEFT, shared))
    with pytest.raises(ConfigurationError, match="node id 1 of can head right is taken"):
        open_can_head(address, context("right", LEFT, shared))
    with pytest.raises(ConfigurationError, match="with different options"):
        open_can_head(
            parse_address(f"can://virtual/{channel}?bitrate=500000"), context("right", RIGHT, shared)
        )
    slow = replace(LEFT, pan=Cia402AxisSettings(node_id=1, max_velocity_rad_s=5.0))
    with pytest.raises(
        ConfigurationError, match=r"left: pan\.max_velocity_rad_s = 5 is below the rig's pan limit 6"
    ):
        open_can_head(address, context("left", slow))
    with pytest.raises(ConfigurationError, match=r"^right: tilt\.node_id"):
        open_can_head(address, context("right", replace(RIGHT, tilt=Cia402AxisSettings(node_id=3))))
    with pytest.raises(ConfigurationError, match="need a CanHeadConfig, got dict"):
        open_can_head(address, context("left", {"pan": {}}))  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match="interpolation period"):
        open_can_head(address, replace(context("left", LEFT), period=1 / 3000))


def test_the_registry_line_for_the_lead(monkeypatch: pytest.MonkeyPatch, channel: str) -> None:
    head = open_head(f"can://virtual/{channel}", context("left", LEFT))
    assert isinstance(head, Cia402Head) and head.limits == (AxisLimits(-0.5, 0.5, 6.0, 300.0),) * 2
    head.close()
