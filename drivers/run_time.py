"""Where the run's time axis sits on the host's monotonic clock, for drivers that stamp frames there.

A board driver stamps what it receives with ``time.monotonic`` on its own thread, and must hand
the loop frames stamped on the run's clock (the ``time`` the scheduler passes to ``read``).  The
loop never tells a driver its epoch, but a real-time loop calls ``read(time, ...)`` at
``epoch + time`` or later, never earlier: the smallest ``monotonic() - time`` seen over the
calls is the epoch plus the quickest call.  Learning it from the first call alone, as the drivers
once did, kept that call's lateness (start-up makes it the latest of the run, up to milliseconds)
as a bias on every frame of the run, different for each board.

On a virtual clock that runs faster than real time the offset follows the newest call, so a
frame's time is the newest cycle's minus the frame's age.  The simulated boards behind ptys use
the same estimate in the other direction, from the loop's stamped head records
(``sim_backends.head_angles``).
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable


class RunTimeAxis:
    """The run's epoch on the monotonic clock, from stamps taken at or after run times.

    ``observe(stamp, time)`` for each pair (a NaN stamp is ignored); ``offset(time)`` observes a
    call at run ``time`` now.  Run time = monotonic stamp - offset.  Before any observation the
    offset is infinite.
    """

    def __init__(self, clock: Callable[[], float] = _time.monotonic) -> None:
        self._clock = clock
        self._offset = math.inf

    @property
    def epoch(self) -> float:
        """The estimate so far (inf before any observation)."""
        return self._offset

    def observe(self, stamp: float, time: float) -> float:
        """The epoch estimate after ``stamp`` (monotonic s) was taken at or after run ``time``."""
        lag = stamp - time
        if lag < self._offset:  # False for NaN
            self._offset = lag
        return self._offset

    def offset(self, time: float) -> float:
        """The epoch estimate after a call at run ``time`` now (s on the monotonic clock)."""
        return self.observe(self._clock(), time)
