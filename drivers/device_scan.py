"""What ``gazeloop devices`` lists: serial ports, USB devices and CAN interfaces, optionally probed.

``scan(probe)`` never raises for a missing library or an inaccessible
device: what cannot be listed is left out (with a debug log) and what cannot
be probed is marked with why.  With ``probe=True`` each serial port and each
USB device with a vendor-class interface gets a CPV handshake attempt
(0x00 + HELLO, SPEC.md C8.1) with a short timeout, in parallel; the ones that
answer CAPABILITIES are marked, with their firmware name and board serial.
Probing writes a HELLO to every port, which a non-CPV device may not like:
that is why it is opt-in.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

from drivers.cpv_link import VENDOR_CLASS, default_usb_backend, open_link
from drivers.errors import GazeloopError
from firmware_protocol import PROTOCOL_VERSION, MessageType, StreamDecoder, encode, message

log = logging.getLogger(__name__)

PROBE_TIMEOUT_S = 0.15
"""Per attempt: a device answers HELLO within 50 ms (C7.1); the rest is link latency and slack."""
PROBE_TRIES = 2
CAN_INTERFACES = (
    "socketcan",
    "pcan",
    "kvaser",
    "vector",
    "ixxat",
    "gs_usb",
    "cantact",
    "etas",
    "neovi",
    "canalystii",
    "nixnet",
)
"""python-can interfaces asked for their channels: real hardware only.  Left out: ``virtual`` and
``udp_multicast`` (always "present"), ``serial`` (every serial port, listed above already) and
``socketcand`` (listens 4 s for beacons)."""


@dataclass(frozen=True)
class FoundDevice:
    """One thing ``gazeloop devices`` saw.

    ``address`` is what to write in a rig file (``serial://...``,
    ``usb://VID:PID[/SERIAL]``, ``can://INTERFACE/CHANNEL``).
    ``vendor_class``: a USB device with a vendor-specific interface (a CPV
    board candidate).  ``answered``: ``None`` if not probed, else whether it
    answered the CPV handshake; ``detail`` says what it answered or why not.
    """

    kind: str
    address: str
    description: str
    vendor_class: bool = False
    answered: bool | None = None
    detail: str = ""


def _serial_ports() -> list[FoundDevice]:
    try:
        from serial.tools import list_ports
    except ImportError as err:
        log.debug("serial ports not listed: %s", err)
        return []
    found = []
    for info in sorted(list_ports.comports(), key=lambda p: p.device):
        text = info.description if info.description and info.description != "n/a" else ""
        if info.vid is not None and info.pid is not None:
            text = f"{text} [{info.vid:04x}:{info.pid:04x}]".strip()
        found.append(FoundDevice("serial", f"serial://{info.device}", text or "serial port"))
    return found


def _usb_string(device: Any, name: str) -> str | None:
    try:
        value = getattr(device, name)
    except Exception:  # no permission (ValueError "langid"), no such string, unplugged
        return None
    return str(value) if value else None


def _usb_devices(backend: object | None) -> list[FoundDevice]:
    try:
        import usb.core

        backend = backend if backend is not None else default_usb_backend()
        devices = list(usb.core.find(find_all=True, backend=backend))
    except (ImportError, GazeloopError, OSError, usb.core.USBError) as err:
        log.debug("USB devices not listed: %s", err)
        return []
    found = []
    for device in devices:
        vid, pid = device.idVendor, device.idProduct
        vendor = False
        try:
            # Descriptors only: no open, so no permission is needed for this.
            vendor = any(intf.bInterfaceClass == VENDOR_CLASS for cfg in device for intf in cfg)
        except Exception as err:
            log.debug("USB %04x:%04x descriptors: %s", vid, pid, err)
        serial_number = _usb_string(device, "serial_number")
        names = [n for n in (_usb_string(device, "manufacturer"), _usb_string(device, "product")) if n]
        text = " ".join(names) or "USB device (strings unreadable: no permission?)"
        address = f"usb://{vid:04x}:{pid:04x}" + (f"/{serial_number}" if serial_number else "")
        found.append(FoundDevice("usb", address, text, vendor_class=vendor))
    return found


def _can_interfaces() -> list[FoundDevice]:
    try:
        import can

        configs = can.detect_available_configs(interfaces=list(CAN_INTERFACES))
    except Exception as err:  # python-can missing, or an interface's detection failed
        log.debug("CAN interfaces not listed: %s", err)
        return []
    found = []
    for config in configs:
        interface, channel = config.get("interface"), config.get("channel")
        if interface is None or channel is None:
            continue
        found.append(FoundDevice("can", f"can://{interface}/{channel}", f"{interface} CAN interface"))
    return found


def probe_address(
    address: str, *, usb_backend: object | None = None, timeout: float = PROBE_TIMEOUT_S
) -> tuple[bool, str]:
    """Try the CPV handshake at ``address``: ``(answered, detail)``.  Never raises."""
    try:
        link = open_link(address, usb_backend=usb_backend)
    except GazeloopError as err:
        return False, str(err).partition(": ")[2] or str(err)
    try:
        import time

        decoder = StreamDecoder()
        for attempt in range(PROBE_TRIES):
            now_us = time.monotonic_ns() // 1000
            hello = message(
                "HELLO",
                seq=attempt,
                device_time_us=now_us,
                protocol_major=PROTOCOL_VERSION[0],
                protocol_minor=PROTOCOL_VERSION[1],
                host_time_us=now_us,
            )
            link.write(b"\x00" + encode(hello))
            deadline = time.monotonic() + timeout
            while (remaining := deadline - time.monotonic()) > 0:
                for msg in decoder.feed(link.read(4096, min(remaining, 0.02))):
                    if msg.type == MessageType.CAPABILITIES:
                        caps = msg.fields
                        return True, (
                            f"{caps['firmware_name']} {caps['firmware_major']}.{caps['firmware_minor']}"
                            f".{caps['firmware_patch']}, serial {caps['board_serial'] or '?'},"
                            f" {caps['sensor_width']}x{caps['sensor_height']} px,"
                            f" protocol {caps['protocol_major']}.{caps['protocol_minor']}"
                        )
        counts = decoder.counters
        if counts["bytes"]:
            return False, f"no CPV answer ({counts['bytes']} bytes, {counts['frames']} valid frames)"
        return False, "no answer"
    except GazeloopError as err:
        return False, str(err).partition(": ")[2] or str(err)
    finally:
        link.close()


def scan(
    probe: bool = False, *, usb_backend: object | None = None, timeout: float = PROBE_TIMEOUT_S
) -> list[FoundDevice]:
    """Serial ports, USB devices and CAN interfaces visible now; with ``probe``, handshake-tested.

    ``usb_backend`` replaces libusb-package's libusb (tests pass a
    ``SimUsbBackend``).  Only serial ports and vendor-class USB devices are
    probed; CAN interfaces are listed, not probed.
    """
    found = _serial_ports() + _usb_devices(usb_backend) + _can_interfaces()
    if not probe:
        return found
    candidates = [
        i for i, d in enumerate(found) if d.kind == "serial" or (d.kind == "usb" and d.vendor_class)
    ]
    if not candidates:
        return found
    with ThreadPoolExecutor(max_workers=min(8, len(candidates))) as pool:
        results = pool.map(
            lambda i: probe_address(found[i].address, usb_backend=usb_backend, timeout=timeout), candidates
        )
        for index, (answered, detail) in zip(candidates, results, strict=True):
            found[index] = replace(found[index], answered=answered, detail=detail)
    return found


def format_table(found: list[FoundDevice]) -> str:
    """A plain-text table of ``found`` (one line per device), or a line saying nothing was found."""
    if not found:
        return "no serial ports, USB devices or CAN interfaces found"
    rows = [("KIND", "ADDRESS", "DESCRIPTION", "CPV")]
    for d in found:
        if d.answered is None:
            mark = "vendor interface" if d.vendor_class else ""
        else:
            mark = f"yes: {d.detail}" if d.answered else f"no ({d.detail})" if d.detail else "no"
        rows.append((d.kind, d.address, d.description, mark))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [
        "  ".join(cell.ljust(widths[i]) if i < 3 else cell for i, cell in enumerate(r)).rstrip() for r in rows
    ]
    return "\n".join(lines)
