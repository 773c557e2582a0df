"""``drivers.device_scan``: listing and probing with real pty, USB (through pyusb) and a scripted board."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from drivers import device_scan
from drivers.device_scan import FoundDevice, format_table, probe_address, scan
from sim_backends.links.device import EchoDevice
from sim_backends.links.pty_server import PtyServer
from sim_backends.links.usb import SimUsbBackend, SimUsbDevice
from tests.test_cpv_board import MiniFirmware


def test_probe_marks_the_board_that_answers(monkeypatch: pytest.MonkeyPatch) -> None:
    with PtyServer(MiniFirmware) as board, PtyServer(EchoDevice) as echo:
        ports = [
            SimpleNamespace(device=board.path, description="CPV board", vid=0x1209, pid=0x0001),
            SimpleNamespace(device=echo.path, description="n/a", vid=None, pid=None),
        ]
        monkeypatch.setattr("serial.tools.list_ports.comports", lambda: ports)
        monkeypatch.setattr(device_scan, "_can_interfaces", list)  # this machine's CAN is not the test's
        usb_board = SimUsbDevice(MiniFirmware, serial="B1")
        other = SimUsbDevice(EchoDevice, pid=0x0002, serial="E1")
        found = scan(probe=True, usb_backend=SimUsbBackend([usb_board, other]))
        listed = {d.address: d for d in found}
        assert listed[f"serial://{board.path}"].answered is True
        assert "mini 0.1.0, serial T1, 128x128 px" in listed[f"serial://{board.path}"].detail
        assert listed[f"serial://{echo.path}"].answered is False
        assert listed["usb://1209:0001/B1"].vendor_class and listed["usb://1209:0001/B1"].answered is True
        # The echo device is vendor-class too (SimUsbDevice's descriptors) but does not speak CPV.
        assert listed["usb://1209:0002/E1"].answered is False
        table = format_table(found)
        assert table.splitlines()[0].split() == ["KIND", "ADDRESS", "DESCRIPTION", "CPV"]
        assert "yes: mini" in table and len(table.splitlines()) == len(found) + 1


def test_scan_without_probe_and_an_empty_table(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("serial.tools.list_ports.comports", lambda: [])
    monkeypatch.setattr(device_scan, "_can_interfaces", list)
    found = scan(probe=False, usb_backend=SimUsbBackend([SimUsbDevice(EchoDevice)]))
    assert found == [FoundDevice("usb", "usb://1209:0001/SIM0001", "gazeloop simulated vision board", True)]
    assert "vendor interface" in format_table(found)
    assert format_table([]).startswith("no serial ports")


def test_probe_of_a_missing_or_locked_device_says_why() -> None:
    answered, detail = probe_address("serial:///dev/gazeloop-no-such-port")
    assert not answered and "no such port" in detail
    sim = SimUsbDevice(MiniFirmware)
    sim.permission_denied = True
    answered, detail = probe_address("usb://1209:0001", usb_backend=SimUsbBackend([sim]))
    assert not answered and "udev rule" in detail


def test_can_listing_never_raises() -> None:
    # python-can is installed; this machine may have no CAN interface at all.
    assert all(d.kind == "can" for d in device_scan._can_interfaces())
