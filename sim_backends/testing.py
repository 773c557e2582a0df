"""Test doubles for the mock rig: device contexts without a rig file.

The numbers are a plausible mock rig (two 128 x 128 cameras 10 cm apart on
the rig's x axis, looking along +z); the rig file shipped with the runtime is
the authority and may differ.
"""

from __future__ import annotations

from typing import Any

from drivers.geometry import CameraIntrinsics, HeadMount, Pose
from drivers.registry import DeviceContext
from drivers.types import AxisLimits
from sim_backends.settings import SimSettings

MOCK_INTRINSICS = CameraIntrinsics(fx=160.0, fy=160.0, cx=63.5, cy=63.5)
MOCK_BASELINE_M = 0.10
MOCK_PAN_LIMITS = AxisLimits(-1.5, 1.5, 15.0, 3000.0)
MOCK_TILT_LIMITS = AxisLimits(-1.0, 1.0, 15.0, 3000.0)
MOCK_PERIOD_S = 1e-3


def mock_mount(view: str) -> HeadMount:
    """The head mount of ``view`` ("left" at x = -5 cm, "right" at x = +5 cm)."""
    x = {"left": -0.5, "right": 0.5}[view] * MOCK_BASELINE_M
    return HeadMount(base=Pose.from_euler((x, 0.0, 0.0), (0.0, 0.0, 0.0)), hand_eye=Pose.identity())


def mock_context(
    view: str,
    *,
    seed: int = 0,
    settings: SimSettings | None = None,
    shared: dict[str, Any] | None = None,
) -> DeviceContext:
    """A ``DeviceContext`` for a sim device of ``view`` on the mock rig."""
    return DeviceContext(
        name=view,
        intrinsics=MOCK_INTRINSICS,
        mount=mock_mount(view),
        limits=(MOCK_PAN_LIMITS, MOCK_TILT_LIMITS),
        period=MOCK_PERIOD_S,
        seed=seed,
        settings=settings if settings is not None else {},
        shared=shared if shared is not None else {},
    )
