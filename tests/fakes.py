"""Small recording doubles of the device interfaces (for scheduler tests) and of simulated link devices."""

from __future__ import annotations

from drivers.interfaces import PanTiltHead, VisionBoard
from drivers.types import AxisLimits, AxisState, BoardRequest, FeatureFrame, HeadSetpoint, HeadState
from sim_backends.links import ScriptedDevice

LIMITS = AxisLimits(-1.0, 1.0, 10.0, 1000.0)
Log = list[tuple[str, str, float]]


class _Recording:
    """Logs every lifecycle hook the device's base calls as (call, "kind.name", 0.0) into a shared list."""

    label: str
    log: Log

    def _configure(self) -> None:
        self.log.append(("configure", self.label, 0.0))

    def _activate(self) -> None:
        self.log.append(("activate", self.label, 0.0))

    def _deactivate(self) -> None:
        self.log.append(("deactivate", self.label, 0.0))

    def _close(self) -> None:
        self.log.append(("close", self.label, 0.0))


class RecordingBoard(_Recording, VisionBoard):
    """A board that logs every call and yields no frames."""

    def __init__(self, name: str, log: Log) -> None:
        VisionBoard.__init__(self, name)
        self.log, self.label = log, f"board.{name}"

    def _read(self, time: float, period: float) -> FeatureFrame | None:
        self.log.append(("read", self.label, time))
        return None

    def _write(self, time: float, period: float, request: BoardRequest) -> None:
        self.log.append(("write", self.label, time))


class RecordingHead(_Recording, PanTiltHead):
    """A head that logs every call, stands still at zero and keeps the setpoints it was sent."""

    def __init__(self, name: str, log: Log) -> None:
        PanTiltHead.__init__(self, name)
        self.log, self.label = log, f"head.{name}"
        self.setpoints: list[HeadSetpoint] = []

    @property
    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        return LIMITS, LIMITS

    def _read(self, time: float, period: float) -> HeadState:
        self.log.append(("read", self.label, time))
        return HeadState(time, AxisState(0.0, 0.0), AxisState(0.0, 0.0))

    def _write(self, time: float, period: float, setpoint: HeadSetpoint) -> None:
        self.log.append(("write", self.label, time))
        self.setpoints.append(setpoint)


class AfterTheHostSpeaks(ScriptedDevice):
    """A ``ScriptedDevice`` whose script starts when the host's first byte arrives.

    pyserial's open discards whatever has arrived before it returns (``reset_input_buffer``: a
    socket:// port reads it away, a device node is flushed), so a device that spoke as soon as
    the session began lost its first bytes whenever a loaded machine made the host's open slow.
    """

    def transmit(self, now: float, budget: int) -> bytes:
        return super().transmit(now, budget) if self.received else b""
