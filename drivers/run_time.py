"""Where the run's time axis sits on the host's monotonic clock, for drivers that stamp frames there.

A board driver stamps what it receives with ``time.monotonic`` on its own thread, and must hand
the loop frames stamped on the run's clock (the ``time`` the scheduler passes to ``read``).  The
loop never tells a driver its epoch, but a real-time loop calls ``read(time, ...)`` at
``epoch + time`` or later, never earlier: the smallest ``monotonic() - time`` seen over the
calls is the epoch plus the quickest call.  Learning it from the first call alone, as the drivers
once did, kept that call's lateness (start-up makes it the latest of the run, up to milliseconds)
as a bias on every frame of the run, different for each board.

On a virtual clock that runs faster than real time the offset follows the newest call, so a
frame's time is the newest cycle's minus the frame's age.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable


class RunTimeAxis:
    """``offset(time)`` at each ``read(time, ...)``; ``run time = monotonic stamp - offset``."""

    def __init__(self, clock: Callable[[], float] = _time.monotonic) -> None:
        self._clock = clock
        self._offset = math.inf

    def offset(self, time: float) -> float:
        """The epoch estimate after a call at run ``time`` now (s on the monotonic clock)."""
        lag = self._clock() - time
        if lag < self._offset:
            self._offset = lag
        return self._offset
