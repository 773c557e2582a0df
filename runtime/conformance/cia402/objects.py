"""The CANopen side of a CiA 402 drive as the suite uses it: NMT, heartbeat, SDO abort and PDO
numbers, the PDO mappings it tests, and the object dictionary of the host's ``RemoteNode``."""

from __future__ import annotations

from collections.abc import Sequence

from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable, datatypes

from drivers.errors import ConfigurationError

# NMT commands (CiA 301) and the heartbeat states they lead to
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x82
HB_BOOT_UP, HB_STOPPED, HB_OPERATIONAL, HB_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
SYNC_COB_ID = 0x080
PDO_NOT_VALID = 1 << 31
ABORT_NO_OBJECT = 0x06020000
ABORT_NO_SUBINDEX = 0x06090011
MODE_CSP = 8
CSP_SUPPORTED_BIT = 1 << 7  # 0x6502

RPDO1_OBJECTS = ((0x6040, 0, 16), (0x607A, 0, 32))
TPDO1_OBJECTS = ((0x6041, 0, 16), (0x6064, 0, 32))
TPDO2_OBJECTS = ((0x606C, 0, 32),)

# ---------------------------------------------------------------- the object dictionary


def drive_object_dictionary() -> ObjectDictionary:
    """The objects of a CiA 402 drive this suite uses, as a master's dictionary for ``RemoteNode``.

    Built here rather than loaded from a vendor's EDS: the suite tests what the profile requires,
    whatever else a drive has.  PDO channels 1-4 (communication sub 0-2, mapping sub 0-8).
    """
    od = ObjectDictionary()

    def var(name: str, index: int, sub: int, kind: int, access: str) -> ODVariable:
        v = ODVariable(name, index, sub)
        v.data_type, v.access_type = kind, access
        return v

    def record(name: str, index: int, members: Sequence[tuple[str, int, str]]) -> None:
        rec = ODRecord(name, index)
        for sub, (member, kind, access) in enumerate(members):
            rec.add_member(var(member, index, sub, kind, access))
        od.add_object(rec)

    u8, u16, u32 = datatypes.UNSIGNED8, datatypes.UNSIGNED16, datatypes.UNSIGNED32
    i8, i16, i32 = datatypes.INTEGER8, datatypes.INTEGER16, datatypes.INTEGER32
    for name, index, kind, access in (
        ("Device type", 0x1000, u32, "ro"),
        ("Error register", 0x1001, u8, "ro"),
        ("Producer heartbeat time", 0x1017, u16, "rw"),
        ("Error code", 0x603F, u16, "ro"),
        ("Controlword", 0x6040, u16, "rw"),
        ("Statusword", 0x6041, u16, "ro"),
        ("Quick stop option code", 0x605A, i16, "rw"),
        ("Modes of operation", 0x6060, i8, "rw"),
        ("Modes of operation display", 0x6061, i8, "ro"),
        ("Position actual value", 0x6064, i32, "ro"),
        ("Following error window", 0x6065, u32, "rw"),
        ("Following error time out", 0x6066, u16, "rw"),
        ("Velocity actual value", 0x606C, i32, "ro"),
        ("Target position", 0x607A, i32, "rw"),
        ("Supported drive modes", 0x6502, u32, "ro"),
    ):
        od.add_object(var(name, index, 0, kind, access))
    record(
        "Identity object",
        0x1018,
        [("Highest sub-index", u8, "ro")]
        + [(n, u32, "ro") for n in ("Vendor-ID", "Product code", "Revision number", "Serial number")],
    )
    record(
        "Software position limit",
        0x607D,
        [("Highest sub-index", u8, "ro"), ("Min", i32, "rw"), ("Max", i32, "rw")],
    )
    record(
        "Interpolation time period",
        0x60C2,
        [("Highest sub-index", u8, "ro"), ("Value", u8, "rw"), ("Index", i8, "rw")],
    )
    for n in range(4):
        for comm, mapping, kind in ((0x1400, 0x1600, "RPDO"), (0x1800, 0x1A00, "TPDO")):
            record(
                f"{kind}{n + 1} communication parameter",
                comm + n,
                [("Highest sub-index", u8, "ro"), ("COB-ID", u32, "rw"), ("Transmission type", u8, "rw")],
            )
            record(
                f"{kind}{n + 1} mapping parameter",
                mapping + n,
                [("Number of mapped objects", u8, "rw")]
                + [(f"Mapped object {i}", u32, "rw") for i in range(1, 9)],
            )
    return od


def interpolation_period(period_s: float) -> tuple[int, int]:
    """``period_s`` as 0x60C2 (value 1..255, index -7..0, period = value * 10^index s), exactly.

    ``ConfigurationError`` if no such pair is exact to 1 ns (e.g. 1/3 ms).
    """
    for index in range(0, -8, -1):
        value = round(period_s / 10.0**index)
        if 1 <= value <= 255 and abs(value * 10.0**index - period_s) < 1e-9:
            return value, index
    raise ConfigurationError(f"--period {period_s:g} s is not value * 10^index s with value 1..255 (0x60C2)")
