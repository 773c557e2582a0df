"""``Cia402Head``: a pan-tilt head of two CiA 402 drives in cyclic synchronous position mode.

Addresses ``can://INTERFACE/CHANNEL?...`` (``drivers.cia402.address``), opened
by ``open_can_head``; settings ``CanHeadConfig`` (``drivers.cia402.settings``)
from ``DeviceContext.settings``.  The heads of a run whose addresses name one
bus share it (``drivers.cia402.bus.SharedBus`` in ``DeviceContext.shared``).

Lifecycle (``drivers.interfaces``):

* ``configure()`` checks the worst-case bus load of every head registered on
  the bus (logged; over ``can.max_bus_load`` refused unless
  ``can.allow_overload``), opens the bus (first head), adds a
  ``canopen.RemoteNode`` per drive with the object dictionary of
  ``drivers.cia402.dictionary``, puts the drives in NMT pre-operational,
  checks each is a CiA 402 device (0x1000), writes the configuration plan
  (CSP, interpolation period, PDO mapping, heartbeat, limits...), reads back
  every value and raises one ``ConfigurationError`` listing every mismatch,
  waits for a heartbeat, and starts the drives (NMT operational).
* ``activate()`` starts the drives (NMT operational, again after a
  ``deactivate()``), sets each drive's target to its actual position (no
  jump), then walks its state machine to operation enabled by SDO (bounded by
  ``can.state_timeout_s``; the error names the state it stuck in).  If the
  second drive fails, the first is stopped again.
* ``read(time, period)`` never blocks: it receives every frame waiting on
  the bus (``SharedBus.poll``, in the loop's thread: no reader thread runs
  while the head is active), takes the TPDOs, heartbeats and EMCYs among
  them, newest TPDO per drive wins
  (older ones counted ``superseded_tpdos``), and runs the watchdogs on the
  ``time`` it is given.  ``HeadState.stamp`` is the time of the SYNC the
  older of the two axes' samples answers (before the first TPDO: the read's
  time, with the position read at activation).
* ``write(time, period, setpoint)`` converts to counts, clamps to the
  limits (counted ``clamped_setpoints``), sends one RPDO per drive
  (controlword enable operation + target), and reports the write to the
  shared bus, which sends the cycle's one SYNC once every active head on it
  has written.  A NaN or infinite setpoint never reaches the wire: the axis
  holds its last good target (counted ``refused_setpoints``).
* ``deactivate()`` quick-stops each drive, waits (bounded) for it to stop
  and reach switch on disabled, sending a SYNC with each statusword poll (a
  CSP drive may ramp only on SYNC), disables the voltage if it did not, and
  puts the drives in NMT pre-operational.  It never raises; on a broken bus it
  only stops the head's part in the cycle.
* ``close()`` is idempotent, never raises, and shuts the bus down when the
  last head on it closes.

Faults.  ``HeadState.fault`` is set, and stays set until the next
``activate()``, when a drive reports a fault or leaves operation enabled
(statusword), sends an EMCY (decoded, ``drivers.cia402.emcy``), reports an
NMT state other than operational in its heartbeat, sends no heartbeat for
``can.heartbeat_timeout_s`` (measured on the ``time`` of the reads), or
answers none of the last ``can.tpdo_timeout_cycles`` SYNCs.  The text is
one line naming the view, axis, node id and what happened.  A bus that
vanishes raises ``LinkBrokenError`` from ``read``/``write``.

The head keeps the lifecycle, the bus and the cycle; the watchdogs and the fault latch are
``drivers.cia402.axis_watch``, the SDO and NMT work of configure, activate and deactivate is
``drivers.cia402.configurator``.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections import deque
from collections.abc import Callable

import canopen

from drivers.cia402 import statemachine as sm
from drivers.cia402.address import CanAddress, parse_can_address
from drivers.cia402.axis_watch import (
    EMCY_FRAME,
    HEARTBEAT_FRAME,
    RPDO1,
    TPDO1_FRAME,
    TPDO2_FRAME,
    Axis,
    HeadWatch,
)
from drivers.cia402.bus import SharedBus, shared_bus_key
from drivers.cia402.busload import check_bus_load
from drivers.cia402.configurator import DriveConfigurator
from drivers.cia402.dictionary import (
    EMCY_BASE,
    HEARTBEAT_BASE,
    TPDO1_BASE,
    TPDO2_BASE,
    interpolation_period,
    object_dictionary,
)
from drivers.cia402.emcy import Emcy
from drivers.cia402.settings import CanHeadConfig
from drivers.errors import ConfigurationError
from drivers.interfaces import PanTiltHead
from drivers.registry import DeviceAddress, DeviceContext
from drivers.types import AxisLimits, AxisState, HeadSetpoint, HeadState

log = logging.getLogger(__name__)

EVENT_QUEUE = 4096
"""Frames waiting for ``read``: four seconds of heartbeats, a second of 1 kHz TPDOs; older ones drop."""

_COUNTERS = (
    "setpoints",
    "clamped_setpoints",
    "refused_setpoints",
    "tpdos",
    "superseded_tpdos",
    "missing_tpdos",
    "heartbeats",
    "emcys",
    "faults",
)


class Cia402Head(PanTiltHead):
    """A pan-tilt head of two CiA 402 drives on a CAN bus; see the module docstring."""

    def __init__(
        self,
        name: str,
        view: str,
        address: CanAddress,
        config: CanHeadConfig,
        limits: tuple[AxisLimits, AxisLimits],
        period: float,
        bus: SharedBus,
    ) -> None:
        """Register on ``bus`` (``ConfigurationError`` if a node id is taken there); no I/O yet."""
        super().__init__(name)
        self.view = view
        self.address = address
        self.config = config
        self._limits = limits
        self._period = period
        self._bus = bus
        self.pan = Axis(view, "pan", config.pan, limits[0])
        self.tilt = Axis(view, "tilt", config.tilt, limits[1])
        self._axes = (self.pan, self.tilt)
        self._routes: dict[int, tuple[Axis, int]] = {}
        for axis in self._axes:
            self._routes[TPDO1_BASE + axis.node_id] = (axis, TPDO1_FRAME)
            self._routes[TPDO2_BASE + axis.node_id] = (axis, TPDO2_FRAME)
            self._routes[HEARTBEAT_BASE + axis.node_id] = (axis, HEARTBEAT_FRAME)
            self._routes[EMCY_BASE + axis.node_id] = (axis, EMCY_FRAME)
        # (COB-ID, data, SYNC tag) appended by the reader thread, drained by read().
        self._events: deque[tuple[int, bytearray, tuple[int, float]]] = deque(maxlen=EVENT_QUEUE)
        self._tpdos_received = 0  # written by the reader thread only
        self._network: canopen.Network | None = None
        self._counts = dict.fromkeys(_COUNTERS, 0)
        self._watch = HeadWatch(name, config.can, self._counts)
        self._configurator = DriveConfigurator(name, address, config.can, bus)
        try:
            bus.register(self)
        except ValueError as err:
            raise ConfigurationError(f"{view}: {err}") from None

    # -- what the shared bus asks ------------------------------------------------------------------

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(axis.node_id for axis in self._axes)

    @property
    def heartbeat_ms(self) -> tuple[int, ...]:
        return (self.config.can.heartbeat_producer_ms,) * len(self._axes)

    @property
    def velocity_pdo(self) -> bool:
        return self.config.can.velocity_pdo

    @property
    def drive_labels(self) -> tuple[str, ...]:
        """Each drive as errors name it: "left pan (node 1)"."""
        return tuple(axis.label for axis in self._axes)

    @property
    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        return self._limits

    # -- lifecycle -----------------------------------------------------------------------------------

    def _configure(self) -> None:
        """Check the bus load, open the bus, configure and verify both drives, start them (NMT)."""
        can_settings = self.config.can
        load = self._bus.load(self._period)
        log.info("%s: %s", self.name, load.report())
        warning = check_bus_load(load, can_settings.max_bus_load, can_settings.allow_overload)
        if warning is not None:
            log.warning("%s: %s (allowed by can.allow_overload)", self.name, warning)
        plans = self._configurator.plans(self._axes, self._limits, self._period)
        if self._network is None:
            self._network = self._bus.acquire()
            for axis in self._axes:
                node = canopen.RemoteNode(axis.node_id, object_dictionary())
                node.sdo.RESPONSE_TIMEOUT = can_settings.sdo_timeout_s
                self._network.add_node(node)
                axis.node = node
            for can_id, (_, kind) in self._routes.items():
                self._network.subscribe(can_id, self._callback(kind))
        self._configurator.configure(self._axes, plans)

    def _activate(self) -> None:
        """Target = actual position, then walk both drives to operation enabled."""
        self._bus.use_reader()  # SDO from here on: answers come on the reader thread
        self._configurator.start(self._axes, self._bus.sync[0])
        self._drop_stale_events()
        self._watch.fault = None
        self._bus.set_active(self, True)
        self._bus.use_polling()  # the cycle receives in read(), on the loop's thread

    def _deactivate(self) -> None:
        """Quick stop, wait for switch on disabled (bounded), NMT pre-operational."""
        self._bus.set_active(self, False)
        self._bus.use_reader()  # the stop below waits for SDO answers
        if self._bus.error is not None:
            log.warning(
                "%s: the CAN bus broke (%s): the drives were not stopped by the host",
                self.name,
                self._bus.error,
            )
            return
        self._configurator.stop(self._axes)

    def _close(self) -> None:
        """Leave the bus (shut it down if this was its last head); deactivated first by ``close``."""
        network, self._network = self._network, None
        if network is not None:
            with contextlib.suppress(Exception):
                for can_id, (_, kind) in self._routes.items():
                    network.unsubscribe(can_id, self._callback(kind))
                for axis in self._axes:
                    if axis.node_id in network:
                        del network[axis.node_id]
            self._bus.release()
        self._bus.unregister(self)

    # -- the cycle -------------------------------------------------------------------------------------

    def _read(self, time: float, period: float) -> HeadState:
        """The newest measured state and the watchdogs' verdict; never blocks."""
        self._bus.poll()
        self._bus.check()
        self._watch.read(self._events, self._routes, self._axes, time, self._bus.sync[0])
        pan, tilt = self.pan, self.tilt
        stamp = min(time if pan.stamp is None else pan.stamp, time if tilt.stamp is None else tilt.stamp)
        return HeadState(
            stamp,
            AxisState(pan.position, pan.velocity),
            AxisState(tilt.position, tilt.velocity),
            self._watch.fault,
        )

    def _write(self, time: float, period: float, setpoint: HeadSetpoint) -> None:
        """One RPDO per drive now; the bus sends the SYNC after the last head's write of this cycle."""
        for axis, angle in ((self.pan, setpoint.pan), (self.tilt, setpoint.tilt)):
            if math.isfinite(angle):
                counts = axis.scale.to_counts(angle)
                low, high = axis.count_limits
                if not low <= counts <= high:
                    counts = low if counts < low else high
                    self._counts["clamped_setpoints"] += 1
                axis.target = counts
            else:
                if not self._counts["refused_setpoints"]:
                    log.warning(
                        "%s: %s setpoint %r refused: holding the last target", self.name, axis.name, angle
                    )
                self._counts["refused_setpoints"] += 1
            RPDO1.pack_into(axis.rpdo.data, 0, sm.ENABLE_OPERATION, axis.target)
            self._bus.send(axis.rpdo)
        self._counts["setpoints"] += 1
        self._bus.cycle_written(self, time)

    def counters(self) -> dict[str, int]:
        """Monotonic counters.

        ``setpoints`` written; ``clamped_setpoints`` beyond the limits; ``refused_setpoints``
        (per axis) NaN or infinite; ``tpdos`` position samples used; ``superseded_tpdos`` TPDOs a
        newer one replaced before a read; ``missing_tpdos`` SYNCs a drive had not answered by the
        next read; ``heartbeats``; ``emcys``; ``faults`` latched; ``tpdos_received`` by the reader
        thread, read or not yet; and the shared bus's ``bus_syncs``, ``bus_incomplete_cycles`` and
        ``bus_malformed_lines`` (lines from the adapter that were no frame, dropped).
        """
        out = dict(self._counts)
        out["tpdos_received"] = self._tpdos_received
        out["bus_syncs"] = self._bus.syncs
        out["bus_incomplete_cycles"] = self._bus.incomplete_cycles
        out["bus_malformed_lines"] = self._bus.malformed_lines
        return out

    # -- frames from the reader thread ---------------------------------------------------------------

    def _callback(self, kind: int) -> Callable[[int, bytearray, float], None]:
        return self._on_tpdo_frame if kind in (TPDO1_FRAME, TPDO2_FRAME) else self._on_frame

    def _on_tpdo_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._events.append((can_id, data, self._bus.sync))
        self._tpdos_received += 1

    def _on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._events.append((can_id, data, self._bus.sync))

    def _drop_stale_events(self) -> None:
        """Forget what arrived before activation (logging EMCYs): the watchdogs start now."""
        while self._events:
            can_id, data, _ = self._events.popleft()
            axis, kind = self._routes[can_id]
            if kind == EMCY_FRAME:
                with contextlib.suppress(ValueError):
                    log.info("%s: before activation: %s", axis.label, Emcy.decode(data).text())


def _check_drive_limits(view: str, config: CanHeadConfig, limits: tuple[AxisLimits, AxisLimits]) -> None:
    """The drives' own limits must not be tighter than the rig's (see ``settings``)."""
    for name, axis, rig in (("pan", config.pan, limits[0]), ("tilt", config.tilt, limits[1])):
        for key, drive_value, rig_value in (
            ("max_velocity_rad_s", axis.max_velocity_rad_s, rig.max_velocity),
            ("max_acceleration_rad_s2", axis.max_acceleration_rad_s2, rig.max_acceleration),
        ):
            if drive_value < rig_value:
                raise ConfigurationError(
                    f"{view}: {name}.{key} = {drive_value:g} is below the rig's {name} limit {rig_value:g}:"
                    " the drive would lag setpoints the runtime considers feasible"
                )


def open_can_head(address: DeviceAddress, context: DeviceContext) -> Cia402Head:
    """The registry factory for ``can://INTERFACE/CHANNEL?...``: parse and check, no I/O yet."""
    can_address = parse_can_address(address)
    config = context.settings_as(CanHeadConfig, "can")
    try:
        config.validate()
    except ConfigurationError as err:
        raise ConfigurationError(f"{context.name}: {err}") from None
    _check_drive_limits(context.name, config, context.limits)
    interpolation_period(context.period)  # the drives must be able to run at the loop's period
    key = shared_bus_key(can_address)
    bus = context.shared.get(key)
    if bus is None:
        bus = context.shared[key] = SharedBus(can_address)
    elif bus.address.bus_kwargs() != can_address.bus_kwargs():
        raise ConfigurationError(
            f"{address.text!r} and {bus.address.text!r} name one bus ({can_address.key})"
            " with different options"
        )
    return Cia402Head(
        f"can head {context.name}", context.name, can_address, config, context.limits, context.period, bus
    )
