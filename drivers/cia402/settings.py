"""Settings of a ``can://`` pan-tilt head: two CiA 402 drives and the CAN bus they share.

``CanHeadConfig`` is what the runtime passes as ``DeviceContext.settings``
to ``open_can_head``: the bus timing (``can``) and one ``Cia402AxisSettings``
per axis.  The dataclasses follow the rig file's conventions
(``runtime.config``): frozen, every field a plain ``int``/``float``/``bool``
with a one-line ``doc`` in its metadata; angles in radians.
``CanHeadConfig.validate()`` raises ``ConfigurationError`` naming the first
bad field (``pan.node_id``, ``can.max_bus_load``...).

Node ids.  Every drive on one bus needs its own node id, and the two heads of
a rig usually share a bus: the defaults (pan 1, tilt 2) suit one head, so a
rig with two heads on one bus sets the second head's ids (the shipped rig
file: left 1/2, right 3/4).  ``open_can_head`` refuses an id already taken on
the bus by another head.

Drive limits.  ``max_velocity_rad_s`` and ``max_acceleration_rad_s2`` are
written to the drive as its own limits, a backstop behind the runtime's
limiter: they must be at least the rig's ``[view.pan]``/``[view.tilt]``
limits (checked by ``open_can_head``), or the drive would lag setpoints the
runtime considers feasible and trip its following-error window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivers.errors import ConfigurationError

# Quick stop option codes of CiA 402 (object 0x605A) this driver accepts: 1-3 stop on the
# slow-down, quick-stop or current-limit ramp, then switch on disabled; 5-7 the same ramps,
# then stay in 'quick stop active' (deactivate() then disables the voltage itself).
QUICK_STOP_OPTION_CODES = (1, 2, 3, 5, 6, 7)


def _doc(text: str) -> dict[str, str]:
    return {"doc": text}


@dataclass(frozen=True)
class Cia402AxisSettings:
    """One axis: its drive's node id, the encoder-to-angle scale and the drive's own limits."""

    node_id: int = field(
        default=1, metadata=_doc("CANopen node id of the drive, 1..127, distinct among all drives on the bus")
    )
    counts_per_rev: int = field(
        default=131072, metadata=_doc("encoder counts per motor revolution (position units of 0x6064)")
    )
    gear_ratio: float = field(
        default=1.0, metadata=_doc("motor revolutions per revolution of the head axis, > 0")
    )
    direction: int = field(
        default=1, metadata=_doc("+1 if counts increase with the head angle, -1 if they decrease")
    )
    zero_offset_rad: float = field(
        default=0.0, metadata=_doc("head angle at which the drive's position reads 0 counts, rad")
    )
    following_error_window_rad: float = field(
        default=0.05, metadata=_doc("drive faults when it lags its target by more (0x6065), rad")
    )
    following_error_timeout_ms: int = field(
        default=10,
        metadata=_doc("a following error beyond the window faults the drive after this long (0x6066), ms"),
    )
    max_velocity_rad_s: float = field(
        default=10.0, metadata=_doc("drive's velocity limit (0x607F), >= the rig's axis limit, rad/s")
    )
    max_acceleration_rad_s2: float = field(
        default=1000.0,
        metadata=_doc("drive's acceleration and deceleration limit (0x60C5/0x60C6), >= the rig's, rad/s^2"),
    )
    quick_stop_deceleration_rad_s2: float = field(
        default=2000.0, metadata=_doc("deceleration of a quick stop (0x6085), rad/s^2")
    )
    quick_stop_option_code: int = field(
        default=2,
        metadata=_doc("0x605A: 1-3 stop then switch on disabled, 5-7 stop and stay in quick stop active"),
    )

    def validate(self, name: str) -> Cia402AxisSettings:
        """Check every field; ``name`` prefixes the field in the error (``pan``).  Returns self."""
        if not 1 <= self.node_id <= 127:
            raise ConfigurationError(f"{name}.node_id: {self.node_id} is outside 1..127")
        if not 1 <= self.counts_per_rev <= 2**31 - 1:
            raise ConfigurationError(f"{name}.counts_per_rev: {self.counts_per_rev} is outside 1..2^31-1")
        if self.direction not in (1, -1):
            raise ConfigurationError(f"{name}.direction: must be +1 or -1, got {self.direction}")
        for key in (
            "gear_ratio",
            "following_error_window_rad",
            "max_velocity_rad_s",
            "max_acceleration_rad_s2",
            "quick_stop_deceleration_rad_s2",
        ):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ConfigurationError(f"{name}.{key}: must be a finite number > 0, got {value!r}")
        if not math.isfinite(self.zero_offset_rad):
            raise ConfigurationError(f"{name}.zero_offset_rad: must be finite, got {self.zero_offset_rad!r}")
        if not 0 <= self.following_error_timeout_ms <= 0xFFFF:
            raise ConfigurationError(
                f"{name}.following_error_timeout_ms: {self.following_error_timeout_ms} is outside 0..65535"
            )
        if self.quick_stop_option_code not in QUICK_STOP_OPTION_CODES:
            raise ConfigurationError(
                f"{name}.quick_stop_option_code: {self.quick_stop_option_code} is not one of"
                f" {', '.join(map(str, QUICK_STOP_OPTION_CODES))}"
            )
        return self


@dataclass(frozen=True)
class CanSettings:
    """Timing, watchdogs and the bus-load budget of the CANopen link."""

    heartbeat_producer_ms: int = field(
        default=100, metadata=_doc("each drive sends a heartbeat this often (0x1017), ms, 1..65535")
    )
    heartbeat_timeout_s: float = field(
        default=0.35, metadata=_doc("no heartbeat from a drive for this long faults the head, s")
    )
    tpdo_timeout_cycles: int = field(
        default=5, metadata=_doc("no position from a drive for this many SYNCs faults the head, cycles")
    )
    sdo_timeout_s: float = field(
        default=0.3, metadata=_doc("wait this long for each SDO answer while configuring, s")
    )
    state_timeout_s: float = field(
        default=1.0, metadata=_doc("bound of each walk through the drive state machine (enable, stop), s")
    )
    max_bus_load: float = field(
        default=0.70, metadata=_doc("refuse a configuration whose worst-case bus load is higher, 0..1")
    )
    allow_overload: bool = field(
        default=False, metadata=_doc("only warn, do not refuse, when max_bus_load is exceeded")
    )
    velocity_pdo: bool = field(
        default=False,
        metadata=_doc("also map velocity actual (TPDO2); off: velocity from successive positions"),
    )

    def validate(self, name: str = "can") -> CanSettings:
        """Check every field; raise ``ConfigurationError`` naming the first bad one.  Returns self."""
        if not 1 <= self.heartbeat_producer_ms <= 0xFFFF:
            raise ConfigurationError(
                f"{name}.heartbeat_producer_ms: {self.heartbeat_producer_ms} is outside 1..65535"
            )
        # A consumer timeout at or near the producer period trips on ordinary jitter.
        if not self.heartbeat_timeout_s > 1.5e-3 * self.heartbeat_producer_ms:
            raise ConfigurationError(
                f"{name}.heartbeat_timeout_s: {self.heartbeat_timeout_s} s must exceed 1.5 heartbeat"
                f" periods ({1.5e-3 * self.heartbeat_producer_ms:g} s)"
            )
        if self.tpdo_timeout_cycles < 1:
            raise ConfigurationError(
                f"{name}.tpdo_timeout_cycles: must be >= 1, got {self.tpdo_timeout_cycles}"
            )
        for key in ("sdo_timeout_s", "state_timeout_s"):
            value = getattr(self, key)
            if not 0 < value <= 60:
                raise ConfigurationError(f"{name}.{key}: must lie in (0, 60] s, got {value!r}")
        if not 0 < self.max_bus_load <= 1:
            raise ConfigurationError(f"{name}.max_bus_load: must lie in (0, 1], got {self.max_bus_load!r}")
        return self


@dataclass(frozen=True)
class CanHeadConfig:
    """A ``can://`` head: the bus settings and its two drives (pan, then tilt)."""

    can: CanSettings = field(default_factory=CanSettings, metadata=_doc("the CANopen link"))
    pan: Cia402AxisSettings = field(
        default_factory=lambda: Cia402AxisSettings(node_id=1), metadata=_doc("the pan axis' drive")
    )
    tilt: Cia402AxisSettings = field(
        default_factory=lambda: Cia402AxisSettings(node_id=2), metadata=_doc("the tilt axis' drive")
    )

    def validate(self) -> CanHeadConfig:
        """Check every field; raise ``ConfigurationError`` naming the first bad one.  Returns self."""
        self.can.validate("can")
        self.pan.validate("pan")
        self.tilt.validate("tilt")
        if self.pan.node_id == self.tilt.node_id:
            raise ConfigurationError(f"tilt.node_id: {self.tilt.node_id} is pan's node id too")
        return self
