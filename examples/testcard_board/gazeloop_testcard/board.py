"""``testcard://board/VIEW?radius=PX``: a board whose every frame holds one window with the
moments of a disc of ``radius`` pixels (12 by default) at the image centre.

It keeps the contract of ``drivers.interfaces`` by implementing the hooks only: the base class
checks the lifecycle.  It reads no clock: a frame is exposed at the time the loop reads it.
"""

from __future__ import annotations

import math

from drivers.errors import ConfigurationError
from drivers.interfaces import VisionBoard
from drivers.registry import DeviceAddress, DeviceContext
from drivers.types import BoardRequest, FeatureFrame, Moments, WindowFeatures, WindowFlags


class TestcardBoard(VisionBoard):
    def __init__(self, name: str, centre: tuple[float, float], radius: float) -> None:
        super().__init__(name)
        u, v = centre
        area = math.pi * radius * radius
        second = area * radius * radius / 4  # a disc's central second moment about each axis
        moments = (area, area * u, area * v, second + area * u * u, area * u * v, second + area * v * v)
        self._window = WindowFeatures(Moments(*(round(m) for m in moments)))  # a chip's sums: integers
        self._frames = 0
        self._reacquired = False

    def _configure(self) -> None:
        pass  # nothing to open

    def _activate(self) -> None:
        self._reacquired = True  # the first frame after a start re-acquires, as a chip's does

    def _deactivate(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _read(self, time: float, period: float) -> FeatureFrame:
        window = self._window
        if self._reacquired:
            self._reacquired = False
            window = window._replace(flags=WindowFlags.REACQUIRING)
        self._frames += 1
        return FeatureFrame(self._frames, time, (window,))

    def _write(self, time: float, period: float, request: BoardRequest) -> None:
        self._reacquired = self._reacquired or request.reacquire

    def counters(self) -> dict[str, int]:
        return {"frames": self._frames}


def _radius(address: DeviceAddress) -> float:
    what, _, view = address.target.partition("/")
    if what != "board" or not view:
        raise ConfigurationError(f"{address.text!r}: expected testcard://board/VIEW")
    unknown = set(address.options) - {"radius"}
    if unknown:
        raise ConfigurationError(f"{address.text!r}: unknown option {sorted(unknown)[0]}")
    return float(address.integer_option("radius", 12, 1, 60) or 12)


def check_testcard(address: DeviceAddress, context: DeviceContext) -> None:
    _radius(address)


def open_testcard(address: DeviceAddress, context: DeviceContext) -> TestcardBoard:
    k = context.intrinsics
    return TestcardBoard(f"testcard {context.name}", (k.cx, k.cy), _radius(address))
