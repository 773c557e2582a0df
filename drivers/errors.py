"""The gazeloop error tree, named by what happened rather than by backend.

Every error a backend raises is one of these; backend-specific exceptions
(``serial.SerialException``, ``can.CanError``, ``usb.core.USBError``) are
translated at the boundary with ``raise ... from err`` so the runtime and the
CLI only ever need to know this tree.  Where a built-in fits, the class also
subclasses it, so ``except TimeoutError`` keeps working.

    GazeloopError
    ├── ConfigurationError (ValueError)   the rig file or an address is wrong
    ├── BackendUnavailableError (ImportError)
    │                                     the backend's library is missing or
    │                                     the scheme is unknown
    ├── DeviceNotFoundError (LookupError) nothing answers at that address
    │   ├── DeviceAccessError (PermissionError)
    │   │                                 it is there, but this user may not open it
    │   └── DeviceBusyError               it is there, but another process holds it
    ├── LifecycleError (RuntimeError)     a device asked out of its lifecycle's order
    ├── LinkBrokenError (ConnectionError) an open link went away underneath
    ├── DeviceTimeoutError (TimeoutError) a device did not answer in time
    └── DeviceFaultError                  the device reports a fault
"""

from __future__ import annotations


class GazeloopError(Exception):
    """Base class of every error gazeloop raises on purpose."""


class ConfigurationError(GazeloopError, ValueError):
    """A rig file, a device address or a parameter is invalid."""


class BackendUnavailableError(GazeloopError, ImportError):
    """The backend for an address cannot be loaded (unknown scheme or missing library)."""


class DeviceNotFoundError(GazeloopError, LookupError):
    """Nothing is present at the given device address."""


class DeviceAccessError(DeviceNotFoundError, PermissionError):
    """The device exists but this user may not open it (a udev rule or group is missing)."""


class DeviceBusyError(DeviceNotFoundError):
    """The device exists but another process (or a kernel driver) holds it."""


class LifecycleError(GazeloopError, RuntimeError):
    """A device was asked to do what its lifecycle state does not allow (``drivers.interfaces``):
    a program's mistake, not the rig's or the device's."""


class LinkBrokenError(GazeloopError, ConnectionError):
    """An open link to a device broke (unplugged, closed by the peer, bus-off)."""


class DeviceTimeoutError(GazeloopError, TimeoutError):
    """A device did not answer within its timeout."""


class DeviceFaultError(GazeloopError):
    """A device reported a fault state; ``device`` names it."""

    def __init__(self, device: str, message: str) -> None:
        super().__init__(f"{device}: {message}")
        self.device = device
