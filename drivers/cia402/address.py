"""``can://INTERFACE/CHANNEL?key=value&...`` addresses -> python-can ``Bus`` keyword arguments.

Grammar: the interface is a python-can interface name (``can.VALID_INTERFACES``)
and the channel is *everything after the interface and one slash*, so a
device path keeps its own leading slash::

    can://socketcan/can0
    can://slcan//dev/ttyACM1?bitrate=1000000     channel "/dev/ttyACM1"
    can://virtual/gz                             python-can's in-process bus, for tests
    can://pcan/PCAN_USBBUS1    can://kvaser/0    can://gs_usb/0?index=0

Options.  ``bitrate`` (bit/s, default 1 000 000) is always accepted: the
bus-load check needs it, and python-can passes it to interfaces that set the
bit rate (slcan, pcan, kvaser...); the others ignore it (socketcan's rate is
the kernel's: ``ip link set can0 type can bitrate ...``).  Any other option
must be a parameter the interface's bus class names in its constructor (for
slcan ``tty_baudrate``, ``sleep_after_open``...); its value is converted to
the parameter's annotated type, or that of its default (``true``/``false`` for
booleans).  An
unknown option is refused with the list of those the interface accepts.

Errors.  An unknown interface is a ``ConfigurationError`` listing python-can's
interfaces; an interface whose Python module or vendor library is missing a
one-line ``BackendUnavailableError``; a bus that cannot be opened a
``DeviceNotFoundError`` (``DeviceAccessError``, ``DeviceBusyError``).
"""

from __future__ import annotations

import errno
import importlib
import inspect
import re
from dataclasses import dataclass, field
from typing import Any

import can
from can.interfaces import BACKENDS

from drivers.errors import (
    BackendUnavailableError,
    ConfigurationError,
    DeviceAccessError,
    DeviceBusyError,
    DeviceNotFoundError,
)
from drivers.registry import DeviceAddress, DeviceContext

DEFAULT_BITRATE = 1_000_000
"""bit/s when the address gives none: CiA 402 servo heads at 1 kHz need a 1 Mbit/s bus."""

# Constructor parameters an address cannot set: the channel is the path, the others take objects.
_NOT_OPTIONS = frozenset({"self", "channel", "can_filters", "timing", "bitrate"})
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


@dataclass(frozen=True)
class CanAddress:
    """A parsed ``can://`` address: what to pass to ``can.Bus`` and what the bus-load check needs."""

    interface: str
    channel: str
    bitrate: int
    options: dict[str, Any] = field(default_factory=dict)  # further Bus kwargs, converted
    text: str = ""

    @property
    def key(self) -> str:
        """Identifies the physical bus: heads whose addresses share it share one bus object."""
        return f"{self.interface}/{self.channel}"

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``can.Bus`` for this address."""
        return {"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate, **self.options}


def parse_can_address(address: DeviceAddress) -> CanAddress:
    """Parse ``address`` (scheme ``can``); see the module docstring for the grammar and errors."""
    interface, sep, channel = address.target.partition("/")
    if address.scheme != "can" or not sep or not interface or not channel:
        raise ConfigurationError(f"{address.text!r} is not a CAN address: expected can://INTERFACE/CHANNEL")
    if interface not in BACKENDS:
        raise ConfigurationError(
            f"{address.text!r}: unknown CAN interface {interface!r};"
            f" python-can knows {', '.join(sorted(can.VALID_INTERFACES))}"
        )
    options = dict(address.options)
    bitrate = DEFAULT_BITRATE
    if "bitrate" in options:
        text = options.pop("bitrate")
        try:
            bitrate = int(text)
        except ValueError:
            raise ConfigurationError(f"{address.text!r}: bitrate must be an integer, got {text!r}") from None
        if not 10_000 <= bitrate <= 1_000_000:
            raise ConfigurationError(f"{address.text!r}: bitrate={bitrate} is outside 10000..1000000 bit/s")
    accepted = _interface_parameters(interface)
    converted: dict[str, Any] = {}
    for key, text in options.items():
        if key not in accepted:
            names = ", ".join(["bitrate", *sorted(accepted)])
            raise ConfigurationError(
                f"{address.text!r}: python-can's {interface} interface takes no option {key!r};"
                f" it takes: {names}"
            )
        converted[key] = _convert(address.text, key, text, accepted[key])
    return CanAddress(interface, channel, bitrate, converted, address.text)


def check_can_head(address: DeviceAddress, context: DeviceContext) -> None:
    """The registry's check of ``can://`` heads: ``parse_can_address``, which opens nothing (the
    drives' settings are checked by their dataclasses and the rig)."""
    parse_can_address(address)


def _interface_parameters(interface: str) -> dict[str, type]:
    """Name -> value type (bool, int, float or str) of the parameters of ``interface``'s bus class."""
    module_name, class_name = BACKENDS[interface]
    try:
        bus_class = getattr(importlib.import_module(module_name), class_name)
    except Exception as err:  # python-can's vendor modules fail in many ways when their library is missing
        raise BackendUnavailableError(
            f"python-can's {interface} interface is unavailable: {type(err).__name__}: {err}"
        ) from None
    params = inspect.signature(bus_class.__init__).parameters.values()
    return {
        p.name: _value_type(p)
        for p in params
        if p.name not in _NOT_OPTIONS and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }


def _value_type(param: inspect.Parameter) -> type:
    """The parameter's annotated type if simple (``float`` beats ``int``: "Optional[float]"), else
    the type of its default, else ``str``."""
    annotation = param.annotation
    text = "" if annotation is param.empty else str(annotation)
    for kind in (bool, float, int):
        if re.search(rf"\b{kind.__name__}\b", text):
            return kind
    default = param.default
    return type(default) if isinstance(default, bool | int | float) else str


def _convert(text_address: str, key: str, text: str, kind: type) -> Any:
    """``text`` as ``kind`` (bool from true/false/1/0/yes/no/on/off)."""
    if kind is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise ConfigurationError(f"{text_address!r}: {key} must be true or false, got {text!r}")
    if kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            raise ConfigurationError(
                f"{text_address!r}: {key} must be {kind.__name__}, got {text!r}"
            ) from None
    return text


def open_bus(address: CanAddress) -> can.BusABC:
    """Open the bus of ``address``, translating python-can's and the vendors' errors (see module doc)."""
    where = f"CAN bus {address.text or address.key}"
    try:
        if address.interface == "slcan":  # python-can's slcan, reading in bulk (see drivers.cia402.slcan)
            from drivers.cia402.slcan import BufferedSlcanBus

            kwargs = address.bus_kwargs()
            del kwargs["interface"]
            return BufferedSlcanBus(**kwargs)
        return can.Bus(**address.bus_kwargs())
    except can.CanInterfaceNotImplementedError as err:
        raise BackendUnavailableError(f"{where}: interface unavailable: {err}") from None
    except can.CanInitializationError as err:
        if isinstance(err.__cause__, PermissionError):
            raise DeviceAccessError(f"{where}: permission denied: {err}") from None
        raise DeviceNotFoundError(f"{where}: cannot open it: {err}") from None
    except OSError as err:
        if err.errno in (errno.EACCES, errno.EPERM):
            raise DeviceAccessError(f"{where}: permission denied: {err}") from None
        if err.errno == errno.EBUSY:
            raise DeviceBusyError(f"{where}: busy: {err}") from None
        if err.errno in (errno.ENODEV, errno.ENOENT, errno.ENXIO):
            raise DeviceNotFoundError(f"{where}: no such device: {err}") from None
        # No errno: a vendor library that did not load (pcan); EAFNOSUPPORT: a kernel without SocketCAN.
        raise BackendUnavailableError(f"{where}: interface unavailable: {err}") from None
    except ValueError as err:
        raise ConfigurationError(f"{where}: {err}") from None
    except Exception as err:  # vendor backends fail on a missing library with anything (kvaser: NameError)
        raise BackendUnavailableError(
            f"{where}: interface unavailable: {type(err).__name__}: {err}"
        ) from None
