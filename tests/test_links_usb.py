"""The simulated USB device through pyusb's own core (usb.core, usb.util) and our backend."""

from __future__ import annotations

import errno
import struct
import threading
import time
from collections.abc import Iterator

import pytest
import usb.core
import usb.util
from usb.backend import libusb1

from sim_backends.links import EchoDevice, LinkSchedule, ScriptedDevice
from sim_backends.links.usb import EP_IN, EP_OUT, SimUsbBackend, SimUsbDevice

VID, PID = 0x1209, 0xC0DE


class ManualClock:
    """A clock the test sets by hand."""

    def __init__(self, now: float = 0.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def sim() -> Iterator[SimUsbDevice]:
    device = SimUsbDevice(EchoDevice, vid=VID, pid=PID, serial="CPV-0042")
    yield device
    device.close()


@pytest.fixture
def backend(sim: SimUsbDevice) -> SimUsbBackend:
    return SimUsbBackend([sim])


def find(backend: SimUsbBackend) -> usb.core.Device:
    dev = usb.core.find(idVendor=VID, idProduct=PID, backend=backend)
    assert dev is not None
    return dev


def endpoints(dev: usb.core.Device) -> tuple[usb.core.Endpoint, usb.core.Endpoint]:
    """Configure, claim and return (OUT, IN) the way a host driver would."""
    dev.set_configuration()
    intf = dev.get_active_configuration()[(0, 0)]
    usb.util.claim_interface(dev, intf)
    out = usb.util.find_descriptor(
        intf, custom_match=lambda e: usb.util.endpoint_direction(e.bEndpointAddress) == usb.util.ENDPOINT_OUT
    )
    inp = usb.util.find_descriptor(
        intf, custom_match=lambda e: usb.util.endpoint_direction(e.bEndpointAddress) == usb.util.ENDPOINT_IN
    )
    return out, inp


def assert_usb_error(err: usb.core.USBError, code: int, errno_value: int) -> None:
    assert err.backend_error_code == code
    assert err.errno == errno_value


def test_enumerates_with_real_descriptors(backend: SimUsbBackend) -> None:
    dev = find(backend)
    assert (dev.bcdUSB, dev.bDeviceClass, dev.bMaxPacketSize0) == (0x0200, 0, 64)
    assert dev.speed == usb.util.SPEED_FULL
    cfg = dev[0]
    assert (cfg.bConfigurationValue, cfg.bNumInterfaces, cfg.wTotalLength) == (1, 1, 32)
    (intf,) = list(cfg)  # one interface, one alternate setting
    assert (intf.bInterfaceNumber, intf.bInterfaceClass, intf.bNumEndpoints) == (0, 0xFF, 2)
    eps = {e.bEndpointAddress: e for e in intf}
    assert set(eps) == {EP_OUT, EP_IN}
    for ep in eps.values():
        assert usb.util.endpoint_type(ep.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
        assert ep.wMaxPacketSize == 64
    assert usb.core.find(idVendor=VID, idProduct=PID + 1, backend=backend) is None


def test_golden_device_descriptor_bytes(backend: SimUsbBackend) -> None:
    dev = find(backend)
    raw = bytes(dev.ctrl_transfer(0x80, 0x06, 0x0100, 0, 18))  # GET_DESCRIPTOR(DEVICE)
    assert raw == bytes.fromhex("12 01 0002 00 00 00 40 0912 dec0 0001 01 02 03 01")
    config = bytes(dev.ctrl_transfer(0x80, 0x06, 0x0200, 0, 255))  # GET_DESCRIPTOR(CONFIGURATION)
    assert config == bytes.fromhex(
        "09 02 2000 01 01 00 80 32"  # configuration
        "09 04 00 00 02 ff 00 00 00"  # vendor interface
        "07 05 01 02 4000 00"  # bulk OUT
        "07 05 81 02 4000 00"  # bulk IN
    )


def test_strings_through_usb_util(backend: SimUsbBackend) -> None:
    dev = find(backend)
    assert usb.util.get_string(dev, dev.iSerialNumber) == "CPV-0042"
    assert dev.serial_number == "CPV-0042"
    assert dev.manufacturer == "gazeloop"
    assert dev.langids == (0x0409,)


def test_configurable_identity() -> None:
    sim = SimUsbDevice(EchoDevice, vid=0x16C0, pid=0x05DC, serial="X1")
    dev = usb.core.find(idVendor=0x16C0, idProduct=0x05DC, backend=SimUsbBackend([sim]))
    assert dev is not None and dev.serial_number == "X1"


def test_two_devices_are_told_apart_by_serial() -> None:
    a = SimUsbDevice(EchoDevice, vid=VID, pid=PID, serial="A")
    b = SimUsbDevice(EchoDevice, vid=VID, pid=PID, serial="B")
    found = list(usb.core.find(find_all=True, idVendor=VID, idProduct=PID, backend=SimUsbBackend([a, b])))
    assert sorted(d.serial_number for d in found) == ["A", "B"]
    assert found[0].address != found[1].address


def test_bulk_round_trip_respects_the_requested_length(backend: SimUsbBackend) -> None:
    out, inp = endpoints(find(backend))
    payload = bytes(range(256)) * 4
    assert out.write(payload) == len(payload)
    got = bytearray()
    while len(got) < len(payload):
        chunk = inp.read(100, timeout=1000)
        assert 0 < len(chunk) <= 100
        got += chunk
    assert bytes(got) == payload


def test_bandwidth_limit_is_honoured() -> None:
    n, rate = 20_000, 200_000.0
    sim = SimUsbDevice(lambda: ScriptedDevice([(0.0, b"\x33" * n)]), vid=VID, pid=PID, rate=rate)
    _, inp = endpoints(find(SimUsbBackend([sim])))
    start = time.monotonic()  # the IN bucket starts at the first read
    got = bytearray()
    while len(got) < n:
        got += inp.read(4096, timeout=1000)
    assert time.monotonic() - start >= n / rate
    assert bytes(got) == b"\x33" * n


def test_read_timeout_is_usb_timeout_error(backend: SimUsbBackend) -> None:
    _, inp = endpoints(find(backend))
    start = time.monotonic()
    with pytest.raises(usb.core.USBTimeoutError) as info:
        inp.read(64, timeout=30)
    assert time.monotonic() - start >= 0.03
    assert_usb_error(info.value, libusb1.LIBUSB_ERROR_TIMEOUT, errno.ETIMEDOUT)


def test_unplug_is_enodev_and_replug_is_a_new_device(sim: SimUsbDevice, backend: SimUsbBackend) -> None:
    dev = find(backend)
    out, inp = endpoints(dev)
    old_address = dev.address
    sim.unplug()
    for call in (lambda: out.write(b"x"), lambda: inp.read(64, timeout=100)):
        with pytest.raises(usb.core.USBError) as info:
            call()
        assert_usb_error(info.value, libusb1.LIBUSB_ERROR_NO_DEVICE, errno.ENODEV)
    assert usb.core.find(idVendor=VID, idProduct=PID, backend=backend) is None
    sim.replug()
    with pytest.raises(usb.core.USBError) as info:
        out.write(b"x")  # the old handle stays dead
    assert info.value.errno == errno.ENODEV
    usb.util.dispose_resources(dev)
    again = find(backend)
    assert again.address != old_address and sim.plug_count == 2
    out, inp = endpoints(again)
    out.write(b"fresh")
    assert bytes(inp.read(64, timeout=1000)) == b"fresh"


def test_unplug_wakes_a_blocked_read(sim: SimUsbDevice, backend: SimUsbBackend) -> None:
    _, inp = endpoints(find(backend))
    started = threading.Event()
    errors: list[BaseException] = []

    def reader() -> None:
        started.set()
        try:
            inp.read(64, timeout=5000)
        except usb.core.USBError as err:
            errors.append(err)

    thread = threading.Thread(target=reader)
    thread.start()
    started.wait(2.0)
    sim.unplug()
    thread.join(2.0)  # long before the 5 s timeout
    assert not thread.is_alive()
    assert len(errors) == 1 and errors[0].errno == errno.ENODEV


def test_permission_denied_on_open(sim: SimUsbDevice, backend: SimUsbBackend) -> None:
    sim.permission_denied = True
    dev = find(backend)  # enumeration needs no access, as with libusb on Linux
    with pytest.raises(usb.core.USBError) as info:
        dev.set_configuration()
    assert_usb_error(info.value, libusb1.LIBUSB_ERROR_ACCESS, errno.EACCES)
    # pyusb turns the failed language query into "no langid".
    with pytest.raises(ValueError, match="langid"):
        usb.util.get_string(dev, dev.iSerialNumber)


def test_interface_busy_on_claim(sim: SimUsbDevice, backend: SimUsbBackend) -> None:
    sim.interface_busy = True
    dev = find(backend)
    dev.set_configuration()
    with pytest.raises(usb.core.USBError) as info:
        usb.util.claim_interface(dev, 0)
    assert_usb_error(info.value, libusb1.LIBUSB_ERROR_BUSY, errno.EBUSY)


def test_a_second_handle_cannot_claim_a_claimed_interface(backend: SimUsbBackend) -> None:
    first = find(backend)
    endpoints(first)
    second = find(backend)
    with pytest.raises(usb.core.USBError) as info:
        usb.util.claim_interface(second, 0)
    assert info.value.errno == errno.EBUSY
    usb.util.dispose_resources(first)  # releases the claim
    usb.util.claim_interface(second, 0)


def test_kernel_driver_must_be_detached(sim: SimUsbDevice, backend: SimUsbBackend) -> None:
    sim.kernel_driver_attached = True
    dev = find(backend)
    assert dev.is_kernel_driver_active(0)
    with pytest.raises(usb.core.USBError) as info:
        usb.util.claim_interface(dev, 0)
    assert info.value.errno == errno.EBUSY
    dev.detach_kernel_driver(0)
    usb.util.claim_interface(dev, 0)


def test_unknown_requests_stall(backend: SimUsbBackend) -> None:
    dev = find(backend)
    with pytest.raises(usb.core.USBError) as info:
        dev.ctrl_transfer(0xC0, 0x42, 0, 0, 4)  # a vendor request this device does not define
    assert_usb_error(info.value, libusb1.LIBUSB_ERROR_PIPE, errno.EPIPE)


def test_injected_clock_drives_the_device() -> None:
    clock = ManualClock(100.0)
    sim = SimUsbDevice(
        lambda: ScriptedDevice([(1.0, b"late")]), vid=VID, pid=PID, rate=None, rx_rate=None, clock=clock
    )
    _, inp = endpoints(find(SimUsbBackend([sim])))
    with pytest.raises(usb.core.USBTimeoutError):
        inp.read(64, timeout=10)  # the first read anchors the script at t=100
    clock.now = 101.0
    assert bytes(inp.read(64, timeout=10)) == b"late"


def test_link_schedule_unplugs_and_replugs() -> None:
    clock = ManualClock(0.0)
    link = LinkSchedule([(1.0, 2.0)])
    # Unlimited rates: with a frozen clock a rate-limited bucket would never refill.
    sim = SimUsbDevice(EchoDevice, vid=VID, pid=PID, link=link, clock=clock, rate=None, rx_rate=None)
    backend = SimUsbBackend([sim])
    out, inp = endpoints(find(backend))
    clock.now = 1.5
    with pytest.raises(usb.core.USBError) as info:
        out.write(b"x")
    assert info.value.errno == errno.ENODEV
    assert usb.core.find(idVendor=VID, backend=backend) is None
    clock.now = 2.0
    out, inp = endpoints(find(backend))
    out.write(b"back")
    assert bytes(inp.read(64, timeout=100)) == b"back"
    assert sim.plug_count == 2
    sim.close()


def test_descriptor_objects_match_the_bytes(sim: SimUsbDevice, backend: SimUsbBackend) -> None:
    dev = find(backend)
    fields = struct.unpack("<BBHBBBBHHHBBBB", sim.device_descriptor())
    assert (dev.idVendor, dev.idProduct, dev.iSerialNumber) == (fields[7], fields[8], fields[12])
