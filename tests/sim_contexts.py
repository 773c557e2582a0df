"""Device contexts of the shipped mock rig, for tests that open sim devices directly."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from drivers.registry import DeviceContext
from runtime.config import mock_rig

MOCK_RIG = mock_rig()
MOCK_INTRINSICS = MOCK_RIG.view[0].camera.intrinsics()


def mock_context(
    view: str, *, seed: int = 0, settings: Any = None, shared: dict[str, Any] | None = None
) -> DeviceContext:
    """The ``DeviceContext`` the mock rig gives the sim devices of ``view``.

    ``settings`` replaces the rig's ``[sim]`` settings (any object: the sim
    backends must reject what is not a ``SimSettings``).
    """
    rig_view = next(v for v in MOCK_RIG.view if v.name == view)
    context = MOCK_RIG.device_context(rig_view, seed, {} if shared is None else shared)
    return context if settings is None else replace(context, settings=settings)
