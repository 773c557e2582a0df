"""The supervision of a CAN head's drives: each axis' state, its watchdogs, and the fault they latch.

``Axis`` is one drive of a head: its scale and limits in counts, its ``canopen`` node, its RPDO,
its last good target and its last report.  ``HeadWatch.read`` takes the frames a head's ``read``
received (TPDOs, heartbeats and EMCYs, each routed to an axis with its kind, ``TPDO1_FRAME`` ...
``EMCY_FRAME``), keeps the newest TPDO per drive (older ones counted ``superseded_tpdos``), then
runs each axis' watchdogs on the ``time`` the read is given.

Contract.  ``HeadWatch.fault`` is None or one line naming the view, axis, node id and what
happened; the first fault of an activation stays latched until the head clears it (a later
``read`` adds nothing), and a second axis' fault found by the same ``read`` is added to it.  A
fault is: a statusword with the fault bit or a state other than operation enabled, an EMCY (not
an error reset), a heartbeat naming an NMT state other than operational, no heartbeat for
``can.heartbeat_timeout_s``, no TPDO1 for more than ``can.tpdo_timeout_cycles`` SYNCs, or a
malformed TPDO, EMCY or heartbeat.  The watch never raises, blocks or reads a clock.
"""

from __future__ import annotations

import logging
import struct
from collections import deque
from collections.abc import Iterable, Mapping

import can
import canopen

from drivers.cia402 import statemachine as sm
from drivers.cia402.dictionary import RPDO1_BASE
from drivers.cia402.emcy import Emcy
from drivers.cia402.settings import CanSettings, Cia402AxisSettings
from drivers.cia402.units import AxisScale
from drivers.types import AxisLimits

log = logging.getLogger(__name__)

RPDO1 = struct.Struct("<Hi")  # controlword, target position
TPDO1 = struct.Struct("<Hi")  # statusword, position actual value
TPDO2 = struct.Struct("<i")  # velocity actual value

NMT_OPERATIONAL = 0x05
_NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}


TPDO1_FRAME, TPDO2_FRAME, HEARTBEAT_FRAME, EMCY_FRAME = range(4)
"""What a frame routed to an axis is (``HeadWatch.read``'s ``routes``)."""


class Axis:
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
            arbitration_id=RPDO1_BASE + self.node_id, data=bytearray(RPDO1.size), is_extended_id=False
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


class HeadWatch:
    """The watchdogs of a head's axes and the fault they latch; see the module docstring.

    ``counts`` is the head's counter table: the watch adds to its ``tpdos``, ``superseded_tpdos``,
    ``missing_tpdos``, ``heartbeats``, ``emcys`` and ``faults``.
    """

    def __init__(self, name: str, can_settings: CanSettings, counts: dict[str, int]) -> None:
        self.name = name
        self.can_settings = can_settings
        self.fault: str | None = None
        self._counts = counts
        self._fault_axes: set[str] = set()  # the axes fault names
        self._collecting_faults = False  # True inside a read() that latched the first fault

    def read(
        self,
        events: deque[tuple[int, bytearray, tuple[int, float]]],
        routes: Mapping[int, tuple[Axis, int]],
        axes: Iterable[Axis],
        time: float,
        sync_index: int,
    ) -> None:
        """Take every frame of ``events`` (emptying it), then update and check each of ``axes``.

        ``events`` holds (COB-ID, data, (index, time) of the SYNC it followed); ``routes`` names
        the axis and kind of each COB-ID; ``sync_index`` is the index of the bus's latest SYNC.
        """
        self._collecting_faults = self.fault is None
        while events:
            can_id, data, (tag, tag_time) = events.popleft()
            axis, kind = routes[can_id]
            if kind == TPDO1_FRAME:
                if axis.pending_tpdo1 is not None:
                    self._counts["superseded_tpdos"] += 1
                axis.pending_tpdo1 = (data, tag, tag_time)
            elif kind == TPDO2_FRAME:
                if axis.pending_tpdo2 is not None:
                    self._counts["superseded_tpdos"] += 1
                axis.pending_tpdo2 = data
            elif kind == HEARTBEAT_FRAME:
                self._on_heartbeat(axis, data)
            else:
                self._on_emcy(axis, data)
        for axis in axes:
            self._update(axis, time, sync_index)
        self._collecting_faults = False

    def _on_heartbeat(self, axis: Axis, data: bytearray) -> None:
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

    def _on_emcy(self, axis: Axis, data: bytearray) -> None:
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

    def _update(self, axis: Axis, time: float, sync_index: int) -> None:
        """Apply the newest TPDOs of ``axis`` and run its watchdogs."""
        pending = axis.pending_tpdo1
        if pending is not None:
            axis.pending_tpdo1 = None
            data, tag, tag_time = pending
            if len(data) < TPDO1.size:
                self._set_fault(axis, f"TPDO1 of {len(data)} bytes, {TPDO1.size} mapped")
            else:
                statusword, counts = TPDO1.unpack_from(data)
                position = axis.scale.to_rad(counts)
                if not self.can_settings.velocity_pdo and axis.stamp is not None and tag_time > axis.stamp:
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
            if len(velocity) < TPDO2.size:
                self._set_fault(axis, f"TPDO2 of {len(velocity)} bytes, {TPDO2.size} mapped")
            else:
                axis.velocity = axis.scale.velocity_to_rad(TPDO2.unpack_from(velocity)[0])
        can_settings = self.can_settings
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

    def _set_fault(self, axis: Axis, what: str) -> None:
        """Latch the first fault of this activation, and the other axis' if the same ``read`` finds
        one too (a drives' process that died silences both at once: the message names both)."""
        if self.fault is None:
            self.fault = f"{axis.label}: {what}"
            self._fault_axes = {axis.label}
            self._counts["faults"] += 1
            log.error("%s: %s", self.name, self.fault)
        elif self._collecting_faults and axis.label not in self._fault_axes:
            self.fault += f"; {axis.label}: {what}"
            self._fault_axes.add(axis.label)
            log.error("%s: %s: %s", self.name, axis.label, what)


def _statusword_text(statusword: int) -> str:
    state = sm.decode_statusword(statusword)
    shown = f"'{state}'" if state is not None else "an undefined state"
    if statusword & sm.STATUS_FAULT:
        return f"drive fault: statusword 0x{statusword:04X} ({shown})"
    return f"the drive left 'operation enabled' for {shown} (statusword 0x{statusword:04X})"
