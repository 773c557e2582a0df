"""Byte-level transports for simulated devices: the wire, not the protocol.

A simulated device implements ``ByteDevice`` (bytes in, bytes out, told the
time); the transports serve it to a host through real OS machinery, so the
host's driver runs its production code path:

* ``pty_server``: a pseudo-terminal (``serial:///dev/pts/N``), in process or
  in a child process (``spawn_pty_device``);
* ``tcp_server``: a TCP socket (``socket://127.0.0.1:PORT``);
* ``usb``: an in-process USB device behind a pyusb backend;
* ``rate``: the link bandwidth every transport enforces;
* ``faults``: a damaged stream (``FaultyDevice``) and an unplugged link
  (``LinkSchedule``), usable with any transport.

Nothing here knows the message format; the one framing fact used (a frame
ends at a 0x00 delimiter) is a parameter of ``FaultyDevice``.  The transport
modules are imported on demand (``from sim_backends.links.usb import ...``);
this package only re-exports the device contract, the rate model and faults.
"""

from sim_backends.links.device import ByteDevice, DeviceFactory, EchoDevice, ScriptedDevice
from sim_backends.links.faults import FaultCounts, FaultyDevice, LinkSchedule
from sim_backends.links.rate import USB_FULL_SPEED_RATE, RateLimiter, uart_rate

__all__ = [
    "USB_FULL_SPEED_RATE",
    "ByteDevice",
    "DeviceFactory",
    "EchoDevice",
    "FaultCounts",
    "FaultyDevice",
    "LinkSchedule",
    "RateLimiter",
    "ScriptedDevice",
    "uart_rate",
]
