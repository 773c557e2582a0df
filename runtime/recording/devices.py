"""Boards and heads that play a recording back: ``replay://FILE.mcap#VIEW``.

Addresses (no ``?options``)::

    replay://runs/a.mcap#left      the board or the head of view ``left`` as recorded

Each cycle a replay board returns the feature frame (or the absence of one) that the recorded
run read in the cycle of the same index, and a replay head the head state; what the loop
writes to them is counted and dropped.  A replay is open loop: the heads moved as they were
recorded, and a mask or a setpoint of a changed pipeline does not change what was seen.

All the replay devices of one recording share one reader (``context.shared``), which reads
the file once, front to back; the cycle's index is ``round(time / period)``.  When the
recording holds the simulator's ground truth, the first view's board is a
``GroundTruthSource``: every answer the recorded run got is given back exactly, and a time
not asked then is interpolated between the nearest answers.  Virtual clock only (the
replay's clock, ``runtime.replay``).
"""

from __future__ import annotations

from pathlib import Path

from drivers.errors import ConfigurationError, DeviceNotFoundError
from drivers.interfaces import PanTiltHead, VisionBoard
from drivers.registry import DeviceAddress, DeviceContext
from drivers.types import AxisLimits, BoardRequest, FeatureFrame, HeadSetpoint, HeadState, TargetTruth
from runtime.recording.reader import CycleInputs, Recording

SHARED_KEY = "replay.inputs"


def split_replay_address(address: DeviceAddress) -> tuple[Path, str]:
    """(file, view) of ``replay://FILE#VIEW``; ``ConfigurationError`` when it is not one."""
    path, sep, view = address.target.rpartition("#")
    if not sep or not path or not view or address.options:
        raise ConfigurationError(f"{address.text!r}: a replay address is replay://FILE.mcap#VIEW")
    return Path(path), view


def check_replay(address: DeviceAddress, context: DeviceContext) -> None:
    """The registry's check: the address's form and its view; opening the file waits for ``open``."""
    _, view = split_replay_address(address)
    if view != context.name:
        raise ConfigurationError(f"{address.text!r}: serves view {view!r}, not {context.name!r}")


def _inputs(address: DeviceAddress, context: DeviceContext) -> CycleInputs:
    path, view = split_replay_address(address)
    check_replay(address, context)
    per_file: dict[Path, CycleInputs] = context.shared.setdefault(SHARED_KEY, {})
    key = path.resolve()
    if key not in per_file:
        if not path.is_file():
            raise DeviceNotFoundError(f"{address.text!r}: no recording {str(path)!r}")
        per_file[key] = CycleInputs(Recording(path))
    inputs = per_file[key]
    if view not in inputs.recording.views:
        raise ConfigurationError(
            f"{address.text!r}: the recording has views {', '.join(inputs.recording.views)}, not {view!r}"
        )
    return inputs


class _ReplayDevice:
    """The lifecycle both kinds share: nothing to open, nothing to stop."""

    def __init__(self, inputs: CycleInputs, view: str, period: float) -> None:
        self.inputs = inputs
        self.view = view
        self.period = period
        self.writes = 0
        self.missing = 0  # cycles the recording does not hold for this device

    def _configure(self) -> None:
        pass

    def _activate(self) -> None:
        pass

    def _deactivate(self) -> None:
        pass

    def _close(self) -> None:
        self.inputs.recording.close()

    def _load(self, time: float) -> None:
        self.inputs.load(round(time / self.period))


class ReplayBoard(_ReplayDevice, VisionBoard):
    def __init__(self, name: str, inputs: CycleInputs, view: str, period: float) -> None:
        VisionBoard.__init__(self, name)
        _ReplayDevice.__init__(self, inputs, view, period)

    def _read(self, time: float, period: float) -> FeatureFrame | None:
        self._load(time)
        if self.view not in self.inputs.frames:
            self.missing += 1
            return None
        return self.inputs.frames[self.view]

    def _write(self, time: float, period: float, request: BoardRequest) -> None:
        self.writes += 1

    def counters(self) -> dict[str, int]:
        return {"requests_dropped": self.writes, "cycles_not_recorded": self.missing}


class ReplayBoardWithTruth(ReplayBoard):
    """The first view's board of a recording with ground truth: also a ``GroundTruthSource``."""

    def target_truth(self, time: float) -> TargetTruth:
        return self.inputs.truth_at(time)


class ReplayHead(_ReplayDevice, PanTiltHead):
    def __init__(
        self, name: str, inputs: CycleInputs, view: str, period: float, limits: tuple[AxisLimits, AxisLimits]
    ) -> None:
        PanTiltHead.__init__(self, name)
        _ReplayDevice.__init__(self, inputs, view, period)
        self._limits = limits
        self._last: HeadState | None = None

    @property
    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        return self._limits

    def _read(self, time: float, period: float) -> HeadState:
        self._load(time)
        state = self.inputs.heads.get(self.view)
        if state is None:
            # a cycle the recording does not hold: the last state again (the loop needs one)
            self.missing += 1
            if self._last is None:
                raise ConfigurationError(f"{self.name}: the recording holds no head state for this view")
            return self._last
        self._last = state
        return state

    def _write(self, time: float, period: float, setpoint: HeadSetpoint) -> None:
        self.writes += 1

    def counters(self) -> dict[str, int]:
        return {"setpoints_dropped": self.writes, "cycles_not_recorded": self.missing}


def open_replay_board(address: DeviceAddress, context: DeviceContext) -> ReplayBoard:
    inputs = _inputs(address, context)
    _, view = split_replay_address(address)
    has_truth = inputs.recording.message_counts().get("/gazeloop/truth", 0) > 0
    first = view == inputs.recording.views[0]
    kind = ReplayBoardWithTruth if has_truth and first else ReplayBoard
    return kind(f"replay board {view}", inputs, view, context.period)


def open_replay_head(address: DeviceAddress, context: DeviceContext) -> ReplayHead:
    inputs = _inputs(address, context)
    _, view = split_replay_address(address)
    return ReplayHead(f"replay head {view}", inputs, view, context.period, context.limits)
