"""``DriveRack``: simulated CiA 402 drives on one CAN bus, as a context manager.

The rack is the drives' side of the bus: one canopen ``Network`` on one python-can bus, every drive
a node on it.  It needs a bus connection of its own (python-can's ``virtual`` bus delivers a frame
to every *other* bus object on the channel, so a master in the same process opens its own), which
is either given (``bus=...``: any python-can bus, e.g. an slcan adapter's; the rack leaves it open)
or opened from ``bus_kwargs`` (``interface="virtual", channel="gz"``; the rack shuts it down).

``open`` (or ``with``) starts the network's notifier and powers the drives on in node-id order, so
each sends its boot-up message; ``close`` stops their heartbeats, detaches them, stops the notifier
and shuts down a bus it opened.  ``close`` is idempotent and returns within about
``NOTIFIER_CYCLE_S`` (canopen's default notifier reads with a 1 s timeout, which ``stop`` waits out).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from types import TracebackType
from typing import Any

import can
import canopen

from sim_backends.cia402.drive import SimDrive
from sim_backends.cia402.faults import FaultSettings
from sim_backends.settings import AxisPhysics

NOTIFIER_CYCLE_S = 0.02


class DriveRack:
    """Drives for ``axes`` (node ids, or node id -> ``AxisPhysics``) on one bus."""

    def __init__(
        self,
        axes: Mapping[int, AxisPhysics] | Iterable[int],
        *,
        bus: can.BusABC | None = None,
        faults: Mapping[int, FaultSettings] | None = None,
        **bus_kwargs: Any,
    ) -> None:
        physics = dict(axes) if isinstance(axes, Mapping) else {node_id: AxisPhysics() for node_id in axes}
        if not physics:
            raise ValueError("a DriveRack needs at least one drive")
        if bus is not None and bus_kwargs:
            raise ValueError("give either a bus or the arguments to open one, not both")
        if bus is None and not bus_kwargs:
            raise ValueError("give a python-can bus or its arguments, e.g. interface='virtual', channel='gz'")
        faults = dict(faults or {})
        unknown = set(faults) - set(physics)
        if unknown:
            raise ValueError(f"faults given for nodes without a drive: {sorted(unknown)}")
        self._bus = bus
        self._bus_kwargs = bus_kwargs
        self._drives = {
            node_id: SimDrive(node_id, physics[node_id], faults=faults.get(node_id))
            for node_id in sorted(physics)
        }
        self.network: canopen.Network | None = None

    @property
    def drives(self) -> dict[int, SimDrive]:
        """The drives by node id."""
        return dict(self._drives)

    def __getitem__(self, node_id: int) -> SimDrive:
        return self._drives[node_id]

    def __iter__(self) -> Iterator[SimDrive]:
        return iter(self._drives.values())

    def __len__(self) -> int:
        return len(self._drives)

    def open(self) -> DriveRack:
        """Connect to the bus and power every drive on (boot-up messages go out now)."""
        if self.network is not None:
            raise RuntimeError("the DriveRack is already open")
        network = canopen.Network(self._bus)
        network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        network.connect(**self._bus_kwargs)
        self.network = network
        try:
            for drive in self._drives.values():
                drive.connect(network)
            for drive in self._drives.values():
                drive.power_on()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop every drive, the notifier, and the bus if the rack opened it."""
        network, self.network = self.network, None
        if network is None:
            return
        for drive in self._drives.values():
            drive.close()
        if network.notifier is not None:
            network.notifier.stop(network.NOTIFIER_SHUTDOWN_TIMEOUT)
        if self._bus is None and network.bus is not None:
            network.bus.shutdown()

    def __enter__(self) -> DriveRack:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
