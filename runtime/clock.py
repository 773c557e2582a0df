"""The two clocks behind one interface: virtual and real-time.

The scheduler is the only reader of a clock.  It asks ``wait_until(deadline)``
at each cycle boundary and passes the cycle's *nominal* time (``index *
period``) to every component, so what a component sees never depends on how
late the machine woke up.

* ``VirtualClock``: time advances only when the scheduler waits, and jumps
  exactly to the deadline.  A run is bit-reproducible and as fast as the
  host can compute it.
* ``RealTimeClock``: absolute deadlines on ``time.monotonic_ns`` (never
  ``now + period``, so errors never accumulate into drift).  It sleeps until
  ``spin`` before the deadline, then busy-waits the last stretch, because
  the kernel's sleep overshoots by tens of microseconds.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod


class Clock(ABC):
    """Run time in integer nanoseconds since ``start()``."""

    realtime: bool
    unix_time_ns_at_zero: int = 0
    """The UNIX time (ns) of run time zero, set by ``start()``; 0 for a clock whose time is not
    wall time (a virtual run's): what a message leaving the run for other machines is stamped on."""

    @abstractmethod
    def start(self) -> None:
        """Anchor time zero at the current instant."""

    @abstractmethod
    def now_ns(self) -> int:
        """Nanoseconds since ``start()``."""

    @abstractmethod
    def wait_until(self, deadline_ns: int) -> int:
        """Return at ``deadline_ns`` or as soon after it as possible; return the time then."""


class VirtualClock(Clock):
    """Time stands still while the cycle computes and jumps to each deadline."""

    realtime = False

    def __init__(self) -> None:
        self._now = 0

    def start(self) -> None:
        self._now = 0

    def now_ns(self) -> int:
        return self._now

    def wait_until(self, deadline_ns: int) -> int:
        if deadline_ns > self._now:
            self._now = deadline_ns
        return self._now


class RealTimeClock(Clock):
    """Absolute deadlines on the monotonic clock; sleep, then spin the last ``spin_ns``."""

    realtime = True

    def __init__(self, spin_ns: int = 200_000) -> None:
        self.spin_ns = spin_ns
        self._t0 = time.monotonic_ns()

    def start(self) -> None:
        self._t0 = time.monotonic_ns()
        self.unix_time_ns_at_zero = time.time_ns()

    def now_ns(self) -> int:
        return time.monotonic_ns() - self._t0

    def wait_until(self, deadline_ns: int) -> int:
        target = self._t0 + deadline_ns
        remaining = target - time.monotonic_ns()
        if remaining > self.spin_ns:
            time.sleep((remaining - self.spin_ns) * 1e-9)
        now = time.monotonic_ns()
        while now < target:
            now = time.monotonic_ns()
        return now - self._t0
