"""The two device interfaces every backend implements, and their lifecycle.

Lifecycle, the same for both (after ros2_control's hardware components)::

    unconfigured --configure()--> configured --activate()--> active
         |                           |  ^                      |
         |                           |  +----deactivate()------+
         +-------------------------- + --close()--> closed <---+  (from any state; final)

``Device`` owns the state and checks every transition, once for every backend (as python-can's
``BusABC`` does for its buses): its public methods check the state, call the backend's hook
(``_configure``, ``_activate``, ``_deactivate``, ``_close``, ``_read``, ``_write``) and move to the
next state.  A call the state does not allow raises ``LifecycleError`` and calls no hook.

* ``configure()`` opens the link, checks the device is what the rig file says
  (handshake, capabilities) and reads its initial state.  Raises
  ``DeviceNotFoundError``, ``DeviceTimeoutError`` or ``ConfigurationError``; then the device
  stays unconfigured (``close()`` still releases what the attempt opened).  Only from unconfigured:
  a closed device is never configured again (open a new one).
* ``activate()`` starts the device working: a board starts streaming, a head
  enables its drives.  Only from configured; only then may the loop call ``read`` and ``write``.
* In each cycle the loop calls ``read(time, period)`` once, early, and
  ``write(time, period, ...)`` once, late.  ``time`` is the cycle's nominal
  time in seconds on the run's clock and ``period`` the base period.  A
  backend never reads a clock itself: the time it is given is the time.
  Neither call blocks: a backend that needs to wait on I/O does it on its own
  thread and hands over what has arrived.
* ``deactivate()`` stops the work (stop streaming; bring drives to a stop and
  disable them).  It succeeds even if the link is broken (a hook's error is logged, and the
  device is configured again), and it is a no-op on a device that is not active (so cleanup
  can call it blindly).
* ``close()`` releases everything, from any state (an active device is deactivated first).  It
  is idempotent and never raises.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from enum import Enum
from typing import Protocol, runtime_checkable

from drivers.errors import LifecycleError
from drivers.types import (
    AxisLimits,
    BoardRequest,
    FeatureFrame,
    HeadSetpoint,
    HeadState,
    TargetTruth,
)

log = logging.getLogger("gazeloop.devices")


class LifecycleState(Enum):
    UNCONFIGURED = "unconfigured"
    CONFIGURED = "configured"
    ACTIVE = "active"
    CLOSED = "closed"


class Device(ABC):
    """What both device kinds share: a name, the lifecycle, and counters.

    A backend implements the hooks; the public methods are the lifecycle's and are not
    overridden."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._state = LifecycleState.UNCONFIGURED

    @property
    def state(self) -> LifecycleState:
        """Where the device is in its lifecycle."""
        return self._state

    def configure(self) -> None:
        """Open the link and check the device; see the module docstring."""
        self._require("configure", LifecycleState.UNCONFIGURED)
        self._configure()
        self._state = LifecycleState.CONFIGURED

    def activate(self) -> None:
        """Start the device working; ``read``/``write`` are allowed afterwards."""
        self._require("activate", LifecycleState.CONFIGURED)
        self._activate()
        self._state = LifecycleState.ACTIVE

    def deactivate(self) -> None:
        """Stop the device working: a no-op unless active; never raises (a broken link is logged)."""
        if self._state is not LifecycleState.ACTIVE:
            return
        try:
            self._deactivate()
        except Exception as err:  # the contract: a broken link must not keep the others active
            log.warning("%s: deactivate: %s", self.name, err)
        finally:
            self._state = LifecycleState.CONFIGURED

    def close(self) -> None:
        """Release every resource, deactivating first if active.  Idempotent; never raises."""
        if self._state is LifecycleState.CLOSED:
            return
        self.deactivate()
        try:
            self._close()
        except Exception as err:  # close never raises
            log.warning("%s: close: %s", self.name, err)
        finally:
            self._state = LifecycleState.CLOSED

    def _require(self, call: str, state: LifecycleState) -> None:
        if self._state is not state:
            raise LifecycleError(
                f"{self.name}: {call}() needs a {state.value} device; it is {self._state.value}"
            )

    def _require_active(self, call: str) -> None:
        if self._state is not LifecycleState.ACTIVE:
            raise LifecycleError(f"{self.name}: {call}() needs an active device; it is {self._state.value}")

    # ---- the backend's hooks

    @abstractmethod
    def _configure(self) -> None:
        """Open the link and check the device (unconfigured -> configured)."""

    @abstractmethod
    def _activate(self) -> None:
        """Start the device working (configured -> active)."""

    @abstractmethod
    def _deactivate(self) -> None:
        """Stop the device working (active -> configured); should not raise on a broken link."""

    @abstractmethod
    def _close(self) -> None:
        """Release every resource, from a configured or unconfigured (maybe half-opened) device."""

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

    def read(self, time: float, period: float) -> FeatureFrame | None:
        """Return the newest complete frame that arrived since the last call, or None.

        Frames superseded by a newer one before the loop read them are
        dropped and counted (``counters()["superseded"]``): the loop always
        acts on the freshest data.
        """
        if self._state is not LifecycleState.ACTIVE:
            self._require_active("read")
        return self._read(time, period)

    def write(self, time: float, period: float, request: BoardRequest) -> None:
        """Send what the host asks of the board for the coming frames."""
        if self._state is not LifecycleState.ACTIVE:
            self._require_active("write")
        self._write(time, period, request)

    @abstractmethod
    def _read(self, time: float, period: float) -> FeatureFrame | None:
        """``read``'s work, on an active board."""

    @abstractmethod
    def _write(self, time: float, period: float, request: BoardRequest) -> None:
        """``write``'s work, on an active board."""


class PanTiltHead(Device):
    """A two-axis servo head (pan, then tilt) in cyclic synchronous position mode."""

    @property
    @abstractmethod
    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        """(pan, tilt) limits as configured on the device."""

    def read(self, time: float, period: float) -> HeadState:
        """Return the newest measured state; ``HeadState.fault`` set if the drive faulted."""
        if self._state is not LifecycleState.ACTIVE:
            self._require_active("read")
        return self._read(time, period)

    def write(self, time: float, period: float, setpoint: HeadSetpoint) -> None:
        """Send the position setpoint for the next cycle.

        The runtime has already passed it through ``runtime.safety``; a
        backend may clamp again but never extrapolates beyond it.
        """
        if self._state is not LifecycleState.ACTIVE:
            self._require_active("write")
        self._write(time, period, setpoint)

    @abstractmethod
    def _read(self, time: float, period: float) -> HeadState:
        """``read``'s work, on an active head."""

    @abstractmethod
    def _write(self, time: float, period: float, setpoint: HeadSetpoint) -> None:
        """``write``'s work, on an active head."""


@runtime_checkable
class GroundTruthSource(Protocol):
    """Implemented by simulated devices that know the true target state."""

    def target_truth(self, time: float) -> TargetTruth:
        """The target's true state at ``time`` on the run's clock."""
        ...
