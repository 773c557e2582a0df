"""An in-process CAN link whose drive end handles each frame inside the host's ``send``.

python-can's ``virtual`` bus hands each frame to a queue that the drives' notifier thread
empties: in the loop's process that thread and the busy-waiting loop take turns at the GIL,
and every turn costs up to the switch interval (measured: cycles of 1.0-1.2 ms instead of
~0.4 ms, ``docs/benchmarks.md``).  Here there is no thread on the way in: ``host.send(frame)``
calls the drives' canopen listeners at once, in the caller's thread, so a SYNC's step and its
TPDOs are done when ``send`` returns; what the drives send goes to the host end's queue, which
the host reads as from any bus (``recv``).  Frames the drives send from threads of their own
(the heartbeat producer's periodic task) take the same queue.

This is a simulation shortcut, not a model of a wire: no bit timing, no arbitration, no
bus-off.  ``DirectLink.host`` is a python-can bus for the master; ``DirectLink.drives`` the bus
a ``DriveRack`` attaches to with ``notifier=False``, after which ``attach(network)`` routes the
host's frames to that network's listeners.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import can
import canopen


class _HostEnd(can.BusABC):
    """The master's end: ``send`` runs the drives' listeners; ``recv`` takes what they sent."""

    def __init__(self, link: DirectLink) -> None:
        self._link = link
        self.channel_info = "gazeloop direct link (host)"
        super().__init__(channel="direct")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._link.to_drives(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._link.from_drives.get(block=timeout != 0, timeout=timeout), False
        except queue.Empty:
            return None, False


class _DrivesEnd(can.BusABC):
    """The drives' end: ``send`` queues a frame for the host; nothing is ever received here."""

    def __init__(self, link: DirectLink) -> None:
        self._link = link
        self.channel_info = "gazeloop direct link (drives)"
        super().__init__(channel="direct")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        # Stamped in place, not copied: the only sender here is the drives' canopen Network,
        # which builds a new Message for every frame (the host's end copies: its driver
        # reuses its RPDO and SYNC messages).
        msg.timestamp = time.time()
        msg.is_rx = True
        self._link.to_host(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if timeout:
            time.sleep(timeout)  # the drives hear the host through attach(), not here
        return None, False


def _stamped(msg: can.Message) -> can.Message:
    """A copy with a receive timestamp, as a bus delivers it (the host's driver reuses its objects)."""
    return can.Message(
        timestamp=time.time(),
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        dlc=msg.dlc,
        data=bytes(msg.data),
        is_rx=True,
    )


class DirectLink:
    """The two ends and the routing between them; see the module docstring."""

    def __init__(self) -> None:
        self.from_drives: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self.to_host: Callable[[can.Message], None] = self.from_drives.put  # see push_to
        self.host: can.BusABC = _HostEnd(self)
        self.drives: can.BusABC = _DrivesEnd(self)
        self._listeners: list[Any] = []
        self._lock = threading.Lock()  # the host's cycle and its SDO client may both send

    def attach(self, network: canopen.Network) -> None:
        """Route every frame the host sends to ``network``'s listeners (the drives' side)."""
        self._listeners = list(network.listeners)

    def push_to(self, receiver: Callable[[can.Message], None] | None) -> None:
        """Hand every frame the drives send to ``receiver``, in the sending thread, instead of
        queueing it for ``host.recv`` (None: queue again).  For a host that takes frames pushed
        to it: a thread reading ``host`` would be one more thread hop per frame."""
        self.to_host = receiver or self.from_drives.put

    def close(self) -> None:
        """Shut both ends down (the host's SharedBus may have done its end already)."""
        self.drives.shutdown()
        self.host.shutdown()

    def to_drives(self, msg: can.Message) -> None:
        frame = _stamped(msg)
        with self._lock:
            for listener in self._listeners:
                listener.on_message_received(frame)
