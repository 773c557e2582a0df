"""CANopen emergency (EMCY) messages decoded into one line of text.

An EMCY (COB-ID 0x80 + node id) carries the error code (2 bytes, little
endian), the error register (object 0x1001, 1 byte) and 5 manufacturer
specific bytes.  Error codes are those of CiA 301 v4.2, Table 21 (the
classes ``xx00`` and the communication codes ``81xx``/``82xx``) and of the
drive profile, CiA 402 part 2 / IEC 61800-7-201 (the drive codes such as
0x2310 or 0x8611).  A code is named by its most specific match: the exact
code, then the code with its last digit dropped (``0x2311`` -> ``0x2310``),
then its sub-class (``0x23xx``), then its class (``0x2xxx``), and the text
adds the class when that is not already the name.
"""

from __future__ import annotations

from typing import NamedTuple

# Exact codes and sub-classes (low byte 00).  CiA 301 Table 21 first, then CiA 402's drive codes.
ERROR_CODES: dict[int, str] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2000: "current",
    0x2100: "current, device input side",
    0x2200: "current inside the device",
    0x2300: "current, device output side",
    0x3000: "voltage",
    0x3100: "mains voltage",
    0x3200: "voltage inside the device",
    0x3300: "output voltage",
    0x4000: "temperature",
    0x4100: "ambient temperature",
    0x4200: "device temperature",
    0x5000: "device hardware",
    0x6000: "device software",
    0x6100: "internal software",
    0x6200: "user software",
    0x6300: "data set",
    0x7000: "additional modules",
    0x8000: "monitoring",
    0x8100: "communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8200: "protocol error",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8230: "DAM MPDO not processed, destination object not available",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x9000: "external error",
    0xF000: "additional functions",
    0xFF00: "device specific",
    # CiA 402 drive codes
    0x2110: "short circuit or earth leakage (input)",
    0x2120: "earth leakage (input)",
    0x2130: "short circuit (input)",
    0x2211: "internal current no. 1",
    0x2212: "internal current no. 2",
    0x2213: "over-current in ramp function",
    0x2214: "over-current in the sequence",
    0x2220: "continuous over-current (device internal)",
    0x2230: "short circuit or earth leakage (device internal)",
    0x2240: "earth leakage (device internal)",
    0x2250: "short circuit (device internal)",
    0x2310: "continuous over-current",
    0x2320: "short circuit or earth leakage (motor side)",
    0x2330: "earth leakage (motor side)",
    0x2340: "short circuit (motor side)",
    0x3110: "mains over-voltage",
    0x3120: "mains under-voltage",
    0x3130: "phase failure",
    0x3140: "mains frequency",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x3230: "load error",
    0x3310: "output over-voltage",
    0x3320: "armature circuit",
    0x3330: "field circuit",
    0x4110: "excess ambient temperature",
    0x4120: "too low ambient temperature",
    0x4210: "excess device temperature",
    0x4220: "too low device temperature",
    0x4300: "drive temperature",
    0x4310: "excess drive temperature",
    0x4320: "too low drive temperature",
    0x4400: "supply temperature",
    0x4410: "excess supply temperature",
    0x4420: "too low supply temperature",
    0x5100: "supply",
    0x5110: "supply low voltage",
    0x5200: "control",
    0x5210: "measurement circuit",
    0x5220: "computing circuit",
    0x5300: "operating unit",
    0x5400: "power section",
    0x5410: "output stages",
    0x5420: "chopper",
    0x5430: "input stages",
    0x5440: "contacts",
    0x5450: "fuses",
    0x5500: "hardware memory",
    0x6010: "software reset (watchdog)",
    0x6310: "loss of parameters",
    0x6320: "parameter error",
    0x7110: "brake chopper",
    0x7120: "motor",
    0x7121: "motor blocked",
    0x7122: "motor error or commutation malfunction",
    0x7123: "motor tilted",
    0x7200: "measurement circuit",
    0x7300: "sensor",
    0x7301: "tacho fault",
    0x7302: "tacho wrong polarity",
    0x7303: "resolver 1 fault",
    0x7304: "resolver 2 fault",
    0x7305: "incremental sensor 1 fault",
    0x7306: "incremental sensor 2 fault",
    0x7307: "incremental sensor 3 fault",
    0x7310: "speed",
    0x7320: "position",
    0x7400: "computation circuit",
    0x7500: "communication",
    0x7510: "serial interface no. 1",
    0x7520: "serial interface no. 2",
    0x7600: "data storage (external)",
    0x8300: "torque control",
    0x8311: "excess torque",
    0x8312: "difficult start up",
    0x8313: "standstill torque",
    0x8321: "insufficient torque",
    0x8331: "torque fault",
    0x8400: "velocity speed controller",
    0x8500: "position controller",
    0x8600: "positioning controller",
    0x8611: "following error",
    0x8612: "reference limit",
    0x8700: "sync controller",
    0x8800: "winding controller",
    0xF001: "deceleration",
    0xF002: "sub-synchronous run",
    0xF003: "stroke operation",
    0xF004: "control",
}

# Error register (0x1001) bits, CiA 301 §7.5.2.2.
ERROR_REGISTER_BITS: tuple[str, ...] = (
    "generic",
    "current",
    "voltage",
    "temperature",
    "communication",
    "device profile specific",
    "reserved",
    "manufacturer specific",
)

_MASKS = (0xFFFF, 0xFFF0, 0xFF00, 0xF000)


def describe_error_code(code: int) -> str:
    """The meaning of ``code``: its most specific match, plus its class when that differs."""
    name = next((ERROR_CODES[code & m] for m in _MASKS if code & m in ERROR_CODES), None)
    if name is None:
        return "unknown error code"
    if code == 0:
        return name
    if code & 0xFF00 == 0xFF00:
        return name  # device specific: the class is the name
    family = ERROR_CODES.get(code & 0xF000)
    return name if family is None or family == name else f"{name} [{family}]"


def describe_error_register(register: int) -> str:
    """The set bits of an error register, comma-separated ("none" for 0)."""
    names = [text for bit, text in enumerate(ERROR_REGISTER_BITS) if register & (1 << bit)]
    return ", ".join(names) if names else "none"


class Emcy(NamedTuple):
    """One decoded emergency message."""

    code: int
    register: int
    manufacturer: bytes  # 5 bytes

    @classmethod
    def decode(cls, data: bytes | bytearray) -> Emcy:
        """Decode an EMCY payload; ``ValueError`` if it is shorter than code + register (3 bytes).

        CiA 301 EMCYs are 8 bytes; shorter ones (some devices) get their manufacturer bytes zero-padded.
        """
        if len(data) < 3:
            raise ValueError(f"an EMCY carries at least 3 bytes, this one {len(data)}")
        manufacturer = bytes(data[3:8]).ljust(5, b"\0")
        return cls(data[0] | data[1] << 8, data[2], manufacturer)

    @property
    def is_reset(self) -> bool:
        """Whether this EMCY reports that errors were cleared (code 0x0000), not an error."""
        return self.code == 0

    def text(self) -> str:
        """One line: ``EMCY 0x8611 following error [monitoring], error register 0x21 (...), data ...``."""
        return (
            f"EMCY 0x{self.code:04X} {describe_error_code(self.code)},"
            f" error register 0x{self.register:02X} ({describe_error_register(self.register)}),"
            f" manufacturer data {self.manufacturer.hex(' ')}"
        )
