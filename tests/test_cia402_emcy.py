"""drivers.cia402.emcy: EMCY payloads and error codes decoded into text."""

from __future__ import annotations

import pytest

from drivers.cia402.emcy import Emcy, describe_error_code, describe_error_register


@pytest.mark.parametrize(
    ("code", "text"),
    [
        (0x0000, "error reset or no error"),
        (0x1000, "generic error"),
        (0x8110, "CAN overrun (objects lost) [monitoring]"),
        (0x8120, "CAN in error passive mode [monitoring]"),
        (0x8130, "life guard or heartbeat error [monitoring]"),
        (0x8140, "recovered from bus off [monitoring]"),
        (0x8611, "following error [monitoring]"),
        (0x9000, "external error"),
        (0xFF00, "device specific"),
        (0xFF42, "device specific"),  # sub-class FFxx
        (0x2310, "continuous over-current [current]"),
        (0x2312, "continuous over-current [current]"),  # last digit dropped: 0x2310
        (0x2390, "current, device output side [current]"),  # sub-class 23xx
        (0x2A00, "current"),  # class 2xxx
        (0x3210, "DC link over-voltage [voltage]"),
        (0x4310, "excess drive temperature [temperature]"),
        (0x5530, "hardware memory [device hardware]"),
        (0x6180, "internal software [device software]"),
        (0x7305, "incremental sensor 1 fault [additional modules]"),
        (0x8250, "RPDO timeout [monitoring]"),
        (0xF001, "deceleration [additional functions]"),
        (0xA000, "unknown error code"),
    ],
)
def test_most_specific_match_first(code: int, text: str) -> None:
    assert describe_error_code(code) == text


def test_error_register_bits() -> None:
    assert describe_error_register(0) == "none"
    assert describe_error_register(0x21) == "generic, device profile specific"
    assert describe_error_register(0x91) == "generic, communication, manufacturer specific"
    assert describe_error_register(0x0E) == "current, voltage, temperature"


def test_decode_an_8_byte_emcy() -> None:
    emcy = Emcy.decode(bytes([0x11, 0x86, 0x21, 0x01, 0x02, 0x03, 0x04, 0x05]))
    assert emcy == Emcy(0x8611, 0x21, b"\x01\x02\x03\x04\x05")
    assert not emcy.is_reset
    assert emcy.text() == (
        "EMCY 0x8611 following error [monitoring], error register 0x21 (generic, device profile specific),"
        " manufacturer data 01 02 03 04 05"
    )


def test_a_short_emcy_is_padded_and_a_reset_is_recognised() -> None:
    emcy = Emcy.decode(bytearray([0x00, 0x00, 0x00]))
    assert emcy.manufacturer == b"\0" * 5
    assert emcy.is_reset
    assert emcy.text().startswith("EMCY 0x0000 error reset or no error, error register 0x00 (none)")


def test_an_emcy_needs_code_and_register() -> None:
    with pytest.raises(ValueError, match="at least 3 bytes"):
        Emcy.decode(b"\x11\x86")
