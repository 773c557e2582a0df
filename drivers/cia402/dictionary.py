"""What the head reads and writes on each drive: an object dictionary in code and the configuration plan.

``object_dictionary()`` holds exactly the objects the head uses (CiA 301
communication objects, CiA 402 drive objects), with their data types, so
canopen's SDO client encodes and decodes them.  ``configuration(...)`` is the
ordered list of SDO writes that ``Cia402Head.configure()`` sends to one drive
and then reads back (the last write of each object is its expected value):

* 0x6060 modes of operation = 8 (cyclic synchronous position);
* 0x60C2 interpolation time period = the loop period (value x 10^index s);
* the PDOs, each with CiA 301's sequence: disable (COB-ID bit 31), set the
  transmission type, clear the mapping (sub 0 = 0), map the objects, set
  the count, enable.  RPDO1 = controlword + target position, TPDO1 =
  statusword + position actual, TPDO2 = velocity actual; transmission type
  1 (TPDOs sent at every SYNC, RPDOs applied at the next SYNC);
* 0x1017 heartbeat producer time;
* 0x607D software position limits, 0x607F max profile velocity, 0x60C5 /
  0x60C6 max acceleration / deceleration, 0x6085 quick stop deceleration,
  0x605A quick stop option code, 0x6065 / 0x6066 following error window /
  time out, all converted with the axis' ``units.AxisScale``.

Before the plan, the head disables every PDO the drive has (``PDO_COMMUNICATION``;
not every drive has all four of each kind): a COB-ID may only change while its
PDO is disabled, and the PDOs the head does not use must stay silent.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt

from drivers.cia402.settings import CanSettings, Cia402AxisSettings
from drivers.cia402.units import AxisScale
from drivers.errors import ConfigurationError
from drivers.types import AxisLimits

# COB-ID bases of CiA 301's predefined connection set (+ node id, except SYNC).
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
HEARTBEAT_BASE = 0x700
COB_ID_INVALID = 1 << 31  # bit 31 of a PDO COB-ID: the PDO is disabled

CSP_MODE = 8
SYNCHRONOUS = 1  # PDO transmission type: every SYNC
CIA402_DEVICE_TYPE = 402  # low 16 bits of 0x1000 for a CiA 402 drive

# Mapping entries: index << 16 | subindex << 8 | bit length.
RPDO1_MAPPING = (0x6040_00_10, 0x607A_00_20)
TPDO1_MAPPING = (0x6041_00_10, 0x6064_00_20)
TPDO2_MAPPING = (0x606C_00_20,)

# Communication records of RPDO1-4 and TPDO1-4: all disabled before the plan re-enables three.
PDO_COMMUNICATION = (*range(0x1400, 0x1404), *range(0x1800, 0x1804))
TPDO_NO_RTR = 1 << 30  # bit 30 of a TPDO COB-ID: remote requests not allowed (drives may force it)

_VARIABLES: tuple[tuple[int, str, int], ...] = (
    (0x1000, "device type", dt.UNSIGNED32),
    (0x1001, "error register", dt.UNSIGNED8),
    (0x1017, "producer heartbeat time", dt.UNSIGNED16),
    (0x603F, "error code", dt.UNSIGNED16),
    (0x6040, "controlword", dt.UNSIGNED16),
    (0x6041, "statusword", dt.UNSIGNED16),
    (0x605A, "quick stop option code", dt.INTEGER16),
    (0x6060, "modes of operation", dt.INTEGER8),
    (0x6061, "modes of operation display", dt.INTEGER8),
    (0x6064, "position actual value", dt.INTEGER32),
    (0x6065, "following error window", dt.UNSIGNED32),
    (0x6066, "following error time out", dt.UNSIGNED16),
    (0x606C, "velocity actual value", dt.INTEGER32),
    (0x607A, "target position", dt.INTEGER32),
    (0x607F, "max profile velocity", dt.UNSIGNED32),
    (0x6085, "quick stop deceleration", dt.UNSIGNED32),
    (0x60C5, "max acceleration", dt.UNSIGNED32),
    (0x60C6, "max deceleration", dt.UNSIGNED32),
)
_RECORDS: tuple[tuple[int, str, tuple[tuple[int, str, int], ...]], ...] = (
    *(
        (
            index,
            f"{kind} communication parameter",
            ((1, "COB-ID", dt.UNSIGNED32), (2, "transmission type", dt.UNSIGNED8)),
        )
        for kind, first in (("RPDO", 0x1400), ("TPDO", 0x1800))
        for index in range(first, first + 4)
    ),
    *(
        (
            index,
            f"{kind} mapping parameter",
            (
                (0, "number of mapped objects", dt.UNSIGNED8),
                *((s, f"mapped object {s}", dt.UNSIGNED32) for s in range(1, 9)),
            ),
        )
        # all four of each kind: canopen's PDO classes pair every communication record with its mapping
        for kind, first in (("RPDO", 0x1600), ("TPDO", 0x1A00))
        for index in range(first, first + 4)
    ),
    (
        0x607D,
        "software position limit",
        ((1, "min position limit", dt.INTEGER32), (2, "max position limit", dt.INTEGER32)),
    ),
    (0x60C2, "interpolation time period", ((1, "value", dt.UNSIGNED8), (2, "index", dt.INTEGER8))),
)


def object_dictionary() -> ObjectDictionary:
    """A fresh dictionary of every object the head uses (one per node: canopen keeps values in it)."""
    od = ObjectDictionary()
    for index, name, data_type in _VARIABLES:
        od.add_object(_variable(name, index, 0, data_type))
    for index, name, members in _RECORDS:
        record = ODRecord(name, index)
        for subindex, member, data_type in members:
            record.add_member(_variable(member, index, subindex, data_type))
        od.add_object(record)
    return od


def _variable(name: str, index: int, subindex: int, data_type: int) -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type = data_type
    return var


def object_name(od: ObjectDictionary, index: int, subindex: int) -> str:
    """``0x607D:01 min position limit``: how errors name an object."""
    var = od.get_variable(index, subindex)
    return f"0x{index:04X}:{subindex:02X} {var.name if var is not None else '(not in the dictionary)'}"


class Write(NamedTuple):
    """One SDO download of the configuration."""

    index: int
    subindex: int
    value: int


def interpolation_period(period: float) -> tuple[int, int]:
    """(value, index) of 0x60C2 with ``value * 10**index == period`` exactly, value 1..255.

    The coarsest index that represents the period is chosen (1 ms -> (1, -3)).
    ``ConfigurationError`` if no such pair exists (a period that is not a
    whole number of 1..255 decimal units, e.g. 1/3 ms).
    """
    period_ns = round(period * 1e9)
    for index in range(0, -10, -1):
        unit_ns = 10 ** (9 + index)
        if period_ns % unit_ns == 0 and 1 <= period_ns // unit_ns <= 255:
            return period_ns // unit_ns, index
    raise ConfigurationError(
        f"the loop period {period * 1e3:g} ms cannot be written as the drives' interpolation period"
        " 0x60C2 (value 1..255 x 10^index s)"
    )


def pdo_writes(communication: int, mapping: int, cob_id: int, entries: Sequence[int]) -> list[Write]:
    """CiA 301's sequence for one PDO: disable, transmission type, clear, map, count, enable."""
    writes = [
        Write(communication, 1, COB_ID_INVALID | cob_id),
        Write(communication, 2, SYNCHRONOUS),
        Write(mapping, 0, 0),
    ]
    writes += [Write(mapping, sub, entry) for sub, entry in enumerate(entries, start=1)]
    writes += [Write(mapping, 0, len(entries)), Write(communication, 1, cob_id)]
    return writes


def configuration(
    axis: Cia402AxisSettings, can: CanSettings, limits: AxisLimits, period: float
) -> list[Write]:
    """The ordered SDO writes that configure the drive of ``axis`` (see the module docstring)."""
    node = axis.node_id
    scale = AxisScale.from_settings(axis)
    value, index = interpolation_period(period)
    low, high = scale.limits_to_counts(limits.min_position, limits.max_position)
    acceleration = scale.magnitude_to_counts(axis.max_acceleration_rad_s2)
    return [
        Write(0x6060, 0, CSP_MODE),
        Write(0x60C2, 1, value),
        Write(0x60C2, 2, index),
        *pdo_writes(0x1400, 0x1600, RPDO1_BASE + node, RPDO1_MAPPING),
        *pdo_writes(0x1800, 0x1A00, TPDO1_BASE + node, TPDO1_MAPPING),
        *(
            pdo_writes(0x1801, 0x1A01, TPDO2_BASE + node, TPDO2_MAPPING)
            if can.velocity_pdo
            else [Write(0x1801, 1, COB_ID_INVALID | (TPDO2_BASE + node))]  # off: not on the bus
        ),
        Write(0x1017, 0, can.heartbeat_producer_ms),
        Write(0x607D, 1, low),
        Write(0x607D, 2, high),
        Write(0x607F, 0, scale.magnitude_to_counts(axis.max_velocity_rad_s)),
        Write(0x60C5, 0, acceleration),
        Write(0x60C6, 0, acceleration),
        Write(0x6085, 0, scale.magnitude_to_counts(axis.quick_stop_deceleration_rad_s2)),
        Write(0x605A, 0, axis.quick_stop_option_code),
        Write(0x6065, 0, scale.magnitude_to_counts(axis.following_error_window_rad)),
        Write(0x6066, 0, axis.following_error_timeout_ms),
    ]


def expected_values(writes: Sequence[Write]) -> dict[tuple[int, int], int]:
    """(index, subindex) -> the value a drive must read back after ``writes`` (the last write wins).

    A write of the mode of operation (0x6060) also expects the mode display (0x6061) to show
    it: the drive runs the mode it was asked for.
    """
    expected = {(w.index, w.subindex): w.value for w in writes}
    if (0x6060, 0) in expected:
        expected[(0x6061, 0)] = expected[(0x6060, 0)]
    return expected
