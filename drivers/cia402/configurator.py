"""Configuring and starting a CAN head's drives: SDO, NMT and state-machine walks.

``DriveConfigurator`` does what ``Cia402Head`` asks of its drives outside the cycle, all of it
blocking (each SDO answer waited for, up to ``can.sdo_timeout_s``):

* ``plans`` builds each drive's configuration plan (``drivers.cia402.dictionary.configuration``:
  CSP, interpolation period, PDO mapping, heartbeat, limits...) and raises ``ConfigurationError``
  for one the settings cannot give;
* ``configure`` puts the drives in NMT pre-operational, checks each is a CiA 402 device (0x1000),
  disables every PDO it has, writes its plan, reads back every value and raises one
  ``ConfigurationError`` listing every mismatch, waits for a heartbeat (``DeviceTimeoutError``),
  and starts the drives (NMT operational);
* ``start`` starts the drives again (NMT operational), sets each drive's target to its actual
  position and walks its state machine to operation enabled (bounded by ``can.state_timeout_s``);
  if one fails, those already started are stopped again and the error raised;
* ``stop`` quick-stops each drive to switch on disabled (a SYNC with each statusword poll),
  disables the voltage if that fails, and puts the drives in NMT pre-operational; it never raises.

Errors name the drive and the object: an SDO refusal is a ``ConfigurationError`` while
configuring, a ``DeviceFaultError`` after; no answer a ``DeviceTimeoutError`` (``DeviceNotFoundError``
for the first, the device type); a failed send ``LinkBrokenError``.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Mapping, Sequence

import can
from canopen.nmt import NmtError
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.cia402 import statemachine as sm
from drivers.cia402.address import CanAddress
from drivers.cia402.axis_watch import Axis
from drivers.cia402.bus import SharedBus
from drivers.cia402.dictionary import (
    CIA402_DEVICE_TYPE,
    COB_ID_INVALID,
    PDO_COMMUNICATION,
    TPDO_NO_RTR,
    Write,
    configuration,
    expected_values,
    object_name,
)
from drivers.cia402.emcy import describe_error_code
from drivers.cia402.settings import CanSettings
from drivers.errors import (
    ConfigurationError,
    DeviceFaultError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    GazeloopError,
    LinkBrokenError,
)
from drivers.types import AxisLimits

log = logging.getLogger(__name__)

_MISSING_OBJECT = (0x06020000, 0x06090011)  # SDO aborts: object / sub-index does not exist


class DriveConfigurator:
    """The blocking SDO and NMT work on the drives of head ``name``; see the module docstring."""

    def __init__(self, name: str, address: CanAddress, can_settings: CanSettings, bus: SharedBus) -> None:
        self.name = name
        self.address = address
        self.can_settings = can_settings
        self._bus = bus

    def plans(
        self, axes: Sequence[Axis], limits: Sequence[AxisLimits], period: float
    ) -> dict[str, list[Write]]:
        """Each axis' configuration plan, by axis name."""
        return {
            axis.name: configuration(axis.settings, self.can_settings, axis_limits, period)
            for axis, axis_limits in zip(axes, limits, strict=True)
        }

    def configure(self, axes: Sequence[Axis], plans: Mapping[str, list[Write]]) -> None:
        """Pre-operational, check, write and verify ``plans``, wait for heartbeats, operational."""
        for axis in axes:
            self._nmt(axis, "PRE-OPERATIONAL")
        for axis in axes:
            self._check_device(axis)
        mismatches: list[str] = []
        for axis in axes:
            mismatches += self._read_back(axis, self._write_plan(axis, plans[axis.name]))
        if mismatches:
            raise ConfigurationError(
                f"{self.name}: the drives read back {len(mismatches)} values other than written: "
                + "; ".join(mismatches)
            )
        for axis in axes:
            self._wait_for_heartbeat(axis)
        for axis in axes:
            self._nmt(axis, "OPERATIONAL")

    def start(self, axes: Sequence[Axis], sync_index: int) -> None:
        """Operational, target = actual position, walk to operation enabled; ``sync_index``: the
        bus's latest SYNC, where each axis' watchdogs restart."""
        started: list[Axis] = []
        for axis in axes:
            self._nmt(axis, "OPERATIONAL")  # again after a deactivate() (which left them pre-operational)
        try:
            for axis in axes:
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

    def stop(self, axes: Sequence[Axis]) -> None:
        """Quick stop each drive (bounded), then NMT pre-operational.  Never raises."""
        for axis in axes:
            self._stop(axis)
        for axis in axes:
            try:
                self._nmt(axis, "PRE-OPERATIONAL")
            except GazeloopError as err:
                log.warning("%s: %s", self.name, err)

    def _sdo(
        self, axis: Axis, index: int, subindex: int, value: int | None = None, *, configuring: bool = True
    ) -> int:
        """Read (``value`` None) or write one object; errors translated, naming the axis and object.

        A refusal (SDO abort) is a ``ConfigurationError`` while ``configuring``, else a
        ``DeviceFaultError``; no answer a ``DeviceTimeoutError``; a failed send ``LinkBrokenError``.
        """
        try:
            return self._transfer(axis, index, subindex, value)
        except SdoAbortedError as err:
            raise self._refusal(axis, index, subindex, value, err, configuring) from None

    def _optional(self, axis: Axis, index: int, subindex: int) -> int | None:
        """Read an object the drive need not have: None if it does not exist (else as ``_sdo``)."""
        try:
            return self._transfer(axis, index, subindex, None)
        except SdoAbortedError as err:
            if err.code in _MISSING_OBJECT:
                return None
            raise self._refusal(axis, index, subindex, None, err, True) from None

    def _transfer(self, axis: Axis, index: int, subindex: int, value: int | None) -> int:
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
                f" within {self.can_settings.sdo_timeout_s:g} s"
            ) from None
        except (can.CanError, OSError) as err:
            raise LinkBrokenError(f"{axis.label}: CAN bus {self.address.key}: {err}") from None

    @staticmethod
    def _refusal(
        axis: Axis, index: int, subindex: int, value: int | None, err: SdoAbortedError, configuring: bool
    ) -> GazeloopError:
        assert axis.node is not None
        access = "read of" if value is None else f"write of {value} to"
        name = object_name(axis.node.object_dictionary, index, subindex)
        text = f"the drive refused the {access} {name}: {err}"
        if configuring:
            return ConfigurationError(f"{axis.label}: {text}")
        return DeviceFaultError(axis.label, text)

    def _nmt(self, axis: Axis, state: str) -> None:
        assert axis.node is not None
        try:
            axis.node.nmt.state = state
        except (can.CanError, OSError) as err:
            raise LinkBrokenError(f"{axis.label}: NMT {state}: CAN bus {self.address.key}: {err}") from None

    def _check_device(self, axis: Axis) -> None:
        try:
            device_type = self._sdo(axis, 0x1000, 0)
        except DeviceTimeoutError:
            raise DeviceNotFoundError(
                f"{axis.label}: no drive answers on {self.address.text or self.address.key}"
                f" (no SDO answer within {self.can_settings.sdo_timeout_s:g} s)"
            ) from None
        if device_type & 0xFFFF != CIA402_DEVICE_TYPE:
            raise ConfigurationError(
                f"{axis.label}: not a CiA 402 drive: device type 0x{device_type:08X}"
                f" (profile {device_type & 0xFFFF})"
            )

    def _write_plan(self, axis: Axis, plan: list[Write]) -> dict[tuple[int, int], int]:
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

    def _read_back(self, axis: Axis, expected: Mapping[tuple[int, int], int]) -> list[str]:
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

    def _wait_for_heartbeat(self, axis: Axis) -> None:
        assert axis.node is not None
        timeout = self.can_settings.heartbeat_timeout_s
        try:
            axis.node.nmt.wait_for_heartbeat(timeout)
        except NmtError:
            self._bus.check()
            raise DeviceTimeoutError(
                f"{axis.label}: no heartbeat within {timeout:g} s"
                f" of setting 0x1017 to {self.can_settings.heartbeat_producer_ms} ms"
            ) from None

    def _walk(self, axis: Axis, goal: sm.State, *, with_sync: bool = False) -> None:
        """Walk the drive of ``axis`` to ``goal``; ``with_sync``: a SYNC before each statusword read."""

        def read_statusword() -> int:
            if with_sync:
                self._bus.send_sync()
            return self._sdo(axis, 0x6041, 0, configuring=False)

        sm.walk(
            read_statusword,
            lambda controlword: self._sdo(axis, 0x6040, 0, controlword, configuring=False),
            goal,
            self.can_settings.state_timeout_s,
            axis.label,
            fault_detail=lambda: self._error_code_text(axis),
        )

    def _error_code_text(self, axis: Axis) -> str:
        """0x603F decoded, or "" if it cannot be read."""
        try:
            code = self._sdo(axis, 0x603F, 0, configuring=False)
        except GazeloopError:
            return ""
        return f"error code 0x{code:04X} {describe_error_code(code)}"

    def _stop(self, axis: Axis) -> None:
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
