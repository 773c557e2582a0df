"""Fault injection settings of a simulated drive, and the TPDO path they act on (pure).

``FaultSettings`` are the standing faults; a drive takes them at construction and changes them
at run time (``SimDrive.set_faults`` and its shorthands).  One-shot faults (an EMCY with a given
code, a forced following-error fault) are methods of the drive.

``TpdoFaults`` sits between the drive's TPDOs and the bus.  Each TPDO first draws one uniform
number from the seeded generator while the drop probability is above zero (none at zero) and is
lost if the draw is below it; a surviving TPDO leaves ``tpdo_delay_syncs`` SYNCs later (0: at
once).  Frames keep their order, as in a CAN controller's transmit queue: a frame never overtakes
one queued before it, even after the delay was lowered.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

Frame = TypeVar("Frame")


@dataclass(frozen=True)
class FaultSettings:
    """Standing faults of one drive; all off by default."""

    heartbeat_lost: bool = False  # the heartbeat producer stops sending (the node still works)
    tpdo_drop_probability: float = 0.0  # each TPDO is lost with this probability
    tpdo_delay_syncs: int = 0  # each TPDO leaves this many SYNCs late
    bus_off: bool = False  # the node neither sends nor receives anything
    seed: int = 0  # seeds the TPDO drop draws

    def __post_init__(self) -> None:
        if not 0.0 <= self.tpdo_drop_probability <= 1.0:
            raise ValueError(f"tpdo_drop_probability must be in [0, 1], got {self.tpdo_drop_probability}")
        if self.tpdo_delay_syncs < 0:
            raise ValueError(f"tpdo_delay_syncs must be >= 0, got {self.tpdo_delay_syncs}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")


class TpdoFaults(Generic[Frame]):
    """Drops and delays TPDO frames per the settings; SYNCs are counted by the caller."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._queue: deque[tuple[int, Frame]] = deque()  # (SYNC count at which it leaves, frame)
        self.dropped = 0
        self.delayed = 0

    def submit(self, frames: list[Frame], sync_count: int, settings: FaultSettings) -> list[Frame]:
        """Pass TPDOs produced at SYNC ``sync_count``; return those that leave now, in order."""
        p = settings.tpdo_drop_probability
        for frame in frames:
            if p > 0.0 and self._rng.random() < p:
                self.dropped += 1
                continue
            leave = sync_count + settings.tpdo_delay_syncs
            if self._queue:
                leave = max(leave, self._queue[-1][0])
            if leave > sync_count:
                self.delayed += 1
            self._queue.append((leave, frame))
        return self.release(sync_count)

    def reseed(self, rng: np.random.Generator) -> None:
        """Draw from ``rng`` from now on (queued frames and counts stay)."""
        self._rng = rng

    def release(self, sync_count: int) -> list[Frame]:
        """Frames due by SYNC ``sync_count``, oldest first."""
        due: list[Frame] = []
        while self._queue and self._queue[0][0] <= sync_count:
            due.append(self._queue.popleft()[1])
        return due

    def clear(self) -> None:
        """Forget queued frames (a reset or bus-off empties the transmit queue)."""
        self._queue.clear()
