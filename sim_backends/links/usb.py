"""A simulated USB device behind a pyusb backend, so a pyusb host driver runs unchanged.

``SimUsbBackend`` implements pyusb's ``IBackend``; pass it as ``backend=`` to
``usb.core.find`` and everything above it is pyusb's own code: descriptor
parsing, configuration, interface claiming, ``usb.util.get_string``,
endpoint reads and writes.  The device answers standard control requests
from real descriptor bytes:

* device: USB 2.0, full speed, class 0 (per interface), EP0 64 bytes,
  configurable VID:PID (default 1209:0001, a pid.codes test id), strings
  1 manufacturer, 2 product, 3 serial number, language 0x0409;
* one configuration (value 1, bus powered, 100 mA) with one vendor-class
  interface (0xFF/0x00/0x00, number 0, alternate 0) and two bulk endpoints,
  OUT ``EP_OUT`` (0x01) and IN ``EP_IN`` (0x81), 64-byte packets.

Bulk OUT data goes to the ``ByteDevice``'s ``receive``; a bulk IN read
returns what its ``transmit`` gives, at most the requested length and within
the link budget (``RateLimiter``, 1 MB/s each way by default).  A read
completes with whatever the device has as soon as it has anything (as a
short packet ends a transfer) and otherwise waits for it until its timeout
(pyusb's milliseconds; 0 waits forever); a write takes its transmit time.

Errors are what the libusb 1.0 backend raises, with its codes and errnos
(``usb.core.USBError``; ``backend_error_code`` is the ``LIBUSB_ERROR_*``
value, ``errno`` the matching errno):

========================  ======================  ==========  =====================
situation                 code                    errno       raised by
========================  ======================  ==========  =====================
unplugged                 LIBUSB_ERROR_NO_DEVICE  ENODEV      every call on a handle
permission denied         LIBUSB_ERROR_ACCESS     EACCES      open (and so strings)
interface busy            LIBUSB_ERROR_BUSY       EBUSY       claim
nothing within timeout    LIBUSB_ERROR_TIMEOUT    ETIMEDOUT   read, write (USBTimeoutError)
unsupported request       LIBUSB_ERROR_PIPE       EPIPE       control transfer (a stall)
no such config/intf/ep    LIBUSB_ERROR_NOT_FOUND  ENOENT      set/claim/transfer
========================  ======================  ==========  =====================

Unplug and replug are like a cable: an unplugged device is not enumerated and
its handles are dead for good; a replugged one is a new device (new address,
fresh ``ByteDevice`` from the factory) that must be found and opened again.
A ``LinkSchedule`` can do the same on a timetable.

Time.  ``clock`` (default ``time.monotonic``) gives the ``now`` passed to the
device and to the rate limiters; waits (read timeouts, the device's
``next_event``) are real-time waits of the corresponding length, so with a
virtual clock a read returns what the device has at the clock's current
time, or times out after its timeout in real time.  The rate limits are in
that clock's time too: with a clock that does not advance, a rate-limited
bucket never refills, so pass ``rate=None, rx_rate=None`` (or advance it).
"""

from __future__ import annotations

import array
import errno
import itertools
import math
import struct
import threading
import time
from collections.abc import Callable, Iterable
from types import SimpleNamespace
from typing import Any

import usb.backend
import usb.core
from usb.backend import libusb1 as _libusb1  # only its constants: importing it loads no library

from sim_backends.links.device import ByteDevice, DeviceFactory
from sim_backends.links.faults import LinkSchedule
from sim_backends.links.rate import USB_FULL_SPEED_RATE, RateLimiter

EP_OUT = 0x01
"""Address of the bulk OUT endpoint (host -> device)."""
EP_IN = 0x81
"""Address of the bulk IN endpoint (device -> host)."""
MAX_PACKET = 64
"""wMaxPacketSize of both bulk endpoints and EP0 (full speed)."""
INTERFACE = 0
"""bInterfaceNumber of the vendor interface."""
CONFIGURATION = 1
"""bConfigurationValue of the only configuration."""
LANGID_EN_US = 0x0409

_SPEED_FULL = 2  # libusb_speed LIBUSB_SPEED_FULL (usb.util.SPEED_FULL)

# The libusb 1.0 backend's messages and errnos for the codes used here.
_ERRORS: dict[int, tuple[str, int | None]] = {
    _libusb1.LIBUSB_ERROR_IO: ("Input/output error", errno.EIO),
    _libusb1.LIBUSB_ERROR_INVALID_PARAM: ("Invalid parameter", errno.EINVAL),
    _libusb1.LIBUSB_ERROR_ACCESS: ("Access denied (insufficient permissions)", errno.EACCES),
    _libusb1.LIBUSB_ERROR_NO_DEVICE: ("No such device (it may have been disconnected)", errno.ENODEV),
    _libusb1.LIBUSB_ERROR_NOT_FOUND: ("Entity not found", errno.ENOENT),
    _libusb1.LIBUSB_ERROR_BUSY: ("Resource busy", errno.EBUSY),
    _libusb1.LIBUSB_ERROR_TIMEOUT: ("Operation timed out", errno.ETIMEDOUT),
    _libusb1.LIBUSB_ERROR_PIPE: ("Pipe error", errno.EPIPE),
}


_DEVICE_FIELDS = (
    "bLength",
    "bDescriptorType",
    "bcdUSB",
    "bDeviceClass",
    "bDeviceSubClass",
    "bDeviceProtocol",
    "bMaxPacketSize0",
    "idVendor",
    "idProduct",
    "bcdDevice",
    "iManufacturer",
    "iProduct",
    "iSerialNumber",
    "bNumConfigurations",
)
_CONFIG_FIELDS = (
    "bLength",
    "bDescriptorType",
    "wTotalLength",
    "bNumInterfaces",
    "bConfigurationValue",
    "iConfiguration",
    "bmAttributes",
    "bMaxPower",
)
_INTERFACE_FIELDS = (
    "bLength",
    "bDescriptorType",
    "bInterfaceNumber",
    "bAlternateSetting",
    "bNumEndpoints",
    "bInterfaceClass",
    "bInterfaceSubClass",
    "bInterfaceProtocol",
    "iInterface",
)
_ENDPOINT_FIELDS = (
    "bLength",
    "bDescriptorType",
    "bEndpointAddress",
    "bmAttributes",
    "wMaxPacketSize",
    "bInterval",
)


def _error(code: int) -> usb.core.USBError:
    message, err = _ERRORS[code]
    if code == _libusb1.LIBUSB_ERROR_TIMEOUT:
        return usb.core.USBTimeoutError(message, code, err)
    return usb.core.USBError(message, code, err)


# Bus addresses 2..127 (1 is the root hub), shared by every simulated device
# so two of them never compare equal in pyusb (it compares bus and address).
_addresses = itertools.cycle(range(2, 128))
_addresses_lock = threading.Lock()


def _next_address() -> int:
    with _addresses_lock:
        return next(_addresses)


def _string_descriptor(text: str) -> bytes:
    encoded = text.encode("utf-16-le")
    if len(encoded) > 252:
        raise ValueError(f"a string descriptor holds at most 126 UTF-16 units: {text!r}")
    return bytes([2 + len(encoded), 3]) + encoded


class SimUsbDevice:
    """One simulated USB device: descriptors, the ``ByteDevice`` behind its endpoints, fault switches.

    ``device_factory`` is called at each plug-in (and bus reset) for a
    fresh device.  ``rate``/``rx_rate`` are the IN and OUT link rates in
    bytes/s (``None``: unlimited).

    Fault switches, settable at any time from any thread:
    ``permission_denied`` (open fails with EACCES, as without a udev rule),
    ``interface_busy`` (another process holds the interface: claim fails
    with EBUSY), ``kernel_driver_attached`` (claim fails with EBUSY until
    ``detach_kernel_driver``).  ``unplug``/``replug`` pull and reinsert the
    cable; ``link`` pulls it on a timetable.
    """

    def __init__(
        self,
        device_factory: DeviceFactory,
        *,
        vid: int = 0x1209,
        pid: int = 0x0001,
        serial: str = "SIM0001",
        manufacturer: str = "gazeloop",
        product: str = "simulated vision board",
        bcd_device: int = 0x0100,
        rate: float | None = USB_FULL_SPEED_RATE,
        rx_rate: float | None = USB_FULL_SPEED_RATE,
        burst: int | None = None,
        link: LinkSchedule | None = None,
        clock: Callable[[], float] = time.monotonic,
        plugged: bool = True,
    ) -> None:
        if not (0 <= vid <= 0xFFFF and 0 <= pid <= 0xFFFF):
            raise ValueError(f"VID and PID are 16-bit, got {vid:#x}:{pid:#x}")
        self._factory = device_factory
        self.vid, self.pid, self.serial = vid, pid, serial
        self._strings = {1: manufacturer, 2: product, 3: serial}
        for text in self._strings.values():
            _string_descriptor(text)  # reject an over-long string now, not at enumeration
        self._device_bytes = struct.pack(
            "<BBHBBBBHHHBBBB", 18, 1, 0x0200, 0, 0, 0, MAX_PACKET, vid, pid, bcd_device, 1, 2, 3, 1
        )
        interface = struct.pack("<BBBBBBBBB", 9, 4, INTERFACE, 0, 2, 0xFF, 0x00, 0x00, 0)
        ep_out = struct.pack("<BBBBHB", 7, 5, EP_OUT, 0x02, MAX_PACKET, 0)
        ep_in = struct.pack("<BBBBHB", 7, 5, EP_IN, 0x02, MAX_PACKET, 0)
        body = interface + ep_out + ep_in
        # Bus powered (0x80), 50 x 2 mA.
        config = struct.pack("<BBHBBBBB", 9, 2, 9 + len(body), 1, CONFIGURATION, 0, 0x80, 50)
        self._config_bytes = config + body
        self._tx = RateLimiter(rate, burst=burst)
        self._rx = RateLimiter(rx_rate, burst=burst)
        self._link = link
        self._clock = clock
        self._cond = threading.Condition(threading.RLock())
        self._manual_plugged = plugged
        self._present = False
        self._generation = 0
        self._address = 0
        self._device: ByteDevice | None = None
        self._config_value = CONFIGURATION
        self._claims: dict[int, _Handle] = {}
        self.permission_denied = False
        self.interface_busy = False
        self.kernel_driver_attached = False
        self.plug_count = 0
        """How many times the device was plugged in (sessions started)."""
        self._unsubscribe = link.subscribe(self._wake) if link is not None else None
        with self._cond:
            self._sync(clock())

    # -- descriptors ---------------------------------------------------------

    def device_descriptor(self) -> bytes:
        """The 18-byte device descriptor."""
        return self._device_bytes

    def configuration_descriptor(self) -> bytes:
        """The configuration descriptor with its interface and endpoint descriptors (32 bytes)."""
        return self._config_bytes

    def string_descriptor(self, index: int) -> bytes | None:
        """String descriptor ``index`` (0: the language table), or ``None`` if there is none."""
        if index == 0:
            return struct.pack("<BBH", 4, 3, LANGID_EN_US)
        text = self._strings.get(index)
        return None if text is None else _string_descriptor(text)

    # -- plugging ------------------------------------------------------------

    @property
    def plugged(self) -> bool:
        """True while the device is on the bus (enumerable)."""
        with self._cond:
            self._sync(self._clock())
            return self._present

    @property
    def address(self) -> int:
        """The bus address of the current plug-in (0 while unplugged)."""
        return self._address if self._present else 0

    @property
    def device(self) -> ByteDevice | None:
        """The ``ByteDevice`` of the current plug-in (``None`` while unplugged)."""
        return self._device

    def unplug(self) -> None:
        """Pull the cable: the device leaves the bus; open handles fail with ENODEV from now on."""
        with self._cond:
            self._manual_plugged = False
            self._sync(self._clock())

    def replug(self) -> None:
        """Plug the cable back: a new device on the bus (new address, fresh ``ByteDevice``)."""
        with self._cond:
            self._manual_plugged = True
            self._sync(self._clock())

    def close(self) -> None:
        """Detach from the link schedule (the device object stays usable otherwise)."""
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None

    def _wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def _sync(self, now: float) -> None:
        """Bring ``_present`` in line with the manual switch and the link (lock held)."""
        wanted = self._manual_plugged and (self._link is None or self._link.link_up(now))
        if wanted == self._present:
            return
        self._present = wanted
        if wanted:
            self._generation += 1
            self._address = _next_address()
            self._start_session()
            self.plug_count += 1
        else:
            self._device = None
            self._claims.clear()
        self._cond.notify_all()

    def _start_session(self) -> None:
        self._device = self._factory()
        self._config_value = CONFIGURATION  # as on Linux, where the kernel configures it
        self._tx.reset()
        self._rx.reset()

    def _check(self, handle: _Handle) -> ByteDevice:
        """The live device behind ``handle``, or the error libusb would give (lock held)."""
        if handle.closed:
            raise _error(_libusb1.LIBUSB_ERROR_INVALID_PARAM)
        self._sync(self._clock())
        if not self._present or handle.generation != self._generation or self._device is None:
            raise _error(_libusb1.LIBUSB_ERROR_NO_DEVICE)
        return self._device

    def _wait(self, seconds: float, deadline: float | None) -> None:
        """Sleep on the condition up to ``seconds`` and the real-time ``deadline`` (lock held)."""
        if self._link is not None:
            now = self._clock()
            change = self._link.next_change(now)
            if change is not None:
                seconds = min(seconds, max(0.0, change - now))
        if deadline is not None:
            seconds = min(seconds, max(0.0, deadline - time.monotonic()))
        self._cond.wait(None if math.isinf(seconds) else seconds)

    # -- transfers (called by the backend) -----------------------------------

    def _bulk_read(self, handle: _Handle, ep: int, buff: array.array[Any], timeout: int) -> int:
        view = memoryview(buff).cast("B")
        length = len(view)
        deadline = None if timeout == 0 else time.monotonic() + timeout / 1000.0
        with self._cond:
            while True:
                device = self._check(handle)
                if ep != EP_IN:
                    raise _error(_libusb1.LIBUSB_ERROR_NOT_FOUND)
                if length == 0:
                    return 0
                now = self._clock()
                budget = min(length, self._tx.budget(now))
                if budget:
                    data = device.transmit(now, budget)
                    if len(data) > budget:
                        raise RuntimeError(f"{type(device).__name__}.transmit exceeded its budget {budget}")
                    if data:
                        self._tx.consume(len(data), now)
                        view[: len(data)] = data
                        return len(data)
                if deadline is not None and time.monotonic() >= deadline:
                    raise _error(_libusb1.LIBUSB_ERROR_TIMEOUT)
                event = device.next_event(now)
                wait = math.inf
                if event is not None:
                    if event > now:
                        wait = event - now
                    elif budget == 0:
                        wait = self._tx.time_until(min(length, self._tx.wake_quantum), now)
                    else:
                        wait = 1e-3  # the device claimed bytes and gave none: retry, do not spin
                self._wait(wait, deadline)

    def _bulk_write(self, handle: _Handle, ep: int, data: array.array[Any], timeout: int) -> int:
        payload = memoryview(data).cast("B").tobytes()
        deadline = None if timeout == 0 else time.monotonic() + timeout / 1000.0
        sent = 0
        with self._cond:
            while True:
                device = self._check(handle)
                if ep != EP_OUT:
                    raise _error(_libusb1.LIBUSB_ERROR_NOT_FOUND)
                if sent == len(payload):
                    return sent
                now = self._clock()
                budget = self._rx.budget(now)
                if budget:
                    chunk = payload[sent : sent + budget]
                    self._rx.consume(len(chunk), now)
                    device.receive(chunk, now)
                    sent += len(chunk)
                    self._cond.notify_all()  # a reader may have an answer now
                    continue
                if deadline is not None and time.monotonic() >= deadline:
                    if sent:  # libusb reports a partial transfer, not an error
                        return sent
                    raise _error(_libusb1.LIBUSB_ERROR_TIMEOUT)
                want = min(len(payload) - sent, self._rx.wake_quantum)
                self._wait(self._rx.time_until(want, now), deadline)

    def _control(
        self, handle: _Handle, request_type: int, request: int, value: int, index: int, data: array.array[Any]
    ) -> int:
        with self._cond:
            self._check(handle)
            view = memoryview(data).cast("B")
            kind = (request_type >> 5) & 0x3
            recipient = request_type & 0x1F
            device_to_host = bool(request_type & 0x80)
            if kind != 0:  # class and vendor requests: this device defines none
                raise _error(_libusb1.LIBUSB_ERROR_PIPE)
            reply: bytes | None = None
            if request == 0x06 and device_to_host:  # GET_DESCRIPTOR
                desc_type, desc_index = value >> 8, value & 0xFF
                if desc_type == 1 and desc_index == 0:
                    reply = self._device_bytes
                elif desc_type == 2 and desc_index == 0:
                    reply = self._config_bytes
                elif desc_type == 3:
                    reply = self.string_descriptor(desc_index)
            elif request == 0x08 and device_to_host:  # GET_CONFIGURATION
                reply = bytes([self._config_value])
            elif request == 0x09 and not device_to_host:  # SET_CONFIGURATION
                self._set_configuration(value)
                return 0
            elif request == 0x00 and device_to_host:  # GET_STATUS
                reply = b"\x00\x00"
            elif request == 0x0A and device_to_host and recipient == 1:  # GET_INTERFACE
                reply = b"\x00"
            elif request == 0x0B and recipient == 1:  # SET_INTERFACE
                self._set_altsetting(index, value)
                return 0
            elif request == 0x01 and recipient == 2:  # CLEAR_FEATURE(ENDPOINT_HALT)
                return 0
            if reply is None:
                raise _error(_libusb1.LIBUSB_ERROR_PIPE)  # the device stalls what it does not know
            n = min(len(view), len(reply))
            view[:n] = reply[:n]
            return n

    def _set_configuration(self, value: int) -> None:
        if value not in (0, CONFIGURATION):
            raise _error(_libusb1.LIBUSB_ERROR_NOT_FOUND)
        self._config_value = value

    def _set_altsetting(self, intf: int, alt: int) -> None:
        if intf != INTERFACE or alt != 0:
            raise _error(_libusb1.LIBUSB_ERROR_NOT_FOUND)


class _Handle:
    """An open device handle: valid for one plug-in of one device."""

    def __init__(self, sim: SimUsbDevice, generation: int) -> None:
        self.sim = sim
        self.generation = generation
        self.closed = False


class _DeviceId:
    """What ``enumerate_devices`` yields: one plug-in of one device (stale after a replug)."""

    def __init__(self, sim: SimUsbDevice, generation: int, address: int) -> None:
        self.sim = sim
        self.generation = generation
        self.address = address


class SimUsbBackend(usb.backend.IBackend):
    """A pyusb backend whose bus holds only ``SimUsbDevice``\\ s: ``usb.core.find(..., backend=this)``.

    Thread-safe: transfers on one device serialise on its lock, and a read
    blocked on one thread is woken by a write, an unplug or a link change.
    """

    def __init__(self, devices: Iterable[SimUsbDevice] = ()) -> None:
        self._devices: list[SimUsbDevice] = list(devices)
        self._lock = threading.Lock()

    def add(self, device: SimUsbDevice) -> None:
        """Put ``device`` on this backend's bus (it enumerates while plugged)."""
        with self._lock:
            if device not in self._devices:
                self._devices.append(device)

    def remove(self, device: SimUsbDevice) -> None:
        """Take ``device`` off the bus for good (unlike ``unplug``, it cannot be replugged here)."""
        with self._lock:
            if device in self._devices:
                self._devices.remove(device)
        device.unplug()

    # -- enumeration and descriptors ----------------------------------------

    def enumerate_devices(self) -> list[_DeviceId]:
        with self._lock:
            devices = list(self._devices)
        found = []
        for sim in devices:
            with sim._cond:
                sim._sync(sim._clock())
                if sim._present:
                    found.append(_DeviceId(sim, sim._generation, sim._address))
        return found

    def get_parent(self, dev: _DeviceId) -> None:
        return None  # on the root hub

    def get_device_descriptor(self, dev: _DeviceId) -> SimpleNamespace:
        raw = dev.sim.device_descriptor()
        fields = struct.unpack("<BBHBBBBHHHBBBB", raw)
        return SimpleNamespace(
            **dict(zip(_DEVICE_FIELDS, fields, strict=True)),
            bus=1,
            address=dev.address,
            port_number=1,
            port_numbers=(1,),
            speed=_SPEED_FULL,
        )

    def get_configuration_descriptor(self, dev: _DeviceId, config: int) -> SimpleNamespace:
        if config != 0:
            raise IndexError("Invalid configuration index " + str(config))
        raw = dev.sim.configuration_descriptor()
        fields = struct.unpack("<BBHBBBBB", raw[:9])
        return SimpleNamespace(**dict(zip(_CONFIG_FIELDS, fields, strict=True)), extra_descriptors=[])

    def get_interface_descriptor(self, dev: _DeviceId, intf: int, alt: int, config: int) -> SimpleNamespace:
        if config != 0:
            raise IndexError("Invalid configuration index " + str(config))
        if intf != 0:
            raise IndexError("Invalid interface index " + str(intf))
        if alt != 0:
            # pyusb walks alternate settings until IndexError, as with libusb1.
            raise IndexError("Invalid alternate setting index " + str(alt))
        raw = dev.sim.configuration_descriptor()[9:18]
        fields = struct.unpack("<BBBBBBBBB", raw)
        return SimpleNamespace(**dict(zip(_INTERFACE_FIELDS, fields, strict=True)), extra_descriptors=[])

    def get_endpoint_descriptor(
        self, dev: _DeviceId, ep: int, intf: int, alt: int, config: int
    ) -> SimpleNamespace:
        self.get_interface_descriptor(dev, intf, alt, config)  # same index checks
        if ep not in (0, 1):
            raise IndexError("Invalid endpoint index " + str(ep))
        start = 18 + 7 * ep
        raw = dev.sim.configuration_descriptor()[start : start + 7]
        fields = struct.unpack("<BBBBHB", raw)
        named = dict(zip(_ENDPOINT_FIELDS, fields, strict=True))
        return SimpleNamespace(**named, bRefresh=0, bSynchAddress=0, extra_descriptors=[])

    # -- handles ------------------------------------------------------------

    def open_device(self, dev: _DeviceId) -> _Handle:
        sim = dev.sim
        with sim._cond:
            sim._sync(sim._clock())
            if not sim._present or dev.generation != sim._generation:
                raise _error(_libusb1.LIBUSB_ERROR_NO_DEVICE)
            if sim.permission_denied:
                raise _error(_libusb1.LIBUSB_ERROR_ACCESS)
            return _Handle(sim, sim._generation)

    def close_device(self, dev_handle: _Handle) -> None:
        sim = dev_handle.sim
        with sim._cond:
            for intf, owner in list(sim._claims.items()):
                if owner is dev_handle:
                    del sim._claims[intf]
            dev_handle.closed = True

    def set_configuration(self, dev_handle: _Handle, config_value: int) -> None:
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            sim._set_configuration(config_value)

    def get_configuration(self, dev_handle: _Handle) -> int:
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            return sim._config_value

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int) -> None:
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            sim._set_altsetting(intf, altsetting)

    def claim_interface(self, dev_handle: _Handle, intf: int) -> None:
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            if intf != INTERFACE:
                raise _error(_libusb1.LIBUSB_ERROR_NOT_FOUND)
            owner = sim._claims.get(intf)
            if owner is dev_handle:
                return
            if sim.interface_busy or sim.kernel_driver_attached or owner is not None:
                raise _error(_libusb1.LIBUSB_ERROR_BUSY)
            sim._claims[intf] = dev_handle

    def release_interface(self, dev_handle: _Handle, intf: int) -> None:
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            if sim._claims.get(intf) is not dev_handle:
                raise _error(_libusb1.LIBUSB_ERROR_NOT_FOUND)
            del sim._claims[intf]

    # -- transfers ----------------------------------------------------------

    def bulk_write(
        self, dev_handle: _Handle, ep: int, intf: int, data: array.array[Any], timeout: int
    ) -> int:
        return dev_handle.sim._bulk_write(dev_handle, ep, data, timeout)

    def bulk_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array.array[Any], timeout: int) -> int:
        return dev_handle.sim._bulk_read(dev_handle, ep, buff, timeout)

    def ctrl_transfer(
        self,
        dev_handle: _Handle,
        bmRequestType: int,
        bRequest: int,
        wValue: int,
        wIndex: int,
        data: array.array[Any],
        timeout: int,
    ) -> int:
        return dev_handle.sim._control(dev_handle, bmRequestType, bRequest, wValue, wIndex, data)

    def clear_halt(self, dev_handle: _Handle, ep: int) -> None:
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            if ep not in (EP_IN, EP_OUT):
                raise _error(_libusb1.LIBUSB_ERROR_NOT_FOUND)

    def reset_device(self, dev_handle: _Handle) -> None:
        """A bus reset: the device restarts (fresh ``ByteDevice``); the handle stays valid."""
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            sim._start_session()
            sim._cond.notify_all()

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int) -> bool:
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            return sim.kernel_driver_attached

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            if not sim.kernel_driver_attached:
                raise _error(_libusb1.LIBUSB_ERROR_NOT_FOUND)
            sim.kernel_driver_attached = False

    def attach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        sim = dev_handle.sim
        with sim._cond:
            sim._check(dev_handle)
            if sim._claims.get(intf) is not None or sim.kernel_driver_attached:
                raise _error(_libusb1.LIBUSB_ERROR_BUSY)
            sim.kernel_driver_attached = True
