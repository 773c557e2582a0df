"""drivers.cia402.address: can:// addresses -> python-can Bus kwargs, and the errors of opening one."""

from __future__ import annotations

import can
import pytest
from can.interfaces import BACKENDS

from drivers.cia402.address import DEFAULT_BITRATE, open_bus, parse_can_address
from drivers.errors import BackendUnavailableError, ConfigurationError, DeviceNotFoundError
from drivers.registry import parse_address


def parse(text: str):
    return parse_can_address(parse_address(text))


@pytest.mark.parametrize(
    ("text", "interface", "channel", "bitrate"),
    [
        ("can://socketcan/can0", "socketcan", "can0", DEFAULT_BITRATE),
        ("can://slcan//dev/ttyACM1?bitrate=1000000", "slcan", "/dev/ttyACM1", 1_000_000),
        ("can://virtual/gz", "virtual", "gz", DEFAULT_BITRATE),
        ("can://pcan/PCAN_USBBUS1?bitrate=500000", "pcan", "PCAN_USBBUS1", 500_000),
        ("can://kvaser/0", "kvaser", "0", DEFAULT_BITRATE),
    ],
)
def test_interface_and_channel(text: str, interface: str, channel: str, bitrate: int) -> None:
    address = parse(text)
    assert (address.interface, address.channel, address.bitrate) == (interface, channel, bitrate)
    assert address.bus_kwargs() == {"interface": interface, "channel": channel, "bitrate": bitrate}
    assert address.key == f"{interface}/{channel}"


def test_options_are_converted_to_the_type_of_the_interface_parameter() -> None:
    address = parse("can://slcan//dev/ttyUSB0@115200?tty_baudrate=921600&rtscts=true&sleep_after_open=0.5")
    assert address.channel == "/dev/ttyUSB0@115200"
    assert address.bus_kwargs() == {
        "interface": "slcan",
        "channel": "/dev/ttyUSB0@115200",
        "bitrate": DEFAULT_BITRATE,
        "tty_baudrate": 921600,
        "rtscts": True,
        "sleep_after_open": 0.5,
    }
    assert parse("can://socketcan/can1?fd=off").options == {"fd": False}


def test_an_unknown_option_is_refused_with_the_ones_the_interface_takes() -> None:
    with pytest.raises(
        ConfigurationError, match=r"takes no option 'baud'; it takes: bitrate, .*tty_baudrate"
    ):
        parse("can://slcan//dev/ttyACM0?baud=115200")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("can://slcan//dev/ttyACM0?rtscts=maybe", "rtscts must be true or false"),
        ("can://slcan//dev/ttyACM0?tty_baudrate=fast", "tty_baudrate must be int"),
        ("can://virtual/x?bitrate=1M", "bitrate must be an integer"),
        ("can://virtual/x?bitrate=2000000", "outside 10000..1000000"),
        ("can://virtual", "expected can://INTERFACE/CHANNEL"),
        ("can://virtual/", "expected can://INTERFACE/CHANNEL"),
    ],
)
def test_malformed_addresses(text: str, match: str) -> None:
    with pytest.raises(ConfigurationError, match=match):
        parse(text)


def test_an_unknown_interface_lists_python_cans_interfaces() -> None:
    with pytest.raises(ConfigurationError, match="unknown CAN interface 'sockcan'") as info:
        parse("can://sockcan/can0")
    assert all(name in str(info.value) for name in can.VALID_INTERFACES)


def test_an_interface_whose_module_cannot_be_imported_is_unavailable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(BACKENDS, "gs_usb", ("gazeloop_no_such_module", "GsUsbBus"))
    with pytest.raises(BackendUnavailableError, match="python-can's gs_usb interface is unavailable") as info:
        parse("can://gs_usb/0")
    assert "\n" not in str(info.value)


def test_open_bus_opens_a_virtual_bus() -> None:
    bus = open_bus(parse("can://virtual/gazeloop-address-test"))
    try:
        assert isinstance(bus, can.BusABC)
    finally:
        bus.shutdown()


def test_open_bus_on_a_missing_serial_port_is_device_not_found() -> None:
    with pytest.raises(DeviceNotFoundError, match="cannot open it"):
        open_bus(parse("can://slcan//dev/gazeloop-no-such-tty"))


def test_a_missing_vendor_library_is_one_line_backend_unavailable(monkeypatch: pytest.MonkeyPatch) -> None:
    def missing_library(**kwargs: object) -> can.BusABC:
        raise can.CanInterfaceNotImplementedError(
            "Cannot import module can.interfaces.gs_usb: No module 'gs_usb'"
        )

    monkeypatch.setattr(can, "Bus", missing_library)
    with pytest.raises(BackendUnavailableError, match="interface unavailable") as info:
        open_bus(parse("can://virtual/x"))
    assert "\n" not in str(info.value) and info.value.__cause__ is None
