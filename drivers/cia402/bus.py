"""One CAN bus shared by the heads whose addresses name it: open once, SYNC once per cycle.

A rig's two heads usually hang on one bus.  ``SharedBus`` is that bus for
the whole run, kept in ``DeviceContext.shared`` under ``shared_bus_key``:

* Reference-counted: the first ``acquire()`` opens the python-can bus, a
  ``canopen.Network`` on it and the reader thread; the last ``release()``
  shuts them down.
* It knows every head registered on it (for the bus-load check and for node
  id conflicts) and which of them are active.
* ``cycle_written(head, time)``: each active head reports its write of the
  cycle at ``time``; once all of them have written, ONE SYNC goes out.  A
  cycle some active head did not write in gets no SYNC (counted
  ``incomplete_cycles``): its drives would act on stale targets.
* ``sync`` is ``(index, time)`` of the latest SYNC: the reader thread tags
  every received frame with it, so a TPDO is stamped with the SYNC it
  answers.  That attribution assumes a drive answers a SYNC before the next
  one (CiA 301's synchronous window), which the bus-load check keeps
  plausible.
* ``malformed_lines``: what the adapter sent that was neither a frame nor an
  answer, dropped by the slcan bus (``drivers.cia402.slcan``), over every
  opening of the bus; reception goes on past them.  Other interfaces hand
  python-can no such bytes: 0.

Reception.  Frames go to canopen's listener (which dispatches them by COB-ID
to the SDO clients, NMT masters and the heads' callbacks) from one of two
places, never both at once:

* while the heads configure, activate or stop the drives (SDO traffic that
  blocks its caller until the answer comes), from a small reader thread of
  the bus's own (``use_reader``);
* while the loop cycles, from ``poll()``, which each head's ``read()`` calls:
  every frame waiting is received in the loop's own thread (``use_polling``,
  at the end of ``activate``).  A reader thread in the loop's process would
  fight the busy-waiting loop for the GIL, and each handover costs up to the
  switch interval: measured, it tripled the board phase of a cycle.

Not ``can.Notifier``: on a bus that vanishes it either dies with a traceback
(error unhandled) or spins on the failing ``recv`` (error handled); the
reader and ``poll`` stop at the first error and keep it, and the heads raise
it as one ``LinkBrokenError``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Protocol

import can
import canopen

from drivers.cia402.address import CanAddress, open_bus
from drivers.cia402.busload import BusLoad, bus_load
from drivers.cia402.dictionary import SYNC_COB_ID
from drivers.cia402.slcan import BufferedSlcanBus
from drivers.errors import LinkBrokenError

log = logging.getLogger(__name__)

RECV_TIMEOUT_S = 0.05
"""The reader's wait per ``recv``: bounds how long ``release`` waits for the thread, not the latency."""


def shared_bus_key(address: CanAddress) -> str:
    """The ``DeviceContext.shared`` key of the bus of ``address``."""
    return f"cia402.bus/{address.key}"


class BusUser(Protocol):
    """What the bus needs to know of a head registered on it."""

    name: str

    @property
    def node_ids(self) -> tuple[int, ...]: ...

    @property
    def heartbeat_ms(self) -> tuple[int, ...]: ...

    @property
    def velocity_pdo(self) -> bool: ...

    @property
    def drive_labels(self) -> tuple[str, ...]: ...


def _malformed_lines(bus: can.BusABC | None) -> int:
    """The malformed lines ``bus`` dropped: an slcan bus counts them, no other bus meets any."""
    return bus.malformed_lines if isinstance(bus, BufferedSlcanBus) else 0


class _Reader:
    """The thread that receives frames and hands them to canopen's listeners."""

    def __init__(self, bus: can.BusABC, network: canopen.Network, name: str) -> None:
        self._bus = bus
        self._listeners = list(network.listeners)
        self._stop = threading.Event()
        self.error: Exception | None = None
        self._thread = threading.Thread(target=self._run, name=f"cia402 reader {name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(RECV_TIMEOUT_S)
            except (can.CanError, OSError, ValueError) as err:
                self.error = err
                return
            if msg is not None:
                for listener in self._listeners:
                    listener.on_message_received(msg)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5 * RECV_TIMEOUT_S + 1.0)


class SharedBus:
    """The bus of one ``can://INTERFACE/CHANNEL``; see the module docstring."""

    def __init__(self, address: CanAddress, opener: Callable[[], can.BusABC] | None = None) -> None:
        """``opener`` opens the python-can bus (default: ``open_bus(address)``; a simulator's own link)."""
        self.address = address
        self._opener = opener or (lambda: open_bus(address))
        self.users: list[BusUser] = []
        self.bus: can.BusABC | None = None
        self.network: canopen.Network | None = None
        self._reader: _Reader | None = None
        self._listeners: list[can.Listener] = []
        self._error: Exception | None = None  # what stopped reception, once the reader is gone
        self._acquired = 0
        self._active: set[BusUser] = set()
        self._written: set[BusUser] = set()
        self._cycle_time: float | None = None
        self._sync_msg = can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)
        self.sync: tuple[int, float] = (0, float("-inf"))
        self.syncs = 0
        self.incomplete_cycles = 0
        self._malformed_closed = 0  # malformed_lines of the buses already shut down

    # -- membership ---------------------------------------------------------------------------------

    def register(self, user: BusUser) -> None:
        """Count ``user`` on this bus; ``ValueError`` naming the head that already has one of its ids."""
        for other in self.users:
            taken = set(other.node_ids) & set(user.node_ids)
            if taken:
                raise ValueError(
                    f"node id {min(taken)} of {user.name} is taken on {self.address.key} by {other.name}"
                )
        self.users.append(user)

    def unregister(self, user: BusUser) -> None:
        if user in self.users:
            self.users.remove(user)
        self.set_active(user, False)

    def load(self, period: float) -> BusLoad:
        """The worst-case load of every registered head's traffic at ``period``."""
        heartbeats = [ms for user in self.users for ms in user.heartbeat_ms]
        velocity = any(user.velocity_pdo for user in self.users)
        return bus_load(self.address.bitrate, period, heartbeats, velocity_pdo=velocity)

    def set_active(self, user: BusUser, active: bool) -> None:
        """Whether the SYNC of a cycle waits for ``user``'s write."""
        if active:
            self._active.add(user)
        else:
            self._active.discard(user)
            self._written.discard(user)

    # -- lifetime -----------------------------------------------------------------------------------

    def acquire(self) -> canopen.Network:
        """The network on the open bus; the first call opens it (errors of ``address.open_bus``)."""
        if self._acquired == 0:
            bus = self._opener()
            network = canopen.Network(bus)
            self.bus, self.network = bus, network
            self._listeners = list(network.listeners)
            self._error = None
            self._reader = _Reader(bus, network, self.address.key)
            self.sync = (0, float("-inf"))
        self._acquired += 1
        assert self.network is not None
        return self.network

    def release(self) -> None:
        """Undo one ``acquire``; the last one stops the reader and shuts the bus down.  Never raises."""
        if self._acquired == 0:
            return
        self._acquired -= 1
        if self._acquired:
            return
        reader, bus = self._reader, self.bus
        self._reader, self.network, self.bus = None, None, None
        self._listeners = []
        if reader is not None:
            reader.stop()
        self._malformed_closed += _malformed_lines(bus)
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as err:  # a vanished bus may fail its shutdown too; release never raises
                log.debug("%s: shutdown: %s", self.address.key, err)

    @property
    def malformed_lines(self) -> int:
        """Lines the adapter sent that were neither a frame nor an answer, dropped; never decreases."""
        return self._malformed_closed + _malformed_lines(self.bus)

    @property
    def error(self) -> Exception | None:
        """The error that stopped reception (the bus went away), or None."""
        if self._reader is not None and self._reader.error is not None:
            return self._reader.error
        return self._error

    # -- reception ----------------------------------------------------------------------------------

    def use_reader(self) -> None:
        """Receive on the reader thread from now on (before SDO traffic, which waits for answers)."""
        if self._reader is None and self.bus is not None and self.network is not None and self._error is None:
            self._reader = _Reader(self.bus, self.network, self.address.key)

    def use_polling(self) -> None:
        """Receive only in ``poll()`` from now on: stops the reader thread (waits up to its recv timeout)."""
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.stop()
            self._error = self._error or reader.error

    def poll(self) -> None:
        """Hand every frame waiting on the bus to the listeners, now, in this thread; never blocks.

        A no-op while the reader thread receives.  A failing bus is kept as ``error``.
        """
        bus = self.bus
        if self._reader is not None or bus is None or self._error is not None:
            return
        try:
            while (msg := bus.recv(0.0)) is not None:
                for listener in self._listeners:
                    listener.on_message_received(msg)
        except (can.CanError, OSError, ValueError) as err:
            self._error = err

    def check(self) -> None:
        """Raise ``LinkBrokenError`` if the bus went away underneath."""
        error = self.error
        if error is not None:
            raise self._broken(f"broke ({error})")

    def _broken(self, what: str) -> LinkBrokenError:
        """The error for a bus gone away: what happened and every drive lost with it."""
        lost = ", ".join(label for user in self.users for label in user.drive_labels)
        return LinkBrokenError(f"CAN bus {self.address.key} {what}: lost {lost}")

    # -- the cycle ----------------------------------------------------------------------------------

    def send(self, msg: can.Message) -> None:
        """Send one frame now (python-can's non-blocking default); ``LinkBrokenError`` if it fails."""
        bus, network = self.bus, self.network
        if bus is None or network is None:
            raise LinkBrokenError(f"CAN bus {self.address.key} is closed")
        try:
            with network.send_lock:
                bus.send(msg)
        except (can.CanError, OSError) as err:
            raise self._broken(f"cannot send ({err})") from None

    def send_sync(self) -> None:
        """A SYNC outside the cycle (a stop in progress: CSP drives may run their ramps on SYNC).

        It leaves ``sync`` alone: what answers it is not a sample of the loop.
        """
        self.send(self._sync_msg)

    def cycle_written(self, user: BusUser, time: float) -> None:
        """``user`` wrote its RPDOs of the cycle at ``time``; send the SYNC once every active head has."""
        if time != self._cycle_time:
            if self._written:
                self.incomplete_cycles += 1
            self._written.clear()
            self._cycle_time = time
        self._written.add(user)
        if self._written >= self._active:
            # Tag first, send second: a TPDO can only answer a SYNC that is already out.
            self.sync = (self.sync[0] + 1, time)
            self._written.clear()
            self._cycle_time = None
            self.syncs += 1
            self.send(self._sync_msg)
