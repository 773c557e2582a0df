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
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
from collections import deque
from collections.abc import Callable, Mapping

import can
import canopen
from canopen.nmt import NmtError
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.cia402 import statemachine as sm
from drivers.cia402.address import CanAddress, parse_can_address
from drivers.cia402.bus import SharedBus, shared_bus_key
from drivers.cia402.busload import check_bus_load
from drivers.cia402.dictionary import (
    CIA402_DEVICE_TYPE,
    COB_ID_INVALID,
    EMCY_BASE,
    HEARTBEAT_BASE,
    PDO_COMMUNICATION,
    RPDO1_BASE,
    TPDO1_BASE,
    TPDO2_BASE,
    TPDO_NO_RTR,
    Write,
    configuration,
    expected_values,
    interpolation_period,
    object_dictionary,
    object_name,
)
from drivers.cia402.emcy import Emcy, describe_error_code
from drivers.cia402.settings import CanHeadConfig, Cia402AxisSettings
from drivers.cia402.units import AxisScale
from drivers.errors import (
    ConfigurationError,
    DeviceFaultError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    GazeloopError,
    LinkBrokenError,
)
from drivers.interfaces import PanTiltHead
from drivers.registry import DeviceAddress, DeviceContext
from drivers.types import AxisLimits, AxisState, HeadSetpoint, HeadState

log = logging.getLogger(__name__)

_RPDO1 = struct.Struct("<Hi")  # controlword, target position
_TPDO1 = struct.Struct("<Hi")  # statusword, position actual value
_TPDO2 = struct.Struct("<i")  # velocity actual value

EVENT_QUEUE = 4096
"""Frames waiting for ``read``: four seconds of heartbeats, a second of 1 kHz TPDOs; older ones drop."""

NMT_OPERATIONAL = 0x05
_NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}
_MISSING_OBJECT = (0x06020000, 0x06090011)  # SDO aborts: object / sub-index does not exist

_TPDO1_FRAME, _TPDO2_FRAME, _HEARTBEAT_FRAME, _EMCY_FRAME = range(4)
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


class _Axis:
    """One drive of the head: its scale and limits in counts, its node, its last report, its watchdogs."""

    def __init__(self, view: str, name: str, settings: Cia402AxisSettings, limits: AxisLimits) -> None:
        self.name = name
        self.settings = settings
        self.node_id = settings.node_id
        self.label = f"{view} {name} (node {settings.node_id})"
        self.scale = AxisScale.from_settings(settings)
        self.count_limits = self.scale.limits_to_counts(limits.min_position, limits.max_position)
        self.node: canopen.RemoteNode | None = None
        self.rpdo = can.Message(
            arbitration_id=RPDO1_BASE + self.node_id, data=bytearray(_RPDO1.size), is_extended_id=False
        )
        self.target = 0  # counts: the last good target
        self.restart(0, 0)

    def restart(self, counts: int, sync_index: int) -> None:
        """Forget the measurements and watchdog state: the axis stands at ``counts`` now."""
        self.position = self.scale.to_rad(counts)
        self.velocity = 0.0
        self.stamp: float | None = None
        self.pending_tpdo1: tuple[bytearray, int, float] | None = None
        self.pending_tpdo2: bytearray | None = None
        self.heartbeat_seen = False
        self.heartbeat_time: float | None = None
        self.tpdo_sync = sync_index  # index of the SYNC the newest TPDO1 answers
        self.checked_sync = sync_index  # the latest SYNC the missing-TPDO count has looked at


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
        self.pan = _Axis(view, "pan", config.pan, limits[0])
        self.tilt = _Axis(view, "tilt", config.tilt, limits[1])
        self._axes = (self.pan, self.tilt)
        self._routes: dict[int, tuple[_Axis, int]] = {}
        for axis in self._axes:
            self._routes[TPDO1_BASE + axis.node_id] = (axis, _TPDO1_FRAME)
            self._routes[TPDO2_BASE + axis.node_id] = (axis, _TPDO2_FRAME)
            self._routes[HEARTBEAT_BASE + axis.node_id] = (axis, _HEARTBEAT_FRAME)
            self._routes[EMCY_BASE + axis.node_id] = (axis, _EMCY_FRAME)
        # (COB-ID, data, SYNC tag) appended by the reader thread, drained by read().
        self._events: deque[tuple[int, bytearray, tuple[int, float]]] = deque(maxlen=EVENT_QUEUE)
        self._tpdos_received = 0  # written by the reader thread only
        self._fault: str | None = None
        self._fault_axes: set[str] = set()  # the axes _fault names
        self._collecting_faults = False  # True inside a read() that latched the first fault
        self._network: canopen.Network | None = None
        self._counts = dict.fromkeys(_COUNTERS, 0)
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
        plans = {
            axis.name: configuration(axis.settings, can_settings, limits, self._period)
            for axis, limits in zip(self._axes, self._limits, strict=True)
        }
        if self._network is None:
            self._network = self._bus.acquire()
            for axis in self._axes:
                node = canopen.RemoteNode(axis.node_id, object_dictionary())
                node.sdo.RESPONSE_TIMEOUT = can_settings.sdo_timeout_s
                self._network.add_node(node)
                axis.node = node
            for can_id, (_, kind) in self._routes.items():
                self._network.subscribe(can_id, self._callback(kind))
        for axis in self._axes:
            self._nmt(axis, "PRE-OPERATIONAL")
        for axis in self._axes:
            self._check_device(axis)
        mismatches: list[str] = []
        for axis in self._axes:
            mismatches += self._read_back(axis, self._write_plan(axis, plans[axis.name]))
        if mismatches:
            raise ConfigurationError(
                f"{self.name}: the drives read back {len(mismatches)} values other than written: "
                + "; ".join(mismatches)
            )
        for axis in self._axes:
            self._wait_for_heartbeat(axis)
        for axis in self._axes:
            self._nmt(axis, "OPERATIONAL")

    def _activate(self) -> None:
        """Target = actual position, then walk both drives to operation enabled."""
        self._bus.use_reader()  # SDO from here on: answers come on the reader thread
        sync_index = self._bus.sync[0]
        started: list[_Axis] = []
        for axis in self._axes:
            self._nmt(axis, "OPERATIONAL")  # again after a deactivate() (which left them pre-operational)
        try:
            for axis in self._axes:
                actual = self._sdo(axis, 0x6064, 0, configuring=False)
                self._sdo(axis, 0x607A, 0, actual, configuring=False)
                axis.target = actual
                axis.restart(actual, sync_index)
                started.append(axis)
                self._walk(axis, sm.State.OPERATION_ENABLED)
        except GazeloopError:
            for axis in started:
                self._stop(axis)
            raise
        self._drop_stale_events()
        self._fault = None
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
        for axis in self._axes:
            self._stop(axis)
        for axis in self._axes:
            try:
                self._nmt(axis, "PRE-OPERATIONAL")
            except GazeloopError as err:
                log.warning("%s: %s", self.name, err)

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
        self._collecting_faults = self._fault is None
        events = self._events
        while events:
            can_id, data, (tag, tag_time) = events.popleft()
            axis, kind = self._routes[can_id]
            if kind == _TPDO1_FRAME:
                if axis.pending_tpdo1 is not None:
                    self._counts["superseded_tpdos"] += 1
                axis.pending_tpdo1 = (data, tag, tag_time)
            elif kind == _TPDO2_FRAME:
                if axis.pending_tpdo2 is not None:
                    self._counts["superseded_tpdos"] += 1
                axis.pending_tpdo2 = data
            elif kind == _HEARTBEAT_FRAME:
                self._on_heartbeat(axis, data)
            else:
                self._on_emcy(axis, data)
        sync_index = self._bus.sync[0]
        for axis in self._axes:
            self._update(axis, time, sync_index)
        self._collecting_faults = False
        pan, tilt = self.pan, self.tilt
        stamp = min(time if pan.stamp is None else pan.stamp, time if tilt.stamp is None else tilt.stamp)
        return HeadState(
            stamp, AxisState(pan.position, pan.velocity), AxisState(tilt.position, tilt.velocity), self._fault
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
            _RPDO1.pack_into(axis.rpdo.data, 0, sm.ENABLE_OPERATION, axis.target)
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
        return self._on_tpdo_frame if kind in (_TPDO1_FRAME, _TPDO2_FRAME) else self._on_frame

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
            if kind == _EMCY_FRAME:
                with contextlib.suppress(ValueError):
                    log.info("%s: before activation: %s", axis.label, Emcy.decode(data).text())

    # -- the read path -------------------------------------------------------------------------------

    def _on_heartbeat(self, axis: _Axis, data: bytearray) -> None:
        self._counts["heartbeats"] += 1
        axis.heartbeat_seen = True
        state = data[0] & 0x7F if data else None
        if state == NMT_OPERATIONAL:
            return
        if state == 0x00:
            self._set_fault(axis, "the drive rebooted (boot-up message)")
        elif state is None:
            self._set_fault(axis, "empty heartbeat frame")
        else:
            name = _NMT_STATES.get(state, f"unknown 0x{state:02X}")
            self._set_fault(axis, f"the drive left NMT operational: heartbeat says {name}")

    def _on_emcy(self, axis: _Axis, data: bytearray) -> None:
        self._counts["emcys"] += 1
        try:
            emcy = Emcy.decode(data)
        except ValueError as err:
            self._set_fault(axis, f"malformed EMCY: {err}")
            return
        if emcy.is_reset:
            log.info("%s: %s", axis.label, emcy.text())
        else:
            self._set_fault(axis, emcy.text())

    def _update(self, axis: _Axis, time: float, sync_index: int) -> None:
        """Apply the newest TPDOs of ``axis`` and run its watchdogs."""
        pending = axis.pending_tpdo1
        if pending is not None:
            axis.pending_tpdo1 = None
            data, tag, tag_time = pending
            if len(data) < _TPDO1.size:
                self._set_fault(axis, f"TPDO1 of {len(data)} bytes, {_TPDO1.size} mapped")
            else:
                statusword, counts = _TPDO1.unpack_from(data)
                position = axis.scale.to_rad(counts)
                if not self.config.can.velocity_pdo and axis.stamp is not None and tag_time > axis.stamp:
                    # no TPDO2: the velocity over the last SYNC interval, as a drive estimates it
                    axis.velocity = (position - axis.position) / (tag_time - axis.stamp)
                axis.position = position
                axis.stamp = tag_time
                axis.tpdo_sync = tag
                self._counts["tpdos"] += 1
                if (
                    statusword & sm.STATUS_FAULT
                    or sm.decode_statusword(statusword) is not sm.State.OPERATION_ENABLED
                ):
                    self._set_fault(axis, _statusword_text(statusword))
        velocity = axis.pending_tpdo2
        if velocity is not None:
            axis.pending_tpdo2 = None
            if len(velocity) < _TPDO2.size:
                self._set_fault(axis, f"TPDO2 of {len(velocity)} bytes, {_TPDO2.size} mapped")
            else:
                axis.velocity = axis.scale.velocity_to_rad(_TPDO2.unpack_from(velocity)[0])
        can_settings = self.config.can
        if axis.heartbeat_seen or axis.heartbeat_time is None:
            axis.heartbeat_seen = False
            axis.heartbeat_time = time
        elif time - axis.heartbeat_time > can_settings.heartbeat_timeout_s:
            self._set_fault(
                axis,
                f"no heartbeat for {time - axis.heartbeat_time:.3f} s"
                f" (can.heartbeat_timeout_s = {can_settings.heartbeat_timeout_s:g} s)",
            )
        if sync_index != axis.checked_sync:
            axis.checked_sync = sync_index
            if axis.tpdo_sync < sync_index:
                self._counts["missing_tpdos"] += 1
        silent = sync_index - axis.tpdo_sync
        if silent > can_settings.tpdo_timeout_cycles:
            self._set_fault(
                axis,
                f"no position (TPDO1) for the last {silent} SYNCs"
                f" (can.tpdo_timeout_cycles = {can_settings.tpdo_timeout_cycles})",
            )

    def _set_fault(self, axis: _Axis, what: str) -> None:
        """Latch the first fault of this activation, and the other axis' if the same ``read`` finds
        one too (a drives' process that died silences both at once: the message names both)."""
        if self._fault is None:
            self._fault = f"{axis.label}: {what}"
            self._fault_axes = {axis.label}
            self._counts["faults"] += 1
            log.error("%s: %s", self.name, self._fault)
        elif self._collecting_faults and axis.label not in self._fault_axes:
            self._fault += f"; {axis.label}: {what}"
            self._fault_axes.add(axis.label)
            log.error("%s: %s: %s", self.name, axis.label, what)

    # -- SDO and NMT (configuration only: these block) ----------------------------------------------

    def _sdo(
        self, axis: _Axis, index: int, subindex: int, value: int | None = None, *, configuring: bool = True
    ) -> int:
        """Read (``value`` None) or write one object; errors translated, naming the axis and object.

        A refusal (SDO abort) is a ``ConfigurationError`` while ``configuring``, else a
        ``DeviceFaultError``; no answer a ``DeviceTimeoutError``; a failed send ``LinkBrokenError``.
        """
        try:
            return self._transfer(axis, index, subindex, value)
        except SdoAbortedError as err:
            raise self._refusal(axis, index, subindex, value, err, configuring) from None

    def _optional(self, axis: _Axis, index: int, subindex: int) -> int | None:
        """Read an object the drive need not have: None if it does not exist (else as ``_sdo``)."""
        try:
            return self._transfer(axis, index, subindex, None)
        except SdoAbortedError as err:
            if err.code in _MISSING_OBJECT:
                return None
            raise self._refusal(axis, index, subindex, None, err, True) from None

    def _transfer(self, axis: _Axis, index: int, subindex: int, value: int | None) -> int:
        """One SDO upload or download; lets ``SdoAbortedError`` through, translates the rest."""
        node = axis.node
        assert node is not None
        var = node.object_dictionary.get_variable(index, subindex)
        assert var is not None, f"0x{index:04X}:{subindex} is missing from drivers.cia402.dictionary"
        try:
            if value is None:
                return int(var.decode_raw(node.sdo.upload(index, subindex)))
            node.sdo.download(index, subindex, var.encode_raw(value))
            return value
        except SdoCommunicationError:
            self._bus.check()
            raise DeviceTimeoutError(
                f"{axis.label}: no SDO answer about {object_name(node.object_dictionary, index, subindex)}"
                f" within {self.config.can.sdo_timeout_s:g} s"
            ) from None
        except (can.CanError, OSError) as err:
            raise LinkBrokenError(f"{axis.label}: CAN bus {self.address.key}: {err}") from None

    @staticmethod
    def _refusal(
        axis: _Axis, index: int, subindex: int, value: int | None, err: SdoAbortedError, configuring: bool
    ) -> GazeloopError:
        assert axis.node is not None
        access = "read of" if value is None else f"write of {value} to"
        name = object_name(axis.node.object_dictionary, index, subindex)
        text = f"the drive refused the {access} {name}: {err}"
        if configuring:
            return ConfigurationError(f"{axis.label}: {text}")
        return DeviceFaultError(axis.label, text)

    def _nmt(self, axis: _Axis, state: str) -> None:
        assert axis.node is not None
        try:
            axis.node.nmt.state = state
        except (can.CanError, OSError) as err:
            raise LinkBrokenError(f"{axis.label}: NMT {state}: CAN bus {self.address.key}: {err}") from None

    def _check_device(self, axis: _Axis) -> None:
        try:
            device_type = self._sdo(axis, 0x1000, 0)
        except DeviceTimeoutError:
            raise DeviceNotFoundError(
                f"{axis.label}: no drive answers on {self.address.text or self.address.key}"
                f" (no SDO answer within {self.config.can.sdo_timeout_s:g} s)"
            ) from None
        if device_type & 0xFFFF != CIA402_DEVICE_TYPE:
            raise ConfigurationError(
                f"{axis.label}: not a CiA 402 drive: device type 0x{device_type:08X}"
                f" (profile {device_type & 0xFFFF})"
            )

    def _write_plan(self, axis: _Axis, plan: list[Write]) -> dict[tuple[int, int], int]:
        """Disable every PDO the drive has, write ``plan``; return what must read back."""
        expected: dict[tuple[int, int], int] = {}
        for communication in PDO_COMMUNICATION:
            cob_id = self._optional(axis, communication, 1)
            if cob_id is None:
                continue  # the drive has fewer PDOs (a used one then fails its plan write, named)
            if not cob_id & COB_ID_INVALID:
                self._sdo(axis, communication, 1, cob_id | COB_ID_INVALID)
            expected[(communication, 1)] = cob_id | COB_ID_INVALID
        for w in plan:
            self._sdo(axis, w.index, w.subindex, w.value)
        expected.update(expected_values(plan))
        return expected

    def _read_back(self, axis: _Axis, expected: Mapping[tuple[int, int], int]) -> list[str]:
        """Every object of ``expected`` read back; one text per mismatch."""
        assert axis.node is not None
        od = axis.node.object_dictionary
        mismatches = []
        for (index, subindex), want in expected.items():
            got = self._sdo(axis, index, subindex)
            # A drive may force bit 30 (no RTR) of its TPDO COB-IDs; it changes nothing here.
            ignored = TPDO_NO_RTR if 0x1800 <= index <= 0x1803 and subindex == 1 else 0
            if got & ~ignored != want & ~ignored:
                # PDO parameters (COB-IDs, mapping entries) read best in hex
                shown = (lambda v: f"0x{v:08X}") if 0x1400 <= index <= 0x1BFF else str
                name = object_name(od, index, subindex)
                mismatches.append(f"{axis.label} {name}: expected {shown(want)}, read {shown(got)}")
        return mismatches

    def _wait_for_heartbeat(self, axis: _Axis) -> None:
        assert axis.node is not None
        timeout = self.config.can.heartbeat_timeout_s
        try:
            axis.node.nmt.wait_for_heartbeat(timeout)
        except NmtError:
            self._bus.check()
            raise DeviceTimeoutError(
                f"{axis.label}: no heartbeat within {timeout:g} s"
                f" of setting 0x1017 to {self.config.can.heartbeat_producer_ms} ms"
            ) from None

    def _walk(self, axis: _Axis, goal: sm.State, *, with_sync: bool = False) -> None:
        """Walk the drive of ``axis`` to ``goal``; ``with_sync``: a SYNC before each statusword read."""

        def read_statusword() -> int:
            if with_sync:
                self._bus.send_sync()
            return self._sdo(axis, 0x6041, 0, configuring=False)

        sm.walk(
            read_statusword,
            lambda controlword: self._sdo(axis, 0x6040, 0, controlword, configuring=False),
            goal,
            self.config.can.state_timeout_s,
            axis.label,
            fault_detail=lambda: self._error_code_text(axis),
        )

    def _error_code_text(self, axis: _Axis) -> str:
        """0x603F decoded, or "" if it cannot be read."""
        try:
            code = self._sdo(axis, 0x603F, 0, configuring=False)
        except GazeloopError:
            return ""
        return f"error code 0x{code:04X} {describe_error_code(code)}"

    def _stop(self, axis: _Axis) -> None:
        """Quick stop to switch on disabled; on failure disable the voltage.  Never raises.

        SYNCs keep coming meanwhile, as from a master's SYNC producer: in CSP a drive may
        interpolate, and so ramp down, only on SYNC (the simulated drive does).
        """
        try:
            self._walk(axis, sm.State.SWITCH_ON_DISABLED, with_sync=True)
        except GazeloopError as err:
            log.warning("%s: %s; disabling the voltage", self.name, err)
            with contextlib.suppress(GazeloopError):
                self._sdo(axis, 0x6040, 0, sm.DISABLE_VOLTAGE, configuring=False)


def _statusword_text(statusword: int) -> str:
    state = sm.decode_statusword(statusword)
    shown = f"'{state}'" if state is not None else "an undefined state"
    if statusword & sm.STATUS_FAULT:
        return f"drive fault: statusword 0x{statusword:04X} ({shown})"
    return f"the drive left 'operation enabled' for {shown} (statusword 0x{statusword:04X})"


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
