"""drivers.cpv_link: addresses, serial and USB byte links, one-line open errors."""

from __future__ import annotations

import pytest

from drivers.cpv_link import ByteLink, open_link, split_serial_address, udev_rule
from drivers.errors import (
    ConfigurationError,
    DeviceAccessError,
    DeviceBusyError,
    DeviceNotFoundError,
    LinkBrokenError,
)
from drivers.registry import parse_address
from sim_backends.links.device import EchoDevice
from sim_backends.links.tcp_server import TcpServer
from sim_backends.links.usb import SimUsbBackend, SimUsbDevice


def test_serial_address_keeps_pyserial_options_and_takes_ours() -> None:
    url, baud = split_serial_address(
        parse_address("serial://socket://h:1?logging=debug&baud=115200&rate=500")
    )
    assert (url, baud) == ("socket://h:1?logging=debug", 115200)
    assert split_serial_address(parse_address("serial:///dev/ttyACM0")) == ("/dev/ttyACM0", 921600)
    with pytest.raises(ConfigurationError, match="baud"):
        split_serial_address(parse_address("serial:///dev/ttyACM0?baud=fast"))
    with pytest.raises(ConfigurationError):
        open_link("tcp://localhost:1")


def test_loop_and_tcp_links_move_bytes_and_report_a_closed_peer() -> None:
    link = open_link("serial://loop://")
    assert isinstance(link, ByteLink)
    link.write(b"\x00abc")
    assert link.read(10, 0.5) == b"\x00abc"
    assert link.read(10, 0.01) == b""
    link.close()
    link.close()
    with pytest.raises(LinkBrokenError):
        link.read(1, 0.01)
    with TcpServer(EchoDevice) as server:
        tcp = open_link(f"serial://{server.url}")
        tcp.write(b"hello")
        got = b""
        for _ in range(50):
            got += tcp.read(100, 0.1)
            if got == b"hello":
                break
        assert got == b"hello"
        server.stop()
        with pytest.raises(LinkBrokenError):
            for _ in range(50):
                tcp.read(100, 0.1)
        tcp.close()


def test_serial_open_errors_are_one_line() -> None:
    with pytest.raises(DeviceNotFoundError, match="no such port /dev/gazeloop-nope"):
        open_link("serial:///dev/gazeloop-nope")
    with pytest.raises(ConfigurationError, match="not known"):
        open_link("serial://nosuchproto://x")


def test_usb_link_bulk_transfers_and_unplug() -> None:
    sim = SimUsbDevice(EchoDevice, rate=None, rx_rate=None)
    backend = SimUsbBackend([sim])
    link = open_link("usb://1209:0001/SIM0001", usb_backend=backend)
    link.write(b"0123456789")
    assert link.read(4, 0.5) == b"0123"  # a packet holds more: the rest is kept for the next read
    assert link.read(100, 0.5) == b"456789"
    assert link.read(100, 0.01) == b""
    with pytest.raises(DeviceBusyError, match="interface 0 of 1209:0001 is busy"):
        open_link("usb://1209:0001", usb_backend=backend)
    sim.unplug()
    with pytest.raises(LinkBrokenError):
        link.read(10, 0.05)
    link.close()
    with pytest.raises(DeviceNotFoundError, match="no USB device 1209:0001"):
        open_link("usb://1209:0001", usb_backend=backend)
    sim.replug()
    sim.permission_denied = True
    with pytest.raises(DeviceAccessError) as info:
        open_link("usb://1209:0001/SIM0001", usb_backend=backend)
    assert udev_rule(0x1209, 0x0001) in str(info.value) and isinstance(info.value, PermissionError)
    with pytest.raises(ConfigurationError, match="VID:PID"):
        open_link("usb://12090001", usb_backend=backend)
