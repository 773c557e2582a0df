"""Settings of a ``can://`` pan-tilt head: two CiA 402 drives and the CAN bus they share.

``CanHeadConfig`` is what the runtime passes as ``DeviceContext.settings``
to ``open_can_head``: the bus timing (``can``) and one ``Cia402AxisSettings``
per axis.  The dataclasses follow the rig file's conventions
(``runtime.config``, ``drivers.fields``): frozen, every field a plain
``int``/``float``/``bool`` with a one-line ``doc`` and every number a range;
angles in radians.  ``CanSettings`` and ``Cia402AxisSettings`` check their
values when constructed (a ``FieldError`` naming the field: ``node_id``,
``max_bus_load``...); ``CanHeadConfig.validate()`` checks the two axes
against each other.

Node ids.  Every drive on one bus needs its own node id, and the two heads of
a rig usually share a bus: the defaults (pan 1, tilt 2) suit one head, so a
rig with two heads on one bus sets the second head's ids (the shipped rig
file: left 1/2, right 3/4).  A rig file with an id twice on one bus is refused
when loaded (``runtime.config``), and ``open_can_head`` refuses an id already
taken on the bus by another head.

Drive limits.  ``max_velocity_rad_s`` and ``max_acceleration_rad_s2`` are
written to the drive as its own limits, a backstop behind the runtime's
limiter: they must be at least the rig's ``[view.pan]``/``[view.tilt]``
limits (checked when a rig is loaded, and by ``open_can_head``), or the drive
would lag setpoints the runtime considers feasible and trip its following-error
window.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drivers.fields import FieldError, Settings, doc

# Quick stop option codes of CiA 402 (object 0x605A) this driver accepts: 1-3 stop on the
# slow-down, quick-stop or current-limit ramp, then switch on disabled; 5-7 the same ramps,
# then stay in 'quick stop active' (deactivate() then disables the voltage itself).
QUICK_STOP_OPTION_CODES = (1, 2, 3, 5, 6, 7)


@dataclass(frozen=True)
class Cia402AxisSettings(Settings):
    """One axis: its drive's node id, the encoder-to-angle scale and the drive's own limits."""

    node_id: int = field(
        default=1, metadata=doc("CANopen node id of the drive, distinct among all drives on the bus", 1, 127)
    )
    counts_per_rev: int = field(
        default=131072,
        metadata=doc("encoder counts per motor revolution (position units of 0x6064)", 1, 2**31 - 1),
    )
    gear_ratio: float = field(
        default=1.0, metadata=doc("motor revolutions per revolution of the head axis", 0.001, 10000.0)
    )
    direction: int = field(
        default=1,
        metadata=doc("+1 if counts increase with the head angle, -1 if they decrease (-1..1, not 0)", -1, 1),
    )
    zero_offset_rad: float = field(
        default=0.0, metadata=doc("head angle at which the drive's position reads 0 counts, rad", -10.0, 10.0)
    )
    following_error_window_rad: float = field(
        default=0.05, metadata=doc("drive faults when it lags its target by more (0x6065), rad", 1e-6, 10.0)
    )
    following_error_timeout_ms: int = field(
        default=10,
        metadata=doc(
            "a following error beyond the window faults the drive after this long (0x6066), ms", 0, 0xFFFF
        ),
    )
    max_velocity_rad_s: float = field(
        default=10.0,
        metadata=doc("drive's velocity limit (0x607F), >= the rig's axis limit, rad/s", 0.001, 1000.0),
    )
    max_acceleration_rad_s2: float = field(
        default=1000.0,
        metadata=doc(
            "drive's acceleration and deceleration limit (0x60C5/0x60C6), >= the rig's, rad/s^2", 0.001, 1e6
        ),
    )
    quick_stop_deceleration_rad_s2: float = field(
        default=2000.0, metadata=doc("deceleration of a quick stop (0x6085), rad/s^2", 0.001, 1e6)
    )
    quick_stop_option_code: int = field(
        default=2,
        metadata=doc(
            "0x605A: 1-3 stop then switch on disabled, 5-7 stop and stay in quick stop active", 1, 7
        ),
    )

    def check(self) -> None:
        if self.direction == 0:
            raise FieldError("direction", "must be +1 or -1", self.direction)
        if self.quick_stop_option_code not in QUICK_STOP_OPTION_CODES:
            raise FieldError(
                "quick_stop_option_code",
                f"must be one of {', '.join(map(str, QUICK_STOP_OPTION_CODES))}",
                self.quick_stop_option_code,
            )


@dataclass(frozen=True)
class CanSettings(Settings):
    """Timing, watchdogs and the bus-load budget of the CANopen link."""

    heartbeat_producer_ms: int = field(
        default=100, metadata=doc("each drive sends a heartbeat this often (0x1017), ms", 1, 0xFFFF)
    )
    heartbeat_timeout_s: float = field(
        default=0.35,
        metadata=doc(
            "no heartbeat from a drive for this long faults the head, > 1.5 heartbeat periods, s", 0.001, 60.0
        ),
    )
    tpdo_timeout_cycles: int = field(
        default=5,
        metadata=doc("no position from a drive for this many SYNCs faults the head, cycles", 1, 10_000),
    )
    sdo_timeout_s: float = field(
        default=0.3, metadata=doc("wait this long for each SDO answer while configuring, s", 0.001, 60.0)
    )
    state_timeout_s: float = field(
        default=1.0,
        metadata=doc("bound of each walk through the drive state machine (enable, stop), s", 0.001, 60.0),
    )
    max_bus_load: float = field(
        default=0.70,
        metadata=doc("refuse a configuration whose worst-case bus load is higher, fraction", 0.01, 1.0),
    )
    allow_overload: bool = field(
        default=False, metadata=doc("only warn, do not refuse, when max_bus_load is exceeded")
    )
    velocity_pdo: bool = field(
        default=False,
        metadata=doc("also map velocity actual (TPDO2); off: velocity from successive positions"),
    )

    def check(self) -> None:
        # A consumer timeout at or near the producer period trips on ordinary jitter.
        if not self.heartbeat_timeout_s > 1.5e-3 * self.heartbeat_producer_ms:
            raise FieldError(
                "heartbeat_timeout_s",
                f"must exceed 1.5 heartbeat periods ({1.5e-3 * self.heartbeat_producer_ms:g} s)",
                self.heartbeat_timeout_s,
            )


@dataclass(frozen=True)
class CanHeadConfig:
    """A ``can://`` head: the bus settings and its two drives (pan, then tilt)."""

    can: CanSettings = field(default_factory=CanSettings, metadata=doc("the CANopen link"))
    pan: Cia402AxisSettings = field(
        default_factory=lambda: Cia402AxisSettings(node_id=1), metadata=doc("the pan axis' drive")
    )
    tilt: Cia402AxisSettings = field(
        default_factory=lambda: Cia402AxisSettings(node_id=2), metadata=doc("the tilt axis' drive")
    )

    def validate(self) -> CanHeadConfig:
        """What the parts cannot check alone (they check their fields when constructed): the two
        drives need distinct node ids.  ``FieldError`` (``tilt.node_id``); returns self."""
        if self.pan.node_id == self.tilt.node_id:
            raise FieldError("tilt.node_id", "pan's node id too", self.tilt.node_id)
        return self
