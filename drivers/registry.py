"""Device addresses and the registry that turns them into backends.

An address is URL-like, ``scheme://rest?key=value&...``:

* ``sim://board/left``, ``sim://head/left``: the simulated devices of the mock rig
* ``sim+pty://board/left``: the mock rig's board as simulated firmware in a process of
  its own, behind a real pty, read by the real serial driver
* ``sim+can://head/left``: the mock rig's head as two simulated CiA 402 drives on a virtual
  CAN bus, commanded by the real CAN head driver
* ``serial:///dev/ttyACM0?baud=...`` (any pyserial URL after ``serial://``)
* ``usb://VID:PID[/SERIAL]``, ``can://slcan//dev/ttyACM1?bitrate=1000000``
* ``opencv://0``, ``opencv:///path/video.mp4``: a camera or video file as a software board
  (the chip's algorithm on the host, ``drivers.opencv_board``)
* ``replay://runs/a.mcap#left``: view ``left``'s board or head as a recording holds it
  (``runtime.recording.devices``, ``gazeloop replay``)

The registry maps a scheme to ``("module", "factory")`` strings and imports
the module only when an address with that scheme is opened (as python-can
does for its interfaces), so a missing optional library fails only for the
user who asked for that backend, with one ``BackendUnavailableError``.

Checks.  What can be known of a device before opening it is checked when the
rig is loaded (``runtime.config``), through ``check_board``/``check_head``: the
scheme must be known and its backend importable, and the scheme's check in
``BOARD_CHECKS``/``HEAD_CHECKS`` parses the address with the backend's own
parsers (its target and ``?options``, against the settings where they
interact), opening and starting nothing.  The declared facts about backends
the rig needs are here too: which cannot run on the virtual clock
(``REALTIME_SCHEMES``) and which heads take a ``CanHeadConfig`` (``CAN_HEAD_SCHEMES``).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple, TypeVar
from urllib.parse import parse_qsl

from drivers.errors import BackendUnavailableError, ConfigurationError
from drivers.geometry import CameraIntrinsics, HeadMount
from drivers.interfaces import PanTiltHead, VisionBoard
from drivers.types import AxisLimits

_Settings = TypeVar("_Settings")

# scheme -> (module, factory).  A factory takes (DeviceAddress, DeviceContext).
BOARD_BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("sim_backends.devices", "open_sim_board"),
    "serial": ("drivers.cpv_board", "open_cpv_board"),
    "usb": ("drivers.cpv_board", "open_cpv_board"),
    # the mock rig's board as simulated firmware in its own process, behind a real transport
    "sim+pty": ("sim_backends.transported", "open_transported_board"),
    # a recording played back (runtime.replay)
    "replay": ("runtime.recording.devices", "open_replay_board"),
    # any OpenCV camera or video file, thresholded and self-windowed on the host
    "opencv": ("drivers.opencv_board", "open_opencv_board"),
}
HEAD_BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("sim_backends.devices", "open_sim_head"),
    "can": ("drivers.cia402.head", "open_can_head"),
    # the mock rig's head as simulated CiA 402 drives on a virtual CAN bus, behind the real driver
    "sim+can": ("sim_backends.can_heads", "open_sim_can_head"),
    "replay": ("runtime.recording.devices", "open_replay_head"),
}


# scheme -> (module, check).  A check takes (DeviceAddress, DeviceContext), raises
# ConfigurationError for what opening the address would refuse, and opens nothing.
BOARD_CHECKS: dict[str, tuple[str, str]] = {
    "sim": ("sim_backends.devices", "check_sim_board"),
    "serial": ("drivers.cpv_board", "check_cpv_board"),
    "usb": ("drivers.cpv_board", "check_cpv_board"),
    "sim+pty": ("sim_backends.transported", "check_transported_board"),
    "replay": ("runtime.recording.devices", "check_replay"),
    "opencv": ("drivers.opencv_board", "check_opencv_board"),
}
HEAD_CHECKS: dict[str, tuple[str, str]] = {
    "sim": ("sim_backends.devices", "check_sim_head"),
    "can": ("drivers.cia402.address", "check_can_head"),
    "sim+can": ("sim_backends.can_heads", "check_sim_can_head"),
    "replay": ("runtime.recording.devices", "check_replay"),
}

REALTIME_SCHEMES: dict[str, str] = {
    "serial": "a CPV board streams its frames in real time",
    "usb": "a CPV board streams its frames in real time",
    "sim+pty": "the simulated firmware streams its frames in real time",
    "opencv": "a camera or video delivers its frames in real time",
    "can": "CAN drives keep their heartbeats and watchdogs in real time",
    "sim+can": "simulated CAN drives send their heartbeats in real time",
}
"""Schemes whose devices keep time of their own, which a virtual clock would outrun: why, per scheme."""

CAN_HEAD_SCHEMES = ("can", "sim+can")
"""Head schemes whose backends take a ``CanHeadConfig`` (``drivers.cia402.settings``) as settings."""


class DeviceAddress(NamedTuple):
    """A parsed device address; ``text`` is what the user wrote."""

    scheme: str
    target: str
    options: dict[str, str]
    text: str

    def integer_option(self, key: str, default: int | None, lo: int, hi: int) -> int | None:
        """Option ``key`` as an integer in ``lo..hi``, ``default`` when absent;
        ``ConfigurationError`` naming the address when it is not one."""
        if key not in self.options:
            return default
        try:
            value = int(self.options[key])
        except ValueError:
            raise ConfigurationError(
                f"{self.text!r}: {key} must be an integer, got {self.options[key]!r}"
            ) from None
        if not lo <= value <= hi:
            raise ConfigurationError(f"{self.text!r}: {key}={value} is outside {lo}..{hi}")
        return value


def parse_address(text: str) -> DeviceAddress:
    """Split ``scheme://target?k=v&...``; raise ``ConfigurationError`` if it is not one."""
    scheme, sep, rest = text.partition("://")
    if not sep or not scheme or not scheme.replace("+", "").isalnum():
        raise ConfigurationError(f"device address {text!r} is not of the form scheme://target")
    target, _, query = rest.partition("?")
    try:
        options = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
    except ValueError:
        raise ConfigurationError(f"device address {text!r} has a malformed ?key=value part") from None
    return DeviceAddress(scheme.lower(), target, options, text)


@dataclass
class DeviceContext:
    """What a backend factory gets besides its address.

    ``name`` is the view the device serves ("left", "right"); the geometry is
    the rig file's for that view.  ``settings`` holds backend-specific
    configuration already validated by the runtime (for ``sim://``, the rig
    file's ``[sim]`` table as ``sim_backends.settings.SimSettings``).
    ``shared`` is one dict per run, for backends whose devices share state
    (the simulated world, one CAN bus for several heads).  ``self_window`` is the
    rig's ``tracking.self_window`` (one of ``drivers.types.SELF_WINDOW_MODES``):
    a board configures its chip in that mode or refuses with ``ConfigurationError``.
    """

    name: str
    intrinsics: CameraIntrinsics
    mount: HeadMount
    limits: tuple[AxisLimits, AxisLimits]
    period: float
    seed: int
    settings: Any = field(default_factory=dict)
    shared: dict[str, Any] = field(default_factory=dict)
    self_window: str = "2d"

    def settings_as(self, kind: type[_Settings], scheme: str) -> _Settings:
        """``settings`` as a ``kind`` (an empty mapping, i.e. none given: ``kind()``'s defaults).

        ``ConfigurationError`` naming ``scheme`` when the runtime passed something else.
        """
        settings: Any = self.settings
        if isinstance(settings, kind):
            return settings
        if isinstance(settings, Mapping) and not settings:
            return kind()
        raise ConfigurationError(
            f"{self.name}: {scheme}:// devices need a {kind.__name__}, got {type(settings).__name__}"
        )


def _load(table: Mapping[str, tuple[str, str]], kind: str, address: DeviceAddress) -> Any:
    try:
        module_name, factory_name = table[address.scheme]
    except KeyError:
        known = ", ".join(f"{s}://" for s in sorted(table))
        raise BackendUnavailableError(
            f"no {kind} backend for {address.text!r}: unknown scheme {address.scheme!r} (known: {known})"
        ) from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise BackendUnavailableError(
            f"the {address.scheme}:// {kind} backend needs {err.name or module_name!r},"
            " which is not installed"
        ) from None
    return getattr(module, factory_name)


def _check(
    backends: Mapping[str, tuple[str, str]],
    checks: Mapping[str, tuple[str, str]],
    kind: str,
    address: str | DeviceAddress,
    context: DeviceContext,
) -> DeviceAddress:
    parsed = parse_address(address) if isinstance(address, str) else address
    _load(backends, kind, parsed)  # an unknown scheme or a missing library, as opening would find
    if parsed.scheme in checks:
        _load(checks, kind, parsed)(parsed, context)
    return parsed


def check_board(address: str | DeviceAddress, context: DeviceContext) -> DeviceAddress:
    """The parsed ``address`` of a vision board, checked as ``open_board`` would, opening nothing."""
    return _check(BOARD_BACKENDS, BOARD_CHECKS, "vision board", address, context)


def check_head(address: str | DeviceAddress, context: DeviceContext) -> DeviceAddress:
    """The parsed ``address`` of a pan-tilt head, checked as ``open_head`` would, opening nothing."""
    return _check(HEAD_BACKENDS, HEAD_CHECKS, "pan-tilt head", address, context)


def open_board(address: str | DeviceAddress, context: DeviceContext) -> VisionBoard:
    """Construct (not yet configure) the vision board at ``address``."""
    parsed = parse_address(address) if isinstance(address, str) else address
    return _load(BOARD_BACKENDS, "vision board", parsed)(parsed, context)


def open_head(address: str | DeviceAddress, context: DeviceContext) -> PanTiltHead:
    """Construct (not yet configure) the pan-tilt head at ``address``."""
    parsed = parse_address(address) if isinstance(address, str) else address
    return _load(HEAD_BACKENDS, "pan-tilt head", parsed)(parsed, context)
