"""Small recording doubles of the device interfaces, for scheduler tests."""

from __future__ import annotations

from drivers.interfaces import PanTiltHead, VisionBoard
from drivers.types import AxisLimits, AxisState, BoardRequest, FeatureFrame, HeadSetpoint, HeadState

LIMITS = AxisLimits(-1.0, 1.0, 10.0, 1000.0)


class RecordingBoard(VisionBoard):
    """A board that logs every call into a shared list and yields no frames."""

    def __init__(self, name: str, log: list[tuple[str, str, float]]) -> None:
        super().__init__(name)
        self.log = log
        self.label = f"board.{name}"

    def configure(self) -> None:
        self.log.append(("configure", self.label, 0.0))

    def activate(self) -> None:
        self.log.append(("activate", self.label, 0.0))

    def deactivate(self) -> None:
        self.log.append(("deactivate", self.label, 0.0))

    def close(self) -> None:
        self.log.append(("close", self.label, 0.0))

    def read(self, time: float, period: float) -> FeatureFrame | None:
        self.log.append(("read", self.label, time))
        return None

    def write(self, time: float, period: float, request: BoardRequest) -> None:
        self.log.append(("write", self.label, time))


class RecordingHead(PanTiltHead):
    def __init__(self, name: str, log: list[tuple[str, str, float]]) -> None:
        super().__init__(name)
        self.log = log
        self.label = f"head.{name}"
        self.setpoints: list[HeadSetpoint] = []

    @property
    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        return LIMITS, LIMITS

    def configure(self) -> None:
        self.log.append(("configure", self.label, 0.0))

    def activate(self) -> None:
        self.log.append(("activate", self.label, 0.0))

    def deactivate(self) -> None:
        self.log.append(("deactivate", self.label, 0.0))

    def close(self) -> None:
        self.log.append(("close", self.label, 0.0))

    def read(self, time: float, period: float) -> HeadState:
        self.log.append(("read", self.label, time))
        return HeadState(time, AxisState(0.0, 0.0), AxisState(0.0, 0.0))

    def write(self, time: float, period: float, setpoint: HeadSetpoint) -> None:
        self.log.append(("write", self.label, time))
        self.setpoints.append(setpoint)
