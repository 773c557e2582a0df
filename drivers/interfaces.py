"""The two device interfaces every backend implements, and their lifecycle.

Lifecycle, the same for both (after ros2_control's hardware components)::

    (constructed) --configure()--> configured --activate()--> active
         ^                             |  ^                     |
         |                          close()  +--deactivate()----+
         +------------------------- closed  <-- close() from any state

* ``configure()`` opens the link, checks the device is what the rig file says
  (handshake, capabilities) and reads its initial state.  Raises
  ``DeviceNotFoundError``, ``DeviceTimeoutError`` or ``ConfigurationError``.
* ``activate()`` starts the device working: a board starts streaming, a head
  enables its drives.  Only then may the loop call ``read`` and ``write``.
* In each cycle the loop calls ``read(time, period)`` once, early, and
  ``write(time, period, ...)`` once, late.  ``time`` is the cycle's nominal
  time in seconds on the run's clock and ``period`` the base period.  A
  backend never reads a clock itself: the time it is given is the time.
  Neither call blocks: a backend that needs to wait on I/O does it on its own
  thread and hands over what has arrived.
* ``deactivate()`` stops the work (stop streaming; bring drives to a stop and
  disable them).  It must succeed even if the link is broken, and it is a
  no-op on a device that is not active (so cleanup can call it blindly).
* ``close()`` releases everything.  It is idempotent and never raises.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol, runtime_checkable

from drivers.types import (
    AxisLimits,
    BoardRequest,
    FeatureFrame,
    HeadSetpoint,
    HeadState,
    TargetTruth,
)


class Device(ABC):
    """What both device kinds share: a name, a lifecycle, and counters."""

    def __init__(self, name: str) -> None:
        self.name = name

    @abstractmethod
    def configure(self) -> None:
        """Open the link and check the device; see the module docstring."""

    @abstractmethod
    def activate(self) -> None:
        """Start the device working; ``read``/``write`` are allowed afterwards."""

    @abstractmethod
    def deactivate(self) -> None:
        """Stop the device working; must succeed on a broken link."""

    @abstractmethod
    def close(self) -> None:
        """Release every resource.  Idempotent; never raises."""

    def counters(self) -> dict[str, int]:
        """Monotonic event counters (frames, drops, faults...) for the run summary."""
        return {}

    def outage(self) -> str | None:
        """Why the device is down (it delivers nothing until it recovers), or None while it works.

        One line naming what is lost, when and why, e.g. ``link to serial:///dev/pts/5 lost at
        2.31 s (nothing received for 0.5 s while streaming)``.  A device that recovers by itself
        (a board's driver reconnecting) reports its outage here instead of raising from ``read``;
        after ``close()`` it tells the state at close, so a run's summary can say that a device
        was still down at its end.  Never raises; cheap (read once per run, never in a cycle).
        """
        return None


class VisionBoard(Device):
    """A source of feature frames (a CPV board, its simulator, a software board)."""

    @abstractmethod
    def read(self, time: float, period: float) -> FeatureFrame | None:
        """Return the newest complete frame that arrived since the last call, or None.

        Frames superseded by a newer one before the loop read them are
        dropped and counted (``counters()["superseded"]``): the loop always
        acts on the freshest data.
        """

    @abstractmethod
    def write(self, time: float, period: float, request: BoardRequest) -> None:
        """Send what the host asks of the board for the coming frames."""


class PanTiltHead(Device):
    """A two-axis servo head (pan, then tilt) in cyclic synchronous position mode."""

    @property
    @abstractmethod
    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        """(pan, tilt) limits as configured on the device."""

    @abstractmethod
    def read(self, time: float, period: float) -> HeadState:
        """Return the newest measured state; ``HeadState.fault`` set if the drive faulted."""

    @abstractmethod
    def write(self, time: float, period: float, setpoint: HeadSetpoint) -> None:
        """Send the position setpoint for the next cycle.

        The runtime has already passed it through ``runtime.safety``; a
        backend may clamp again but never extrapolates beyond it.
        """


@runtime_checkable
class GroundTruthSource(Protocol):
    """Implemented by simulated devices that know the true target state."""

    def target_truth(self, time: float) -> TargetTruth:
        """The target's true state at ``time`` on the run's clock."""
        ...
