"""One simulated node's own connection to a canopen ``Network``, with a switch in it.

canopen's ``LocalNode`` services (SDO server, NMT slave with its heartbeat, EMCY producer) talk to
a ``Network`` directly, and the heartbeat would be a python-can periodic task sending straight to
the bus.  A simulated node must be able to go bus-off (send and receive nothing), lose its
heartbeat while everything else goes on, and stop its heartbeat thread for good when it closes
(python-can's ``ThreadBasedCyclicSendTask.stop`` does not wait for its thread, which may then send
on a bus already shut down).  So the node is associated with a ``NodePort`` instead: it offers
the part of the ``Network`` interface a ``LocalNode`` uses (``subscribe``, ``unsubscribe``,
``send_message``, ``send_periodic``) and forwards to the real network unless switched off.

Received frames reach a callback only while the port is not bus-off and ``accepts(can_id)`` says
so (the drive's NMT state decides, e.g. nothing but NMT while stopped).  Periodic tasks are
threads of their own, on real time (a simulated device may keep its own clock), started and
stopped by the NMT slave through ``send_periodic``; ``close`` stops and joins them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import can
import canopen

logger = logging.getLogger(__name__)

Callback = Callable[[int, bytearray, float], None]


class NodePort:
    """What a ``LocalNode`` sees as its network; ``bus_off`` and ``periodic_muted`` are the switch."""

    def __init__(self, network: canopen.Network, accepts: Callable[[int], bool]) -> None:
        self._network = network
        self._accepts = accepts
        self.bus_off = False  # nothing in, nothing out
        self.periodic_muted = False  # periodic tasks keep time but send nothing (a lost heartbeat)
        self._lock = threading.Lock()
        self._subscriptions: list[tuple[int, Callback, Callback]] = []  # (COB-ID, callback, gated)
        self._tasks: list[PeriodicTask] = []

    def subscribe(self, can_id: int, callback: Callback) -> None:
        """Deliver frames with ``can_id`` to ``callback`` while the switch lets them through."""

        def gated(cob_id: int, data: bytearray, timestamp: float) -> None:
            if not self.bus_off and self._accepts(cob_id):
                callback(cob_id, data, timestamp)

        with self._lock:
            self._subscriptions.append((can_id, callback, gated))
        self._network.subscribe(can_id, gated)

    def unsubscribe(self, can_id: int, callback: Callback | None = None) -> None:
        """Stop delivering ``can_id`` to ``callback`` (to every callback of this port if None)."""
        with self._lock:
            gone = [
                s for s in self._subscriptions if s[0] == can_id and (callback is None or s[1] == callback)
            ]
            for entry in gone:
                self._subscriptions.remove(entry)
        for _, _, gated in gone:
            self._network.unsubscribe(can_id, gated)

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """Send one frame, unless bus-off."""
        if not self.bus_off:
            self._network.send_message(can_id, data, remote)

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> PeriodicTask:
        """Start sending ``data`` every ``period`` s (the NMT slave's heartbeat)."""
        if remote:
            raise ValueError("a simulated node sends no periodic remote frames")
        task = PeriodicTask(self, can_id, data, period)
        with self._lock:
            self._tasks.append(task)
        return task

    def close(self) -> None:
        """Stop every periodic task (joining its thread) and drop every subscription."""
        with self._lock:
            tasks, self._tasks = self._tasks, []
            subscriptions, self._subscriptions = self._subscriptions, []
        for task in tasks:
            task.stop()
        for can_id, _, gated in subscriptions:
            self._network.unsubscribe(can_id, gated)

    def _forget(self, task: PeriodicTask) -> None:
        with self._lock:
            if task in self._tasks:
                self._tasks.remove(task)

    def _send_periodic_frame(self, can_id: int, data: bytes) -> None:
        if not self.periodic_muted:
            self.send_message(can_id, data)


class PeriodicTask:
    """A frame sent every ``period`` s on a thread; ``update`` and ``stop`` as canopen expects."""

    def __init__(self, port: NodePort, can_id: int, data: bytes, period: float) -> None:
        if period <= 0.0:
            raise ValueError(f"period must be > 0, got {period}")
        self._port = port
        self._can_id = can_id
        self._data = bytes(data)
        self._period = period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"sim node 0x{can_id:X} periodic", daemon=True)
        self._thread.start()

    def update(self, data: bytes) -> None:
        """Send ``data`` from the next period on."""
        self._data = bytes(data)

    def stop(self) -> None:
        """Stop sending; returns once the thread has ended (unless called from it)."""
        self._stop.set()
        if threading.current_thread() is not self._thread:
            self._thread.join()
        self._port._forget(self)

    def _run(self) -> None:
        due = time.monotonic() + self._period
        while not self._stop.wait(max(0.0, due - time.monotonic())):
            try:
                self._port._send_periodic_frame(self._can_id, self._data)
            except can.CanError as err:
                logger.warning("periodic frame 0x%X stopped: %s", self._can_id, err)
                return
            due += self._period
