"""Worst-case CAN bus load of the cyclic CiA 402 traffic, from the configuration alone.

Frame length.  A classical CAN data frame with ``n`` data bytes takes, with
worst-case bit stuffing (Davis, Burns, Bril, Lukkien, "Controller Area Network
(CAN) schedulability analysis: Refuted, revisited and revised", Real-Time
Systems 35(3), 2007, eq. (1): ``C = (g + 8n + 13 + floor((g + 8n - 1) / 4)) tau_bit``
with ``g`` = 34 stuffable header bits for 11-bit identifiers, 54 for 29-bit)::

    standard (11-bit id):  47 + 8n + floor((34 + 8n - 1) / 4)  bits
    extended (29-bit id):  67 + 8n + floor((54 + 8n - 1) / 4)  bits

including the 3-bit interframe space.  CANopen's predefined connection set
uses 11-bit identifiers only; the extended formula is there for a bus shared
with other traffic.

Traffic per cycle of period ``T`` on one bus: one SYNC (0 data bytes, no
counter); per drive one RPDO1 (controlword + target position, 6 bytes),
TPDO1 (statusword + position actual, 6 bytes) and, with ``can.velocity_pdo``,
TPDO2 (velocity actual, 4 bytes).  Plus per drive one heartbeat (1 byte) per
producer period.  SDO,
NMT and EMCY traffic is event-driven (configuration, faults) and not counted.
Load = bits per second / bit rate.

Worked numbers: SYNC 55, 6-byte PDO 115, 4-byte PDO 95, heartbeat 65 bits;
one head (two drives) at 1 kHz on 1 Mbit/s with 100 ms heartbeats is
``(55 + 2 * 230) * 1000 + 2 * 65 * 10 = 516 300`` bit/s, 51.6 %; with TPDO2,
``(55 + 2 * 325) * 1000 + 1300 = 706 300`` bit/s, 70.6 %, over the default
70 % budget.  Two heads on one 1 Mbit/s bus at 1 kHz need 97.5 % even without
TPDO2: give each head its own bus, or halve the rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from drivers.errors import ConfigurationError

SYNC_BYTES = 0
RPDO_BYTES = 6  # controlword (16) + target position (32)
TPDO1_BYTES = 6  # statusword (16) + position actual value (32)
TPDO2_BYTES = 4  # velocity actual value (32)
HEARTBEAT_BYTES = 1


def frame_bits(data_bytes: int, *, extended: bool = False) -> int:
    """Bits on the wire of one data frame with ``data_bytes`` (0..8), worst-case stuffing, with IFS."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classical CAN frame carries 0..8 data bytes, not {data_bytes}")
    g = 54 if extended else 34
    payload = 8 * data_bytes
    return g + payload + 13 + (g + payload - 1) // 4


class BusLoad(NamedTuple):
    """The computed load of one bus and the numbers it comes from."""

    bitrate: int  # bit/s
    period: float  # s, the cycle
    drives: int
    cycle_bits: int  # SYNC + every drive's PDOs, per cycle
    heartbeat_bits_per_s: float
    bits_per_s: float
    load: float  # fraction of the bit rate
    velocity_pdo: bool = False  # whether each drive also sends TPDO2

    def report(self) -> str:
        """One line with the numbers, for the log and for errors."""
        return (
            f"worst-case CAN bus load {100 * self.load:.1f}% of {self.bitrate / 1000:g} kbit/s:"
            f" per {1000 * self.period:g} ms cycle 1 SYNC ({frame_bits(SYNC_BYTES)} bit)"
            f" + {self.drives} drives x (RPDO {frame_bits(RPDO_BYTES)} + TPDO1 {frame_bits(TPDO1_BYTES)}"
            + (f" + TPDO2 {frame_bits(TPDO2_BYTES)}" if self.velocity_pdo else "")
            + f" bit) = {self.cycle_bits} bit;"
            f" heartbeats {self.heartbeat_bits_per_s:g} bit/s; total {self.bits_per_s:.0f} bit/s"
        )


def bus_load(
    bitrate: int, period: float, heartbeat_ms: Sequence[int], *, velocity_pdo: bool = False
) -> BusLoad:
    """The load of a bus cycling at ``period`` with one drive per entry of ``heartbeat_ms``.

    ``heartbeat_ms`` holds each drive's heartbeat producer time (0: no heartbeat);
    ``velocity_pdo``: every drive also sends TPDO2.
    """
    if bitrate <= 0 or period <= 0:
        raise ValueError("bitrate and period must be > 0")
    drives = len(heartbeat_ms)
    per_drive = frame_bits(RPDO_BYTES) + frame_bits(TPDO1_BYTES)
    if velocity_pdo:
        per_drive += frame_bits(TPDO2_BYTES)
    cycle_bits = frame_bits(SYNC_BYTES) + drives * per_drive
    heartbeat = sum(frame_bits(HEARTBEAT_BYTES) * 1000.0 / ms for ms in heartbeat_ms if ms > 0)
    bits_per_s = cycle_bits / period + heartbeat
    return BusLoad(
        bitrate, period, drives, cycle_bits, heartbeat, bits_per_s, bits_per_s / bitrate, velocity_pdo
    )


def check_bus_load(load: BusLoad, max_load: float, allow_overload: bool) -> str | None:
    """Raise ``ConfigurationError`` if ``load`` exceeds ``max_load`` and overload is not allowed.

    Returns a warning text when the limit is exceeded but allowed, else None.
    """
    if load.load <= max_load:
        return None
    text = f"{load.report()} exceeds can.max_bus_load = {100 * max_load:g}%"
    if not allow_overload:
        raise ConfigurationError(
            f"{text}: use fewer drives per bus, a longer period or a faster bus (or can.allow_overload)"
        )
    return text
