"""One simulated CiA 402 servo drive: one axis, one CANopen node, on canopen's ``LocalNode``.

From canopen it takes the object dictionary (``gazeloop_sim_drive.eds``), the SDO server, the NMT
slave with its heartbeat producer (0x1017, on real time) and the EMCY producer.  On top it adds
what a drive needs: NMT resets that boot again (canopen's slave would stay in INITIALISING), PDOs
packed and unpacked from its own mapping objects (``pdo``, ``pdo_engine``), the power state
machine (``state_machine``), CSP motion (``csp``, ``motion``, ``physics``), EMCY and error
bookkeeping (``error_log``) and fault injection (``faults``), all switched through a ``NodePort``.

NMT.  After ``power_on`` (and after reset node / reset communication) the drive sends its boot-up
message and is pre-operational.  SDO, SYNC and EMCY work in pre-operational and operational, PDOs
only in operational; in stopped only NMT (and the heartbeat) remain.  Reset communication restores
0x1000-0x1FFF; reset node restores every object and the state machine (the axis itself stays where
it is: the encoder is absolute).

Timing contract (CSP).  Motion happens only on SYNC.  On each SYNC the drive first acts on the
synchronous RPDOs received since the previous SYNC (the latest of each), sends its TPDOs with the
actual values sampled at that SYNC, then advances its physics by exactly one interpolation period
T = 0x60C2:01 * 10^0x60C2:02 s, in ``ceil(T * control_rate_hz)`` equal servo steps, the demand
running linearly from the previous target to the new 0x607A (after the limits of ``motion``).  So
a target sent before SYNC k shows in the position of the TPDO after SYNC k + 1.  Drive time is the
sum of the periods of the SYNCs processed.  So the motion, the TPDOs and the history are a pure
function of the sequence of SYNCs and of what the drive received between them (RPDOs, SDO writes,
NMT commands), whatever the wall clock does; only the heartbeat runs on real time.

Stopping.  Halt (controlword bit 8, per 0x605D), quick stop (per 0x605A: 0 coast at once, 1/5
profile deceleration 0x6084, 2/6 quick stop deceleration 0x6085, 3/4/7/8 current limit, i.e. the
axis' torque limit; 1-4 then switch on disabled, 5-8 stay in quick stop active) and the fault
reaction (0x6085, then the power stage off) ramp the demand to zero velocity, starting from the
axis' measured position and velocity (not from the demand, which after a following error may be far
off); decelerations taken from 0x6084 / 0x6085 are capped by 0x60C6.  A stop that finds the axis at
rest completes at once, otherwise on the SYNC where demand and axis have stopped.

Faults.  Following error (|demand - actual| > 0x6065 for longer than 0x6066 ms, while the power stage
is on): statusword bit 13, EMCY 0x8611.  Limit switch (axis at a switch position of ``AxisPhysics``,
0x60FD bit 0/1, while on): EMCY 0x8612 "reference limit", when the switch becomes active or the demand
moves further into it (so the axis can be driven back off it after a fault reset).  EMCY also for an
RPDO of the wrong length (0x8210 shorter: ignored, 0x8220 longer: its mapped part used) and for the
recovery from bus-off (0x8140); these are warnings, not faults.  A rising edge of controlword bit 7
clears active errors (EMCY error reset, 0x1001 = 0, 0x603F = 0) and leaves fault for switch on
disabled; 0x1003 keeps the history.

Malformed frames.  An SDO request that is not 8 bytes or an NMT command that is not 2 (CiA 301
gives them no other length) is dropped and counted (``malformed_frames``).  canopen's SDO server
answers an 8-byte request it cannot serve with an abort, except before it has served one (the
abort takes the last request's index): that one is dropped and counted too.  Nothing a master
sends makes the drive raise.

Objects stored for the master but without effect here: 0x6083 (profile acceleration, for profile
position mode, which this drive does not have).

Statusword bits beyond the state: 9 remote (always: the controlword is processed), 10 target
reached (CSP: |0x607A - 0x6064| <= 0x6067; halted or quick stop: demand and axis at rest), 11 internal
limit active (in the last SYNC a target or demand limit acted or the torque saturated, or a limit
switch is active), 12 drive follows the command value (operation enabled in CSP, not halted),
13 following error.

Threads.  Callbacks arrive on the network's notifier thread, fault injection and observers on any
thread; one lock serialises them.  ``on_sync(drive_time_s, position_rad)`` runs on the notifier
thread after each SYNC's step (keep it short: the bus waits).
"""

from __future__ import annotations

import struct
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any, NamedTuple

import canopen
import numpy as np
from canopen import LocalNode
from canopen.objectdictionary import INTEGER_TYPES, ObjectDictionary, ODVariable
from canopen.sdo import SdoAbortedError

from sim_backends.cia402 import objects as obj
from sim_backends.cia402.csp import SETTING_OBJECTS, CspStepper, SyncSettings
from sim_backends.cia402.error_log import ErrorLog
from sim_backends.cia402.faults import FaultSettings, TpdoFaults
from sim_backends.cia402.pdo import PDO_NOT_VALID, MappedObject, PdoChannel, check_write, is_pdo_object
from sim_backends.cia402.pdo_engine import PdoEngine
from sim_backends.cia402.port import NodePort
from sim_backends.cia402.state_machine import HALT_BIT, Command, PowerState, PowerStateMachine
from sim_backends.noise import rng_stream
from sim_backends.settings import AxisPhysics

SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWS_COMMAND = 1 << 12
SW_FOLLOWING_ERROR = 1 << 13

_NMT_START = 0x01
_NMT_STOP = 0x02
_NMT_PRE_OPERATIONAL = 0x80
_NMT_RESET_NODE = 0x81
_NMT_RESET_COMMUNICATION = 0x82
_EMCY_NMT_STATES = ("PRE-OPERATIONAL", "OPERATIONAL")
_PERIOD_RANGE_S = (1e-4, 1.0)  # interpolation periods the drive accepts


class SyncSample(NamedTuple):
    """Where the axis was at the end of one SYNC's step (true position, not the encoder's)."""

    drive_time_s: float
    position_rad: float
    velocity_rad_s: float


_UNCACHED = object()


def _int32(value: int) -> int:
    return (value + (1 << 31)) % (1 << 32) - (1 << 31)


class _DriveNode(LocalNode):
    """A ``LocalNode`` with one write callback, ``before_store``, that also reports each value after
    storing it (``on_stored``).

    ``LocalNode.set_data`` runs its write callbacks before it stores the value; the drive needs to
    act on the stored state too (rebuild its PDOs from the mapping just written).
    """

    def __init__(
        self,
        node_id: int,
        od: ObjectDictionary,
        before_store: Callable[..., None],
        on_stored: Callable[[int, int], None],
    ) -> None:
        super().__init__(node_id, od)
        self.add_write_callback(before_store)
        self._before_store = before_store
        self._on_stored = on_stored

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        super().set_data(index, subindex, data, check_writable)
        self._on_stored(index, subindex)

    def store_mapped(self, mapped: MappedObject, data: bytes) -> None:
        """``set_data`` of an RPDO's mapped object: the write callbacks, the store, the report.

        Without ``LocalNode``'s lookup and length check, which the mapping did when it was
        written (the object exists, and ``data`` is its size): two objects a SYNC, four drives.
        """
        index, subindex = mapped.index, mapped.subindex
        self._before_store(index=index, subindex=subindex, od=mapped.od, data=data)
        self.data_store.setdefault(index, {})[subindex] = data
        self._on_stored(index, subindex)


class SimDrive:
    """A simulated CiA 402 drive on node ``node_id``; see the module docstring for its behaviour.

    Life cycle: ``connect(network)``, ``power_on()`` (boot-up), then ``close()``.
    """

    def __init__(
        self,
        node_id: int,
        physics: AxisPhysics | None = None,
        *,
        faults: FaultSettings | None = None,
        serial_number: int | None = None,
        history_length: int = 10_000,
        on_sync: Callable[[float, float], None] | None = None,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"a CANopen node id is 1..127, got {node_id}")
        self.node_id = node_id
        self.physics = physics or AxisPhysics()
        self.serial_number = node_id if serial_number is None else serial_number
        self.on_sync = on_sync
        self._lock = threading.RLock()
        self._counts_per_rad = self.physics.counts_per_rad
        # the drive's own state (the node's read callbacks report it)
        self._csp = CspStepper(self.physics, self._value)
        self._machine = PowerStateMachine()
        self._errors = ErrorLog()
        self._halted = False
        self._internal_limit = False
        self._following_error = False
        self._sync_count = 0
        self._time_s = 0.0
        self._history: deque[SyncSample] = deque(maxlen=history_length)
        self._faults = faults or FaultSettings()
        self._tpdo_faults: TpdoFaults[tuple[int, bytes]] = TpdoFaults(self._drop_rng(self._faults.seed))
        # communication, as the stored objects configure it (``_apply_communication``)
        self._port: NodePort | None = None
        self._powered_on = False
        self._sync_cob_id: int | None = None
        self._emcy_enabled = True
        self._stored_values: dict[tuple[int, int], Any] = {}  # see _value
        self._variables: dict[tuple[int, int], ODVariable] = {}  # see _variable
        self.node = _DriveNode(node_id, obj.load_object_dictionary(node_id), self._on_write, self._on_stored)
        self.node.add_read_callback(self._on_read)
        self._pdos = PdoEngine(self.node, self.node.store_mapped, self._tpdo_data, self._warn)
        self._malformed_frames = 0
        self._readers: dict[int, Callable[[int], int | None]] = {
            obj.ERROR_REGISTER: lambda _: self._errors.register,
            obj.PREDEFINED_ERROR_FIELD: self._error_field,
            obj.IDENTITY: self._identity,
            obj.ERROR_CODE: lambda _: self._errors.error_code,
            obj.STATUSWORD: lambda _: self._statusword(),
            obj.MODES_OF_OPERATION_DISPLAY: lambda _: self._value(obj.MODES_OF_OPERATION),
            obj.POSITION_DEMAND: lambda _: _int32(round(self._demand_counts())),
            obj.POSITION_ACTUAL: lambda _: _int32(self._csp.axis.position_counts),
            obj.VELOCITY_ACTUAL: lambda _: self._velocity_counts(),
            obj.FOLLOWING_ERROR_ACTUAL: lambda _: _int32(round(self._following_error_counts())),
            obj.DIGITAL_INPUTS: lambda _: self._csp.axis.limit_switches,
        }

    # ------------------------------------------------------------------ life cycle

    def connect(self, network: canopen.Network) -> None:
        """Attach the node to ``network`` (connected or not yet); it stays silent until ``power_on``."""
        with self._lock:
            if self._port is not None:
                raise RuntimeError(f"drive {self.node_id} is already connected")
            self._port = NodePort(network, self._accepts)
            self._port.periodic_muted = self._faults.heartbeat_lost
            self._port.bus_off = self._faults.bus_off
            # canopen's LocalNode talks to the port as to a Network (duck typing: the port has
            # the four methods it uses).
            self.node.associate_network(self._port)  # type: ignore[arg-type]
            # LocalNode's NmtSlave.on_command leaves the node in INITIALISING after a reset command
            # (no boot-up, no pre-operational); the drive handles NMT commands itself and drives
            # NmtSlave.send_command, which does both.
            self._port.unsubscribe(0, self.node.nmt.on_command)
            self._port.subscribe(0, self._on_nmt)
            # canopen's SDO server unpacks a request without checking its length (a short one
            # raised inside it); SDO frames are 8 bytes (CiA 301) and the drive drops any other.
            sdo = self.node.sdo
            self._port.unsubscribe(sdo.rx_cobid, sdo.on_request)
            self._port.subscribe(sdo.rx_cobid, self._on_sdo_request)
            self._apply_communication()

    def power_on(self) -> None:
        """Power-on: self-test, boot-up message, pre-operational, heartbeat per 0x1017."""
        with self._lock:
            if self._port is None:
                raise RuntimeError(f"drive {self.node_id} is not connected to a network")
            if self._powered_on:
                raise RuntimeError(f"drive {self.node_id} is already powered on")
            self._powered_on = True
            self._boot(_NMT_RESET_NODE)

    def close(self) -> None:
        """Stop the heartbeat and leave the network (idempotent)."""
        with self._lock:
            port, self._port = self._port, None
            if port is None:
                return
            self.node.nmt.stop_heartbeat()
            port.close()
            self.node.remove_network()
            self._powered_on = False

    # ------------------------------------------------------------------ observers

    @property
    def state(self) -> PowerState:
        """The CiA 402 power state."""
        with self._lock:
            return self._machine.state

    @property
    def nmt_state(self) -> str:
        """The NMT state, as canopen names it ('PRE-OPERATIONAL', 'OPERATIONAL', ...)."""
        return self.node.nmt.state

    @property
    def statusword(self) -> int:
        """0x6041 as a master would read it now."""
        with self._lock:
            return self._statusword()

    @property
    def position_rad(self) -> float:
        """True axis position."""
        with self._lock:
            return self._csp.axis.position_rad

    @property
    def velocity_rad_s(self) -> float:
        """True axis velocity."""
        with self._lock:
            return self._csp.axis.velocity_rad_s

    @property
    def drive_time_s(self) -> float:
        """Physics time: the sum of the interpolation periods of the SYNCs processed."""
        with self._lock:
            return self._time_s

    @property
    def sync_count(self) -> int:
        """SYNCs processed since power-on."""
        with self._lock:
            return self._sync_count

    @property
    def history(self) -> tuple[SyncSample, ...]:
        """The last ``history_length`` SYNCs, oldest first."""
        with self._lock:
            return tuple(self._history)

    @property
    def malformed_frames(self) -> int:
        """Frames dropped unanswered: SDO requests not of 8 bytes, NMT commands not of 2 (CiA 301
        gives them no other length), SDO requests canopen's server fails to abort."""
        with self._lock:
            return self._malformed_frames

    @property
    def tpdos_dropped(self) -> int:
        """TPDOs lost to the drop fault so far."""
        with self._lock:
            return self._tpdo_faults.dropped

    # ------------------------------------------------------------------ fault injection

    @property
    def faults(self) -> FaultSettings:
        """The standing faults now in force."""
        with self._lock:
            return self._faults

    def set_faults(self, faults: FaultSettings) -> None:
        """Put ``faults`` in force.  Leaving bus-off sends EMCY 0x8140 (recovered from bus off)."""
        with self._lock:
            old, self._faults = self._faults, faults
            if faults.seed != old.seed:
                self._tpdo_faults.reseed(self._drop_rng(faults.seed))
            if self._port is not None:
                self._port.periodic_muted = faults.heartbeat_lost
                self._port.bus_off = faults.bus_off
            if faults.bus_off and not old.bus_off:
                self._tpdo_faults.clear()  # the transmit queue is lost with the bus
                self._pdos.drop_pending()
            elif old.bus_off and not faults.bus_off:
                self._warn(obj.EMCY_BUS_OFF_RECOVERED)

    def update_faults(self, **changes: Any) -> None:
        """``set_faults`` with some fields changed, e.g. ``update_faults(heartbeat_lost=True)``."""
        with self._lock:
            self.set_faults(replace(self._faults, **changes))

    def emit_emcy(self, code: int, data: bytes = b"", *, fault: bool = False) -> None:
        """Send EMCY ``code`` now (recorded in 0x1001 / 0x1003); with ``fault`` the drive also faults."""
        with self._lock:
            if fault:
                self._fault(code, data)
                self._after_change()
            else:
                self._warn(code, data)

    def force_following_error(self) -> None:
        """Trip the following-error fault now, whatever the error is (EMCY 0x8611, bit 13)."""
        with self._lock:
            self._following_error = True
            self._fault(obj.EMCY_FOLLOWING_ERROR)
            self._after_change()

    # ------------------------------------------------------------------ NMT

    def _accepts(self, can_id: int) -> bool:
        state = self.node.nmt.state
        if state == "STOPPED":
            return can_id == 0
        return state != "INITIALISING"

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if len(data) != 2:
                self._malformed_frames += 1
                return
            command, addressee = data
            if self._port is None or addressee not in (0, self.node_id):
                return
            if command in (_NMT_RESET_NODE, _NMT_RESET_COMMUNICATION):
                self._boot(command)
            elif command in (_NMT_START, _NMT_STOP, _NMT_PRE_OPERATIONAL):
                was_operational = self.nmt_state == "OPERATIONAL"
                self.node.nmt.send_command(command)
                if (self.nmt_state == "OPERATIONAL") != was_operational:
                    self._pdo_traffic_reset()
                if self.nmt_state == "OPERATIONAL":
                    self._event_tpdos()

    def _on_sdo_request(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) == 8:
            try:
                self.node.sdo.on_request(can_id, data, timestamp)
                return
            except struct.error:
                # canopen's server aborts a request it cannot serve with the index of the last one it
                # served; before it has served any (index None) packing the abort fails: no answer.
                pass
        with self._lock:
            self._malformed_frames += 1

    def _boot(self, reset: int) -> None:
        """Reset (node: every object and the drive; communication: 0x1000-0x1FFF), boot, pre-operational."""
        self.node.nmt.stop_heartbeat()
        self._stored_values.clear()
        self._csp.forget_settings()
        if reset == _NMT_RESET_NODE:
            self.node.data_store.clear()
            self._errors = ErrorLog()
            self._machine = PowerStateMachine()
            self._machine.initialised()
            self._halted = False
            self._following_error = False
            self._internal_limit = False
            self._power_off()
        else:
            for index in [i for i in self.node.data_store if i < 0x2000]:
                del self.node.data_store[index]
        self._pdo_traffic_reset()
        self._apply_communication()
        self.node.nmt.send_command(reset)  # INITIALISING: sends the boot-up message
        self.node.nmt.send_command(_NMT_PRE_OPERATIONAL)  # starts the heartbeat per 0x1017

    def _pdo_traffic_reset(self) -> None:
        self._pdos.reset_traffic()
        self._tpdo_faults.clear()

    # ------------------------------------------------------------------ object dictionary

    def _value(self, index: int, subindex: int = 0) -> Any:
        # A stored value is decoded once and kept until the next reset (a write replaces it,
        # _on_write): every SYNC reads a dozen objects, and canopen's get_data + decode cost ~4 us
        # each, most of a SYNC's time.
        key = (index, subindex)
        value = self._stored_values.get(key, _UNCACHED)
        if value is _UNCACHED:
            value = self._variable(index, subindex).decode_raw(self.node.get_data(index, subindex))
            if index not in self._readers:  # computed on every read (statusword, positions): never kept
                self._stored_values[key] = value
        return value

    def _tpdo_data(self, channel: PdoChannel) -> bytes:
        """A TPDO's data: each mapped object's value as ``node.get_data`` would give it, our
        computed objects read directly and the frame packed at once (canopen's lookup, callback
        dispatch and per-object encoding were most of a SYNC's TPDO cost, for the same bytes)."""
        values = []
        for mapped in channel.objects:
            reader = self._readers.get(mapped.index)
            value = None if reader is None else reader(mapped.subindex)
            values.append(self._value(mapped.index, mapped.subindex) if value is None else value)
        return channel.pack(values)

    def _variable(self, index: int, subindex: int) -> ODVariable:
        """The object dictionary's entry for ``(index, subindex)``, looked up once."""
        var = self._variables.get((index, subindex))
        if var is None:
            entry = self.node.object_dictionary[index]
            var = entry if isinstance(entry, ODVariable) else entry[subindex]
            self._variables[index, subindex] = var
        return var

    def _on_read(self, index: int, subindex: int, od: ODVariable) -> int | None:
        reader = self._readers.get(index)
        if reader is None:
            return None
        with self._lock:
            return reader(subindex)

    def _error_field(self, subindex: int) -> int:
        history = self._errors.history
        if subindex == 0:
            return len(history)
        if subindex > len(history):
            raise SdoAbortedError(obj.ABORT_NO_DATA)
        return history[subindex - 1]

    def _identity(self, subindex: int) -> int | None:
        return self.serial_number if subindex == 4 else None

    def _on_write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        """Before a value is stored: refuse it (SdoAbortedError) or act on it."""
        with self._lock:
            value = od.decode_raw(data)
            if od.data_type in INTEGER_TYPES:
                if od.max is not None and value > od.max:
                    raise SdoAbortedError(obj.ABORT_VALUE_TOO_HIGH)
                if od.min is not None and value < od.min:
                    raise SdoAbortedError(obj.ABORT_VALUE_TOO_LOW)
            check_write(self.node, index, subindex, data)
            if index == obj.PREDEFINED_ERROR_FIELD:
                if value != 0:
                    raise SdoAbortedError(obj.ABORT_INVALID_VALUE)
                self._errors.clear_history()
            elif index in (obj.COB_ID_SYNC, obj.COB_ID_EMCY):
                # 29-bit COB-IDs are not supported, nor producing SYNC (0x1005 bit 30)
                if value & (1 << 29) or (index == obj.COB_ID_SYNC and value & (1 << 30)):
                    raise SdoAbortedError(obj.ABORT_INVALID_VALUE)
            elif index == obj.MODES_OF_OPERATION:
                if value not in obj.SUPPORTED_MODES:
                    raise SdoAbortedError(obj.ABORT_INVALID_VALUE)
            elif index == obj.INTERPOLATION_TIME_PERIOD:
                base = value if subindex == 1 else self._value(index, 1)
                exponent = value if subindex == 2 else self._value(index, 2)
                if not _PERIOD_RANGE_S[0] <= base * 10.0**exponent <= _PERIOD_RANGE_S[1]:
                    raise SdoAbortedError(obj.ABORT_INVALID_VALUE)
            elif index == obj.CONTROLWORD:
                self._controlword(value)
            # Accepted: the node stores it right after its write callbacks (this is the only one).
            # _value's cache takes the value decoded here: the controlword and target, written
            # every SYNC, are read in the same SYNC (computed objects are never cached).
            if index not in self._readers:
                self._stored_values[index, subindex] = value

    def _on_stored(self, index: int, subindex: int) -> None:
        with self._lock:
            if index in SETTING_OBJECTS:
                self._csp.forget_settings()
            if index in (obj.COB_ID_SYNC, obj.COB_ID_EMCY) or is_pdo_object(index):
                self._apply_communication()
            if index == obj.CONTROLWORD:
                self._after_change()

    def _apply_communication(self) -> None:
        """Act on the stored SYNC, EMCY and PDO objects (after a write or a reset)."""
        if self._port is None:
            return
        sync_cob_id = self._value(obj.COB_ID_SYNC) & 0x7FF
        if sync_cob_id != self._sync_cob_id:
            if self._sync_cob_id is not None:
                self._port.unsubscribe(self._sync_cob_id, self._on_sync)
            self._port.subscribe(sync_cob_id, self._on_sync)
            self._sync_cob_id = sync_cob_id
        emcy = self._value(obj.COB_ID_EMCY)
        self.node.emcy.cob_id = emcy & 0x7FF
        self._emcy_enabled = not emcy & PDO_NOT_VALID
        self._pdos.remap(self._port, self._on_rpdo)

    # ------------------------------------------------------------------ PDOs

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if self._port is None or self.nmt_state != "OPERATIONAL":
                return
            self._pdos.receive(can_id, data, self._event_tpdos)

    def _event_tpdos(self) -> None:
        """Send the event-driven TPDOs (254/255) whose data changed."""
        if not self._pdos.has_event_tpdos or self.nmt_state != "OPERATIONAL" or self._port is None:
            return
        self._send_tpdos(self._tpdo_faults.submit(self._pdos.event_tpdos(), self._sync_count, self._faults))

    def _send_tpdos(self, frames: list[tuple[int, bytes]]) -> None:
        assert self._port is not None
        for cob_id, data in frames:
            self._port.send_message(cob_id, data)

    # ------------------------------------------------------------------ EMCY

    def _emcy(self, code: int, register: int, data: bytes = b"") -> None:
        if self._emcy_enabled and self._port is not None and self.nmt_state in _EMCY_NMT_STATES:
            self.node.emcy.send(code, register, data[:5].ljust(5, b"\0"))

    def _warn(self, code: int, data: bytes = b"") -> None:
        self._emcy(code, self._errors.occurred(code, fault=False), data)

    def _fault(self, code: int, data: bytes = b"") -> None:
        powered = self._machine.state.torque_on
        self._machine.fault()
        if not powered:  # nothing to react with: no power stage to brake the axis
            self._machine.stopped(self._value(obj.QUICK_STOP_OPTION))
        self._emcy(code, self._errors.occurred(code, fault=True), data)

    # ------------------------------------------------------------------ state machine

    def _controlword(self, controlword: int) -> None:
        before = self._machine.state
        command = self._machine.controlword(controlword, self._value(obj.QUICK_STOP_OPTION))
        self._halted = bool(controlword & HALT_BIT)
        if command is Command.FAULT_RESET and before is not PowerState.FAULT_REACTION_ACTIVE:
            self._following_error = False
            self._csp.monitor.reset()
            if self._errors.reset():
                self._emcy(obj.EMCY_ERROR_RESET, 0)
        after = self._machine.state
        if after.torque_on and not before.torque_on:
            self._enable()
        elif before.torque_on and not after.torque_on:
            self._power_off()

    def _enable(self) -> None:
        """Power stage on: the demand starts where the encoder says the axis is."""
        self._csp.place_demand_at_axis(moving=False)
        self._csp.axis.reset_controller()
        self._csp.monitor.reset()

    def _power_off(self) -> None:
        self._csp.place_demand_at_axis(moving=False)

    def _after_change(self) -> None:
        """After a state change outside SYNC: finish stops that need no motion, send event TPDOs."""
        self._finish_stop()
        self._event_tpdos()

    def _finish_stop(self) -> None:
        state = self._machine.state
        ramping = state in (PowerState.QUICK_STOP_ACTIVE, PowerState.FAULT_REACTION_ACTIVE)
        if ramping and self._csp.demand.at_rest and self._csp.axis.at_standstill():
            self._machine.stopped(self._value(obj.QUICK_STOP_OPTION))
            if not self._machine.state.torque_on:
                self._power_off()

    def _statusword(self) -> int:
        state = self._machine.state
        word = state.statusword_bits | SW_REMOTE
        following = self._follows_command()
        if following:
            word |= SW_FOLLOWS_COMMAND
        if state in (PowerState.OPERATION_ENABLED, PowerState.QUICK_STOP_ACTIVE):
            if following:
                window = self._value(obj.POSITION_WINDOW)
                reached = (
                    abs(self._value(obj.TARGET_POSITION) - _int32(self._csp.axis.position_counts)) <= window
                )
            else:
                reached = self._csp.demand.at_rest and self._csp.axis.at_standstill()
            if reached:
                word |= SW_TARGET_REACHED
        if self._internal_limit or self._csp.axis.limit_switches:
            word |= SW_INTERNAL_LIMIT
        if self._following_error:
            word |= SW_FOLLOWING_ERROR
        return word

    def _follows_command(self) -> bool:
        return (
            self._machine.state is PowerState.OPERATION_ENABLED
            and self._value(obj.MODES_OF_OPERATION) == obj.MODE_CSP
            and not self._halted
        )

    # ------------------------------------------------------------------ motion

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if self._port is None or self.nmt_state not in ("PRE-OPERATIONAL", "OPERATIONAL"):
                return
            self._sync_count += 1
            self._pdos.apply_pending()
            settings = self._csp.settings()
            if self.nmt_state == "OPERATIONAL":
                # The actual values as sampled at the SYNC, before this period's motion: a target
                # received now shows in the TPDO of the next SYNC, as on a real drive.
                frames = self._pdos.sync_tpdos()
                self._send_tpdos(self._tpdo_faults.submit(frames, self._sync_count, self._faults))
            self._advance(settings)
            self._time_s += settings.period_s
            sample = SyncSample(self._time_s, self._csp.axis.position_rad, self._csp.axis.velocity_rad_s)
            self._history.append(sample)
            callback = self.on_sync
        if callback is not None:
            callback(sample.drive_time_s, sample.position_rad)

    def _advance(self, settings: SyncSettings) -> None:
        """One interpolation period of motion (``CspStepper.step_period``), then its consequences."""
        segment, limited = self._csp.step_period(
            settings, self._machine.state, self._follows_command(), self._halted, self._motion_fault
        )
        if segment is None:
            self._power_off()
        self._internal_limit = limited
        self._finish_stop()

    def _motion_fault(self, code: int) -> None:
        """A fault the servo steps found: following error (also statusword bit 13) or limit switch."""
        if code == obj.EMCY_FOLLOWING_ERROR:
            self._following_error = True
        self._fault(code)

    def _velocity_counts(self) -> int:
        return max(-(1 << 31), min((1 << 31) - 1, round(self._csp.axis.velocity_counts_s)))

    def _demand_counts(self) -> float:
        return self._csp.demand.position_rad * self._counts_per_rad

    def _following_error_counts(self) -> float:
        if not self._machine.state.torque_on:
            return 0.0
        return self._demand_counts() - self._csp.axis.position_counts

    def _drop_rng(self, seed: int) -> np.random.Generator:
        return rng_stream(seed, f"cia402 node {self.node_id}", "tpdo drop")
