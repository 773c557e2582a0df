"""Raw byte links to a vision board: a serial port (any pyserial URL) or a vendor-class USB interface.

A ``ByteLink`` moves opaque bytes; it knows nothing of COBS or messages (that
is ``firmware_protocol``'s job, done by ``drivers.cpv_board``).  Addresses:

* ``serial://<pyserial URL>[?baud=N&...]``: ``serial:///dev/ttyACM0?baud=921600``,
  ``serial://socket://127.0.0.1:5000``, ``serial://loop://``,
  ``serial://rfc2217://host:port``.  ``baud`` (default 921600; a USB CDC port
  ignores it) and the board options of ``drivers.cpv_board`` (``BOARD_OPTIONS``)
  are ours; every other ``?key=value`` is passed on to pyserial's URL handler
  unchanged.
* ``usb://VID:PID[/SERIAL]`` (hex VID and PID): the first vendor-class
  (``bInterfaceClass == 0xFF``) interface with a bulk IN and a bulk OUT
  endpoint, through pyusb.  The libusb comes from the ``libusb-package``
  wheel (so no system install is needed), or from ``usb_backend`` if given
  (tests pass ``sim_backends.links.usb.SimUsbBackend``).

Every failure to open is one line naming the address and what to do:
``DeviceNotFoundError`` (no such port/device, connection refused),
``DeviceAccessError`` (permission denied; for USB the udev rule to install),
``DeviceBusyError`` (another process holds the port or interface).  Both are
``DeviceNotFoundError`` subclasses, so code that only cares "could not open"
catches one class.  Backend exceptions never escape: they are translated
here with ``raise ... from err``.

Thread safety: one reader thread and one writer thread may use a link at
the same time (pyserial's posix/socket ports and libusb's synchronous
transfers allow it); ``close`` may be called from any thread and makes a
blocked ``read`` return or raise ``LinkBrokenError`` within its timeout.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import socket
import stat
import struct
import termios
import threading
from typing import Any, Protocol, runtime_checkable
from urllib.parse import parse_qsl, urlencode

from drivers.errors import (
    BackendUnavailableError,
    ConfigurationError,
    DeviceAccessError,
    DeviceBusyError,
    DeviceNotFoundError,
    LinkBrokenError,
)
from drivers.registry import DeviceAddress, parse_address

log = logging.getLogger(__name__)

DEFAULT_BAUD = 921600
"""Baud rate used when a serial address gives none (ignored by USB CDC and sockets)."""
FTDI_VID = 0x0403
"""USB vendor id of FTDI, whose USB-serial chips buffer for ``latency_timer`` ms (default 16)."""
VENDOR_CLASS = 0xFF
"""``bInterfaceClass`` of a vendor-specific interface."""
BOARD_OPTIONS = frozenset({"baud", "rate", "threshold", "dilation", "mode", "windows", "reply_timeout"})
"""``?key=value`` options of a ``serial://`` address that are the driver's, not pyserial's (see cpv_board)."""
USB_WRITE_TIMEOUT_S = 1.0
"""A bulk OUT transfer that takes longer than this means the board stopped reading: the link is broken."""


@runtime_checkable
class ByteLink(Protocol):
    """A raw full-duplex byte pipe to a board.

    Thread-safe for one reader plus one writer.  ``write`` sends all of
    ``data`` or raises ``LinkBrokenError``; ``read`` returns 1..``max_bytes``
    bytes as soon as any arrived, ``b""`` if none arrived within ``timeout``
    seconds, and raises ``LinkBrokenError`` if the link is gone (unplugged,
    peer closed, closed locally).  ``close`` is idempotent and never raises.
    """

    name: str

    def write(self, data: bytes) -> None:
        """Send all of ``data``; ``LinkBrokenError`` if the link is gone."""
        ...

    def read(self, max_bytes: int, timeout: float) -> bytes:
        """Up to ``max_bytes`` bytes, ``b""`` on timeout; ``LinkBrokenError`` if the link is gone."""
        ...

    def close(self) -> None:
        """Release the port or interface.  Idempotent; never raises."""
        ...


def open_link(address: str | DeviceAddress, *, usb_backend: object | None = None) -> ByteLink:
    """Open the byte link at ``address`` (``serial://...`` or ``usb://...``).

    ``usb_backend`` is a pyusb backend for ``usb://`` addresses (default: the
    libusb of the ``libusb-package`` wheel).  Raises ``ConfigurationError``
    for a malformed address or unknown scheme, ``DeviceNotFoundError`` (or
    its subclasses ``DeviceAccessError``/``DeviceBusyError``) if it cannot be
    opened, ``BackendUnavailableError`` if the USB library is missing.
    """
    parsed = parse_address(address) if isinstance(address, str) else address
    if parsed.scheme == "serial":
        return SerialLink(parsed)
    if parsed.scheme == "usb":
        return UsbLink(parsed, backend=usb_backend)
    raise ConfigurationError(
        f"{parsed.text!r}: a board link is serial://... or usb://..., not {parsed.scheme}://"
    )


# -- serial ---------------------------------------------------------------------------------------


def split_serial_address(address: DeviceAddress) -> tuple[str, int]:
    """``(pyserial URL, baud)`` of a ``serial://`` address; ``BOARD_OPTIONS`` are removed, others kept."""
    rest = address.text.partition("://")[2]
    url, _, query = rest.partition("?")
    options = parse_qsl(query, keep_blank_values=True)
    baud = DEFAULT_BAUD
    kept: list[tuple[str, str]] = []
    for key, value in options:
        if key == "baud":
            try:
                baud = int(value)
            except ValueError:
                msg = f"{address.text!r}: baud must be an integer, got {value!r}"
                raise ConfigurationError(msg) from None
            if baud <= 0:
                raise ConfigurationError(f"{address.text!r}: baud must be positive, got {baud}")
        elif key not in BOARD_OPTIONS:
            kept.append((key, value))
    if not url:
        raise ConfigurationError(f"{address.text!r}: no port after serial://")
    # pyserial URL handlers take flags like ?logging=debug and bare ?ign_set_control.
    if kept:
        url += "?" + "&".join(k if v == "" else urlencode([(k, v)]) for k, v in kept)
    return url, baud


def _os_errno(err: BaseException) -> int | None:
    """The errno behind a pyserial exception (it sometimes only chains the OSError)."""
    seen: BaseException | None = err
    for _ in range(4):
        if seen is None:
            return None
        number = getattr(seen, "errno", None)
        if isinstance(number, int):
            return number
        seen = seen.__cause__ or seen.__context__
    return None


_warned_ftdi: set[str] = set()
_warn_lock = threading.Lock()


def _ftdi_check(port: str) -> None:
    """Warn once per port if ``port`` is an FTDI USB-serial chip, naming its latency timer."""
    try:
        from serial.tools import list_ports

        real = os.path.realpath(port)
        for info in list_ports.comports():
            if info.vid != FTDI_VID or os.path.realpath(info.device) != real:
                continue
            tty = os.path.basename(real)
            sysfs = f"/sys/bus/usb-serial/devices/{tty}/latency_timer"
            try:
                with open(sysfs) as fh:
                    current = f"{fh.read().strip()} ms"
            except OSError:
                current = "unknown (default 16 ms)"
            with _warn_lock:
                if real in _warned_ftdi:
                    return
                _warned_ftdi.add(real)
            log.warning(
                "%s is an FTDI USB-serial chip: its latency timer (%s, now %s) delays every read;"
                " set it to 1 ms: echo 1 | sudo tee %s",
                port,
                sysfs,
                current,
                sysfs,
            )
            return
    except Exception as err:  # port listing is advisory; never fail an open over it
        log.debug("FTDI check for %s skipped: %s", port, err)


def _require_serial_device(name: str, path: str) -> None:
    """``ConfigurationError`` when ``path`` exists and is no device at all (a regular file, a
    directory).  A path that does not exist is left to the open: a board not plugged in yet is
    not bad input.  (A character device that is not a terminal, ``/dev/null``, is refused by the
    open: its ENOTTY, ``SerialLink._open_error``.)"""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return
    if stat.S_ISCHR(mode):
        return
    kind = "a directory" if stat.S_ISDIR(mode) else "a regular file" if stat.S_ISREG(mode) else "no device"
    raise ConfigurationError(f"{name}: {path} is {kind}, not a serial port")


class SerialLink:
    """A ``ByteLink`` over a pyserial port (``serial_for_url``).

    A ``socket://`` port gets ``TCP_NODELAY`` and its reads take every byte
    the socket holds, as a device node's do (pyserial's handler does neither).
    """

    def __init__(self, address: DeviceAddress) -> None:
        import serial
        from serial.urlhandler.protocol_socket import Serial as SocketPort

        self.name = address.text
        url, baud = split_serial_address(address)
        self._url = url
        self._closed = False
        self._timeout: float | None = None
        try:
            port = serial.serial_for_url(url, baudrate=baud, timeout=0.0, do_not_open=True)
        except ValueError as err:  # unknown protocol in the URL, bad parameter
            raise ConfigurationError(f"{self.name}: {err}") from err
        except serial.SerialException as err:
            raise DeviceNotFoundError(f"{self.name}: {err}") from err
        if "://" not in url:
            _require_serial_device(self.name, url)
            # A real device node: lock it so a second gazeloop (or a terminal
            # program holding flock) fails with "busy" instead of both reading
            # half the bytes.  URL handlers do not support the lock.
            port.exclusive = True
        try:
            port.open()
        except serial.SerialException as err:
            raise self._open_error(err) from err
        except OSError as err:
            raise self._open_error(err) from err
        self._port = port
        self._timeout = 0.0
        self._socket_port = isinstance(port, SocketPort)
        if self._socket_port:
            _send_at_once(port.fileno())
        if "://" not in url:
            self._low_latency()
            _ftdi_check(url)

    def _open_error(self, err: BaseException) -> DeviceNotFoundError | ConfigurationError:
        number = _os_errno(err)
        text = str(err).strip() or type(err).__name__
        if number == errno.ENOTTY or "Inappropriate ioctl" in text:
            # pyserial keeps only the text of the tcgetattr failure
            return ConfigurationError(f"{self.name}: {self._url} is not a terminal device, not a serial port")
        if number in (errno.EACCES, errno.EPERM):
            return DeviceAccessError(
                f"{self.name}: permission denied opening {self._url}; add your user to the group owning it"
                f" (usually 'dialout': sudo usermod -aG dialout $USER, then log in again)"
            )
        if number in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK):
            return DeviceBusyError(f"{self.name}: {self._url} is busy: another process has it open ({text})")
        if number in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
            return DeviceNotFoundError(f"{self.name}: no such port {self._url} (is the board plugged in?)")
        if number in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH, errno.ETIMEDOUT):
            return DeviceNotFoundError(f"{self.name}: nothing is listening at {self._url} ({text})")
        return DeviceNotFoundError(f"{self.name}: cannot open {self._url}: {text}")

    def _low_latency(self) -> None:
        # ASYNC_LOW_LATENCY makes the tty layer push received bytes to the
        # reader at once instead of on its next tick.  Only real UART drivers
        # implement it (not ptys, not every USB-serial driver), and setting
        # it may need CAP_SYS_ADMIN: failing is normal, so log at debug only.
        setter = getattr(self._port, "set_low_latency_mode", None)
        if setter is None:
            return
        try:
            setter(True)
            log.debug("%s: ASYNC_LOW_LATENCY set", self.name)
        except (ValueError, OSError, NotImplementedError, AttributeError) as err:
            log.debug("%s: low-latency mode not available: %s", self.name, err)

    def write(self, data: bytes) -> None:
        """Send all of ``data`` (pyserial's write blocks until it is handed to the OS)."""
        import serial

        if self._closed:
            raise LinkBrokenError(f"{self.name}: link is closed")
        try:
            self._port.write(data)
        except (serial.SerialException, OSError, TypeError, AttributeError) as err:
            # TypeError/AttributeError: pyserial's posix write after a racing close (fd is None).
            raise LinkBrokenError(f"{self.name}: write failed: {err}") from err

    def read(self, max_bytes: int, timeout: float) -> bytes:
        """Wait up to ``timeout`` for the first byte, then take whatever else is already buffered."""
        import serial

        if self._closed:
            raise LinkBrokenError(f"{self.name}: link is closed")
        try:
            waiting = self._waiting()
            if waiting:
                return bytes(self._port.read(min(waiting, max_bytes)))
            # Setting the timeout costs a tcsetattr on posix ports: only when it changes.
            if self._timeout != timeout:
                self._port.timeout = timeout
                self._timeout = timeout
            # read(1) returns as soon as one byte arrives (read(n) would wait for n).
            first = self._port.read(1)
            if not first:
                return b""
            more = self._waiting()
            if more and max_bytes > 1:
                return bytes(first) + bytes(self._port.read(min(more, max_bytes - 1)))
            return bytes(first)
        except (serial.SerialException, OSError, TypeError, AttributeError) as err:
            raise LinkBrokenError(f"{self.name}: read failed: {err}") from err

    def _waiting(self) -> int:
        """Bytes received and not yet read.

        pyserial's ``in_waiting`` is that count for a device node, but its
        socket:// handler answers 1 whenever anything is there (a select, not
        a count).  Taking ``in_waiting`` bytes then reads one byte per call,
        too slow for a board streaming at 1 kHz: the host falls further
        behind the longer it reads.  So a socket is asked for its count.
        """
        if not self._socket_port:
            return int(self._port.in_waiting)
        raw = fcntl.ioctl(self._port.fileno(), termios.FIONREAD, struct.pack("i", 0))
        return int(struct.unpack("i", raw)[0])

    def close(self) -> None:
        """Close the port.  Idempotent; never raises."""
        if self._closed:
            return
        self._closed = True
        try:
            self._port.close()
        except Exception as err:  # closing a vanished port may fail; it is gone either way
            log.debug("%s: close: %s", self.name, err)


def _send_at_once(fd: int) -> None:
    """Set TCP_NODELAY on the socket ``fd``: each write leaves at once, as on a serial line.

    pyserial's socket:// handler leaves Nagle's algorithm on, which holds a
    small write back while an earlier one is unacknowledged; a board that
    does not answer the earlier command (MASK_UPDATE) acknowledges it only
    after its delayed-ACK timer, some 40 ms on Linux.  Best effort: the
    link works without it, only later.
    """
    try:
        with socket.socket(fileno=os.dup(fd)) as sock:  # a second handle on the port's socket
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except OSError as err:
        log.debug("TCP_NODELAY not set on fd %d: %s", fd, err)


# -- USB ------------------------------------------------------------------------------------------


def parse_usb_target(address: DeviceAddress) -> tuple[int, int, str | None]:
    """``(vid, pid, serial or None)`` of ``usb://VID:PID[/SERIAL]``; ``ConfigurationError`` if malformed."""
    ids, _, serial_number = address.target.partition("/")
    vid_text, sep, pid_text = ids.partition(":")
    try:
        if not sep:
            raise ValueError
        vid, pid = int(vid_text, 16), int(pid_text, 16)
    except ValueError:
        raise ConfigurationError(f"{address.text!r}: expected usb://VID:PID[/SERIAL] with hex ids") from None
    if not (0 <= vid <= 0xFFFF and 0 <= pid <= 0xFFFF):
        raise ConfigurationError(f"{address.text!r}: VID and PID are 16-bit hex numbers")
    return vid, pid, serial_number or None


def udev_rule(vid: int, pid: int) -> str:
    """The udev rule line that lets the ``plugdev`` group open ``vid:pid``."""
    return (
        f'SUBSYSTEM=="usb", ATTRS{{idVendor}}=="{vid:04x}", ATTRS{{idProduct}}=="{pid:04x}",'
        ' MODE="0660", GROUP="plugdev"'
    )


def default_usb_backend() -> Any:
    """The libusb 1.0 backend of the ``libusb-package`` wheel, else a system libusb.

    Raises ``BackendUnavailableError`` if neither is there.
    """
    try:
        import libusb_package
    except ImportError:
        libusb_package = None
    if libusb_package is not None:
        backend = libusb_package.get_libusb1_backend()
        if backend is not None:
            return backend
    import usb.backend.libusb1

    backend = usb.backend.libusb1.get_backend()
    if backend is None:
        raise BackendUnavailableError(
            "usb:// needs libusb: pip install libusb-package (bundles it) or install the system libusb-1.0"
        )
    return backend


def _usb_errno(err: BaseException) -> int | None:
    return getattr(err, "errno", None)


def _is_access_error(err: BaseException) -> bool:
    # Without access pyusb cannot read the language table and raises
    # ValueError("The device has no langid (permission issue, ...)") rather
    # than a USBError.
    if isinstance(err, ValueError) and "langid" in str(err):
        return True
    return _usb_errno(err) in (errno.EACCES, errno.EPERM)


class UsbLink:
    """A ``ByteLink`` over the bulk endpoints of a vendor-class USB interface (pyusb)."""

    def __init__(self, address: DeviceAddress, *, backend: object | None = None) -> None:
        import usb.core
        import usb.util

        self.name = address.text
        self._vid, self._pid, self._serial = parse_usb_target(address)
        self._backend = backend if backend is not None else default_usb_backend()
        self._closed = False
        self._claimed = False
        self._pending = b""  # bytes of a bulk IN read beyond what the caller asked for
        ids = f"{self._vid:04x}:{self._pid:04x}"
        try:
            candidates = list(
                usb.core.find(find_all=True, idVendor=self._vid, idProduct=self._pid, backend=self._backend)
            )
        except usb.core.USBError as err:
            raise DeviceNotFoundError(f"{self.name}: cannot list USB devices: {err}") from err
        if not candidates:
            raise DeviceNotFoundError(f"{self.name}: no USB device {ids} (is the board plugged in?)")
        device = None
        access_error: BaseException | None = None
        if self._serial is None:
            device = candidates[0]
        else:
            for candidate in candidates:
                try:
                    number = candidate.serial_number
                except (usb.core.USBError, ValueError) as err:
                    if _is_access_error(err):
                        access_error = err
                        continue
                    msg = f"{self.name}: cannot read the serial number of {ids}: {err}"
                    raise DeviceNotFoundError(msg) from err
                if number == self._serial:
                    device = candidate
                    break
            if device is None:
                if access_error is not None:
                    raise self._access_error() from access_error
                raise DeviceNotFoundError(
                    f"{self.name}: no USB device {ids} with serial {self._serial!r}"
                    f" ({len(candidates)} with other serials)"
                )
        self._device = device
        try:
            self._open_interface()
        except usb.core.USBError as err:
            self._release()
            raise self._open_error(err) from err
        except ValueError as err:
            self._release()
            if _is_access_error(err):
                raise self._access_error() from err
            raise DeviceNotFoundError(f"{self.name}: {err}") from err
        except BaseException:
            self._release()
            raise

    def _access_error(self) -> DeviceAccessError:
        return DeviceAccessError(
            f"{self.name}: permission denied opening USB device {self._vid:04x}:{self._pid:04x};"
            f" install a udev rule: {udev_rule(self._vid, self._pid)}"
            " in /etc/udev/rules.d/70-gazeloop.rules,"
            " run 'sudo udevadm control --reload && sudo udevadm trigger',"
            " be in group plugdev, and replug the board"
        )

    def _open_error(self, err: BaseException) -> DeviceNotFoundError:
        number = _usb_errno(err)
        if _is_access_error(err):
            return self._access_error()
        if number == errno.EBUSY:
            return DeviceBusyError(
                f"{self.name}: USB interface {self._interface_number} of {self._vid:04x}:{self._pid:04x}"
                " is busy: another process (or a kernel driver) has claimed it"
            )
        if number == errno.ENODEV:
            return DeviceNotFoundError(f"{self.name}: the USB device went away while opening it")
        return DeviceNotFoundError(f"{self.name}: cannot open USB device: {err}")

    def _open_interface(self) -> None:
        import usb.core
        import usb.util

        device = self._device
        self._interface_number = -1
        chosen = None
        for config in device:
            for interface in config:
                if interface.bInterfaceClass != VENDOR_CLASS:
                    continue
                ep_in = usb.util.find_descriptor(interface, custom_match=_bulk(usb.util.ENDPOINT_IN))
                ep_out = usb.util.find_descriptor(interface, custom_match=_bulk(usb.util.ENDPOINT_OUT))
                if ep_in is not None and ep_out is not None:
                    chosen = (config, interface, ep_in, ep_out)
                    break
            if chosen is not None:
                break
        if chosen is None:
            raise DeviceNotFoundError(
                f"{self.name}: USB device {self._vid:04x}:{self._pid:04x} has no vendor-class interface"
                " with bulk IN and OUT endpoints"
            )
        config, interface, ep_in, ep_out = chosen
        self._interface_number = interface.bInterfaceNumber
        # Reading the active configuration is the first request that opens the
        # device, so a permission problem surfaces here (EACCES).
        try:
            active = device.get_active_configuration().bConfigurationValue
        except usb.core.USBError as err:
            if _usb_errno(err) in (errno.EACCES, errno.EPERM, errno.ENODEV):
                raise
            active = None
        if active != config.bConfigurationValue:
            device.set_configuration(config.bConfigurationValue)
        try:
            if device.is_kernel_driver_active(self._interface_number):
                device.detach_kernel_driver(self._interface_number)
        except (NotImplementedError, usb.core.USBError) as err:
            # Not every platform has kernel drivers to detach; the claim below says if it mattered.
            log.debug("%s: kernel driver check: %s", self.name, err)
        usb.util.claim_interface(device, self._interface_number)
        self._claimed = True
        self._ep_in = ep_in
        self._ep_out = ep_out
        self._packet = max(1, int(ep_in.wMaxPacketSize))

    def write(self, data: bytes) -> None:
        """One bulk OUT transfer of all of ``data``."""
        import usb.core

        if self._closed:
            raise LinkBrokenError(f"{self.name}: link is closed")
        try:
            written = self._ep_out.write(data, timeout=int(USB_WRITE_TIMEOUT_S * 1000))
        except usb.core.USBError as err:
            raise LinkBrokenError(f"{self.name}: bulk write failed: {err}") from err
        if written != len(data):
            raise LinkBrokenError(f"{self.name}: bulk write sent {written} of {len(data)} bytes")

    def read(self, max_bytes: int, timeout: float) -> bytes:
        """One bulk IN transfer (it ends at the device's first short packet), or ``b""`` on timeout."""
        import usb.core

        if self._closed:
            raise LinkBrokenError(f"{self.name}: link is closed")
        if self._pending:
            out, self._pending = self._pending[:max_bytes], self._pending[max_bytes:]
            return out
        # A bulk read shorter than a packet can overflow; read whole packets and keep the rest.
        size = max(self._packet, -(-max_bytes // self._packet) * self._packet)
        # pyusb's timeout 0 means "forever": never pass it.
        millis = max(1, round(timeout * 1000))
        try:
            data = bytes(self._ep_in.read(size, timeout=millis))
        except usb.core.USBTimeoutError:
            return b""
        except usb.core.USBError as err:
            if _usb_errno(err) == errno.ETIMEDOUT:
                return b""
            raise LinkBrokenError(f"{self.name}: bulk read failed: {err}") from err
        if len(data) > max_bytes:
            data, self._pending = data[:max_bytes], data[max_bytes:]
        return data

    def _release(self) -> None:
        import usb.util

        if self._claimed:
            self._claimed = False
            try:
                usb.util.release_interface(self._device, self._interface_number)
            except Exception as err:  # an unplugged device cannot release; the handle dies with it
                log.debug("%s: release: %s", self.name, err)
        try:
            usb.util.dispose_resources(self._device)
        except Exception as err:
            log.debug("%s: dispose: %s", self.name, err)

    def close(self) -> None:
        """Release the interface and the device handle.  Idempotent; never raises."""
        if self._closed:
            return
        self._closed = True
        self._release()


def _bulk(direction: int) -> Any:
    import usb.util

    def match(endpoint: Any) -> bool:
        return (
            usb.util.endpoint_direction(endpoint.bEndpointAddress) == direction
            and usb.util.endpoint_type(endpoint.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
        )

    return match
