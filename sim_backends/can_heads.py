"""``sim+can://head/<view>``: the mock rig's head as two simulated CiA 402 drives behind the real driver.

The head the loop talks to is ``drivers.cia402.head.Cia402Head``, the driver a lab uses with
real drives; on the other end of its bus a ``DriveRack`` (``sim_backends.cia402``) simulates the
head's pan and tilt drives (CANopen: SDO, NMT, heartbeat, PDOs, the CiA 402 state machine, CSP
on SYNC over the axis physics).  The bus is a ``DirectLink``: the drives handle each frame
inside the driver's ``send``, in the loop's thread, so a SYNC's TPDOs are waiting when the
next cycle reads (no thread between loop and drives to fight for the GIL).  Each head has a
bus of its own, as each head of the lab rig has: at 1 kHz one head's traffic is 52 % of a
1 Mbit/s bus, two heads would be 98 % (``drivers.cia402.busload``).

The simulated camera sees through the drives: each drive reports its position after every
SYNC (``SimDrive.on_sync``), and the view's ``SimView.follow`` source answers the boards'
``angles_at(exposure)`` from those samples.  A drive computes a SYNC's period of motion on
receiving it, so its sample after SYNC ``k`` is the position at the end of that period:
loop time ``t_k + T``, where ``t_k`` is the cycle that sent SYNC ``k`` (recorded by
``SyncTimes`` when the head writes).

Settings: ``context.settings`` is the rig's ``CanHeadConfig`` (bus watchdogs, each axis'
node id, encoder scale, direction, zero offset); the axis physics are the ``[sim]`` table's
``pan_drive``/``tilt_drive`` (``context.shared["sim.settings"]``), their encoder scale the
rig's.  The drives' heartbeats come from their own threads in real time, so these heads
need the real-time clock (a rig asking for a virtual one is refused when it is loaded,
its ``BackendSpec.realtime_only``): a virtual run faster than real time would see
heartbeats late and fault.
"""

from __future__ import annotations

import bisect
import itertools
import os
from collections import deque
from dataclasses import replace
from typing import Any

from drivers.cia402.address import parse_can_address
from drivers.cia402.bus import SharedBus, shared_bus_key
from drivers.cia402.head import Cia402Head, open_can_head
from drivers.cia402.settings import CanHeadConfig, Cia402AxisSettings
from drivers.errors import ConfigurationError
from drivers.interfaces import PanTiltHead
from drivers.registry import DeviceAddress, DeviceContext, parse_address
from drivers.types import AxisLimits, HeadSetpoint, HeadState
from sim_backends.cia402 import AxisPhysics, DriveRack
from sim_backends.cia402.direct_link import DirectLink
from sim_backends.devices import WORLD_KEY, SimView
from sim_backends.settings import SimSettings

HISTORY = 512
"""Drive samples kept per axis: half a second at 1 kHz, far more than a frame's age."""

_channels = itertools.count()


class SyncTimes:
    """The loop time of every SYNC sent on the simulated bus, by SYNC number (1 = the first).

    Heads call ``cycle(time)`` before writing a cycle (a SYNC follows once every head has
    written); the drives' callbacks look the time up by their SYNC count.  Both happen in the
    loop's thread: on the ``DirectLink`` the drives handle a SYNC inside the head's ``write``.
    """

    def __init__(self, keep: int = HISTORY) -> None:
        self._times: deque[float] = deque(maxlen=keep)
        self._count = 0

    def cycle(self, time: float) -> None:
        if not self._times or time > self._times[-1]:
            self._times.append(time)
            self._count += 1

    def time_of(self, sync_number: int) -> float | None:
        """Loop time of SYNC ``sync_number``, or None if unknown (too old, or not a loop SYNC)."""
        back = self._count - sync_number
        if not 0 <= back < len(self._times):
            return None
        return self._times[-1 - back]


class AxisTrack:
    """``(loop time, head angle)`` samples of one axis, appended by its drive, interpolated by boards.

    Appended during the head's ``write`` and read during the boards' ``read``: the loop's thread.
    """

    def __init__(self, initial: float, keep: int = HISTORY) -> None:
        self._times: deque[float] = deque(maxlen=keep)
        self._angles: deque[float] = deque(maxlen=keep)
        self._initial = initial

    def append(self, time: float, angle: float) -> None:
        if self._times and time <= self._times[-1]:
            return  # a repeated or out-of-order sample: keep the history increasing
        self._times.append(time)
        self._angles.append(angle)

    def at(self, time: float) -> float:
        """The angle at ``time``: interpolated; held before the first and after the last sample."""
        times, angles = self._times, self._angles
        if not times:
            return self._initial
        i = bisect.bisect_right(times, time)
        if i == 0:
            return angles[0]
        if i == len(times):
            return angles[-1]
        t0, t1 = times[i - 1], times[i]
        a0, a1 = angles[i - 1], angles[i]
        return a0 + (time - t0) / (t1 - t0) * (a1 - a0)


class DriveAngles:
    """A ``SimView`` angle source fed by the view's two simulated drives."""

    def __init__(self, pan: AxisTrack, tilt: AxisTrack) -> None:
        self.pan = pan
        self.tilt = tilt

    def angles_at(self, time: float) -> tuple[float, float]:
        return self.pan.at(time), self.tilt.at(time)


class SimCanHead(PanTiltHead):
    """``Cia402Head`` on a virtual bus, plus the rack of simulated drives it commands.

    The lifecycle is the driver's; the rack is powered on at construction (the drives must
    be there before ``configure`` talks to them) and shut down by ``close``.
    """

    def __init__(
        self, name: str, driver: Cia402Head, rack: DriveRack, link: DirectLink, sync_times: SyncTimes
    ) -> None:
        super().__init__(name)
        self.driver = driver
        self.rack = rack
        self.link = link
        self._sync_times = sync_times

    @property
    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        return self.driver.limits

    def _configure(self) -> None:
        self.driver.configure()

    def _activate(self) -> None:
        self.driver.activate()

    def _deactivate(self) -> None:
        self.driver.deactivate()

    def _close(self) -> None:
        try:
            self.driver.close()
        finally:
            self.rack.close()
            self.link.close()

    def _read(self, time: float, period: float) -> HeadState:
        return self.driver.read(time, period)

    def _write(self, time: float, period: float, setpoint: HeadSetpoint) -> None:
        self._sync_times.cycle(time)  # before the driver's SYNC can go out
        self.driver.write(time, period, setpoint)

    def counters(self) -> dict[str, int]:
        return self.driver.counters()


def drive_physics(sim: AxisPhysics, axis: Cia402AxisSettings, initial_angle: float) -> AxisPhysics:
    """``sim``'s physics with the rig's encoder scale and the drive at ``initial_angle`` (head frame)."""
    return replace(
        sim,
        counts_per_rev=axis.counts_per_rev,
        gear_ratio=axis.gear_ratio,
        initial_position_rad=axis.direction * (initial_angle - axis.zero_offset_rad),
    )


def _on_sync(track: AxisTrack, sync_times: SyncTimes, axis: Cia402AxisSettings, period: float) -> Any:
    def record(drive_time_s: float, position_rad: float) -> None:
        sync_time = sync_times.time_of(round(drive_time_s / period))
        if sync_time is not None:
            track.append(sync_time + period, axis.zero_offset_rad + axis.direction * position_rad)

    return record


def check_sim_can_head(address: DeviceAddress, context: DeviceContext) -> None:
    """The registry's check of ``sim+can://head/<view>`` (the view's own head, no options; the
    drives' settings are the rig's), starting nothing."""
    what, _, view_name = address.target.partition("/")
    if what != "head" or view_name != context.name or address.options:
        raise ConfigurationError(f"{address.text!r}: expected sim+can://head/{context.name} (no options)")
    context.settings_as(CanHeadConfig, "sim+can")


def open_sim_can_head(address: DeviceAddress, context: DeviceContext) -> SimCanHead:
    """The registry factory for ``sim+can://head/<view>``."""
    check_sim_can_head(address, context)
    config = context.settings_as(CanHeadConfig, "sim+can")
    sim = context.shared.get("sim.settings")
    sim = sim if isinstance(sim, SimSettings) else SimSettings()
    world = context.shared.get(WORLD_KEY)
    view: SimView | None = world.view(context) if world is not None else None
    initial = view.angles_at(0.0) if view is not None else (0.0, 0.0)
    sync_times = SyncTimes()
    axes = (config.pan, config.tilt)
    tracks = tuple(AxisTrack(angle) for angle in initial)
    physics = {
        axis.node_id: drive_physics(base, axis, angle)
        for axis, base, angle in zip(axes, (sim.pan_drive, sim.tilt_drive), initial, strict=True)
    }
    # The host's SharedBus for this head, opening the direct link instead of a python-can bus.
    bus_address = parse_address(f"can://virtual/gazeloop-sim-can-{os.getpid()}-{next(_channels)}")
    can_address = parse_can_address(bus_address)
    link = DirectLink()
    context.shared[shared_bus_key(can_address)] = SharedBus(can_address, opener=lambda: link.host)
    rack = DriveRack(physics, bus=link.drives).open()
    try:
        link.attach(rack.network)
        for axis, track in zip(axes, tracks, strict=True):
            rack[axis.node_id].on_sync = _on_sync(track, sync_times, axis, context.period)
        driver = open_can_head(bus_address, context)
    except BaseException:
        rack.close()
        link.close()
        raise
    if view is not None:
        view.follow(DriveAngles(*tracks))
    return SimCanHead(f"sim can head {context.name}", driver, rack, link, sync_times)
