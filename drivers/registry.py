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

The registry maps a scheme to a ``BackendSpec``: the backend's module and factory as strings,
imported only when an address with that scheme is opened (as python-can does for its
interfaces), so a missing optional library fails only for the user who asked for that backend,
with one ``BackendUnavailableError``; and what the backend declares it needs: the real-time
clock, a settings table of the rig file, the simulator, a thread or process of its own.  The
runtime reads those declarations, never the scheme names.  Built-in backends are in ``BOARDS``
and ``HEADS``; an installed package adds its own under the entry-point groups
``gazeloop.boards`` and ``gazeloop.heads`` (the entry point's name is the scheme, its value a
``BackendSpec``: docs/backends.md).

Checks.  What can be known of a device before opening it is checked when the
rig is loaded (``runtime.config``), through ``check_board``/``check_head``: the
scheme must be known and its backend importable, and the backend's ``check``
parses the address with the backend's own parsers (its target and ``?options``,
against the settings where they interact), opening and starting nothing.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple, TypeVar
from urllib.parse import parse_qsl

from drivers.errors import BackendUnavailableError, ConfigurationError
from drivers.geometry import CameraIntrinsics, HeadMount
from drivers.interfaces import PanTiltHead, VisionBoard
from drivers.types import AxisLimits

_Settings = TypeVar("_Settings")

#: The class of the rig file's ``[sim]`` table that the built-in simulated backends read.
BUILTIN_SIM_SETTINGS = "sim_backends.settings:SimSettings"


@dataclass(frozen=True)
class BackendSpec:
    """What a backend declares about itself: where its code is, and what it needs from a run.

    ``module`` is imported only when an address of the scheme is checked or opened.  ``factory``
    (in ``module``) takes ``(DeviceAddress, DeviceContext)`` and returns an unconfigured device;
    ``check``, if given, takes the same, raises ``ConfigurationError`` for what opening would
    refuse, and opens nothing: a function of ``module``, or ``"other.module:function"`` to keep a
    rig's check from importing the backend's libraries.
    """

    module: str
    factory: str
    check: str | None = None
    summary: str = ""
    realtime_only: str = ""
    """Why its devices cannot run on the virtual clock (they keep time of their own), or ''."""
    settings: Literal["", "sim", "can"] = ""
    """The rig file's settings its context carries (``DeviceContext.settings``): the simulator's
    ``[sim]`` table, a CAN head's bus and drives (``CanHeadConfig``), or none."""
    simulated: bool = False
    """It simulates (reads the rig's ``[sim]`` table, knows the true target)."""
    sim_settings_class: str = BUILTIN_SIM_SETTINGS
    """For a backend that reads ``[sim]`` (``simulated`` or ``settings="sim"``): that table's
    dataclass, ``module:Class``, imported only when a rig has such a device."""
    runs: Literal["in the loop", "thread", "process"] = "in the loop"
    """Where its work runs besides the loop's calls: its own thread(s) or a process of its own."""
    needs: tuple[str, ...] = ()
    """The top-level modules it needs beyond gazeloop's own dependencies' (found, not imported,
    when a rig is checked: a missing one is reported before anything opens)."""


BOARDS: dict[str, BackendSpec] = {
    "sim": BackendSpec(
        "sim_backends.devices", "open_sim_board", "sim_backends.addresses:check_sim_board",
        "the mock rig's simulated board",
        settings="sim", simulated=True,
    ),
    "serial": BackendSpec(
        "drivers.cpv_board", "open_cpv_board", "check_cpv_board", "a CPV board on a serial port or socket",
        realtime_only="a CPV board streams its frames in real time", runs="thread", needs=("serial",),
    ),
    "usb": BackendSpec(
        "drivers.cpv_board", "open_cpv_board", "check_cpv_board",
        "a CPV board on a vendor-class USB interface",
        realtime_only="a CPV board streams its frames in real time", runs="thread", needs=("usb",),
    ),
    "sim+pty": BackendSpec(
        "sim_backends.transported", "open_transported_board", "check_transported_board",
        "the mock rig's board as simulated firmware behind a pty, read by the serial driver",
        realtime_only="the simulated firmware streams its frames in real time", settings="sim",
        simulated=True, runs="process", needs=("serial",),
    ),
    "replay": BackendSpec(
        "runtime.recording.devices", "open_replay_board", "check_replay",
        "a view's board as a recording holds it",
    ),
    "opencv": BackendSpec(
        "drivers.opencv_board", "open_opencv_board", "check_opencv_board",
        "a camera or video file, thresholded and self-windowed on the host",
        realtime_only="a camera or video delivers its frames in real time", runs="thread", needs=("cv2",),
    ),
}  # fmt: skip
HEADS: dict[str, BackendSpec] = {
    "sim": BackendSpec(
        "sim_backends.devices", "open_sim_head", "sim_backends.addresses:check_sim_head",
        "the mock rig's simulated head",
        settings="sim", simulated=True,
    ),
    "can": BackendSpec(
        "drivers.cia402.head", "open_can_head", "drivers.cia402.address:check_can_head",
        "two CiA 402 drives on a CAN bus",
        realtime_only="CAN drives keep their heartbeats and watchdogs in real time", settings="can",
        runs="thread", needs=("can", "canopen"),
    ),
    "sim+can": BackendSpec(
        "sim_backends.can_heads", "open_sim_can_head", "check_sim_can_head",
        "the mock rig's head as simulated CiA 402 drives on a virtual CAN bus, behind the CAN driver",
        realtime_only="simulated CAN drives send their heartbeats in real time", settings="can",
        simulated=True, runs="thread", needs=("can", "canopen"),
    ),
    "replay": BackendSpec(
        "runtime.recording.devices", "open_replay_head", "check_replay",
        "a view's head as a recording holds it",
    ),
}  # fmt: skip
"""The built-in backends by scheme.  Others come from the entry-point groups ``gazeloop.boards``
and ``gazeloop.heads`` (``backends``); a built-in scheme cannot be taken over."""

ENTRY_POINT_GROUPS = {"vision board": "gazeloop.boards", "pan-tilt head": "gazeloop.heads"}


def backends(kind: str) -> dict[str, BackendSpec]:
    """Every backend of ``kind`` ("vision board" or "pan-tilt head") by scheme: the built-in ones
    and those installed packages declare by entry point (their specs loaded, not their code)."""
    found = dict(_builtin(kind))
    for name in sorted(_plugins(ENTRY_POINT_GROUPS[kind])):
        if name not in found:
            found[name] = _plugin_spec(kind, name)
    return found


def backend_spec(kind: str, scheme: str) -> BackendSpec:
    """The spec of ``scheme``'s backend of ``kind``; ``BackendUnavailableError`` if there is none."""
    builtin = _builtin(kind)
    if scheme in builtin:
        return builtin[scheme]
    plugins = _plugins(ENTRY_POINT_GROUPS[kind])
    if scheme in plugins:
        return _plugin_spec(kind, scheme)
    known = ", ".join(f"{s}://" for s in sorted(builtin.keys() | plugins.keys()))
    raise BackendUnavailableError(f"unknown scheme {scheme!r} (known: {known})")


def format_backends() -> str:
    """The installed backends, one line each: scheme, where it comes from, what it needs, what it is.
    A plugged-in backend that cannot load is listed with why."""
    lines = []
    for kind in ENTRY_POINT_GROUPS:
        lines.append(f"{kind}s:")
        plugins = _plugins(ENTRY_POINT_GROUPS[kind])
        for scheme in sorted(_builtin(kind).keys() | plugins.keys()):
            origin = "built in" if scheme in _builtin(kind) else f"plugin {plugins[scheme].value}"
            try:
                spec = backend_spec(kind, scheme)
            except BackendUnavailableError as err:
                lines.append(f"  {scheme + '://':<10} {origin}: {err}")
                continue
            needs = [f"settings [{spec.settings}]"] if spec.settings else []
            needs += ["real-time clock"] if spec.realtime_only else []
            needs += [f"own {spec.runs}"] if spec.runs != "in the loop" else []
            lines.append(
                f"  {scheme + '://':<10} {origin:<10} {spec.summary} ({', '.join(needs) or 'nothing else'})"
            )
    return "\n".join(lines)


def _builtin(kind: str) -> dict[str, BackendSpec]:
    return BOARDS if kind == "vision board" else HEADS


@functools.cache
def _plugins(group: str) -> dict[str, importlib.metadata.EntryPoint]:
    """The entry points of ``group`` by name (read once: installed packages do not change in a run)."""
    return {point.name: point for point in importlib.metadata.entry_points(group=group)}


def _plugin_spec(kind: str, scheme: str) -> BackendSpec:
    point = _plugins(ENTRY_POINT_GROUPS[kind])[scheme]
    try:
        spec = point.load()
    except Exception as err:  # a plugin's import error is its own: one line, naming it
        raise BackendUnavailableError(
            f"the {scheme}:// {kind} backend ({point.value}) cannot load: {err}"
        ) from None
    if not isinstance(spec, BackendSpec):
        raise BackendUnavailableError(
            f"the {scheme}:// {kind} backend's entry point {point.value} is not a BackendSpec"
        )
    return spec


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


def _spec_of(kind: str, address: DeviceAddress) -> BackendSpec:
    """``backend_spec`` of ``address``'s scheme, its error naming the address."""
    try:
        return backend_spec(kind, address.scheme)
    except BackendUnavailableError as err:
        raise BackendUnavailableError(f"no {kind} backend for {address.text!r}: {err}") from None


def _find(kind: str, address: DeviceAddress) -> None:
    """``BackendUnavailableError`` unless ``address``'s backend module and what it needs are
    installed; imports none of them (a rig's check must not compile a simulator's kernels)."""
    spec = _spec_of(kind, address)
    for name in (*spec.needs, spec.module):
        try:
            found = importlib.util.find_spec(name)
        except ImportError:  # a parent package that is missing
            found = None
        if found is None:
            missing = name.partition(".")[0]
            raise BackendUnavailableError(
                f"the {address.scheme}:// {kind} backend needs {missing!r}, which is not installed"
            )


def _load(kind: str, address: DeviceAddress, function: str | None = None) -> Any:
    """The factory of ``address``'s backend (or ``function``: ``name`` of its module, or
    ``module:name``), imported."""
    spec = _spec_of(kind, address)
    module_name, _, name = (function or spec.factory).rpartition(":")
    module_name = module_name or spec.module
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        needs = err.name or module_name
        raise BackendUnavailableError(
            f"the {address.scheme}:// {kind} backend needs {needs!r}, which is not installed"
        ) from None
    return getattr(module, name)


def _check(kind: str, address: str | DeviceAddress, context: DeviceContext) -> DeviceAddress:
    parsed = parse_address(address) if isinstance(address, str) else address
    _find(kind, parsed)  # an unknown scheme or a missing library, as opening would find
    check = _spec_of(kind, parsed).check
    if check is not None:
        _load(kind, parsed, check)(parsed, context)
    return parsed


def check_board(address: str | DeviceAddress, context: DeviceContext) -> DeviceAddress:
    """The parsed ``address`` of a vision board, checked as ``open_board`` would, opening nothing."""
    return _check("vision board", address, context)


def check_head(address: str | DeviceAddress, context: DeviceContext) -> DeviceAddress:
    """The parsed ``address`` of a pan-tilt head, checked as ``open_head`` would, opening nothing."""
    return _check("pan-tilt head", address, context)


def open_board(address: str | DeviceAddress, context: DeviceContext) -> VisionBoard:
    """Construct (not yet configure) the vision board at ``address``."""
    parsed = parse_address(address) if isinstance(address, str) else address
    return _load("vision board", parsed)(parsed, context)


def open_head(address: str | DeviceAddress, context: DeviceContext) -> PanTiltHead:
    """Construct (not yet configure) the pan-tilt head at ``address``."""
    parsed = parse_address(address) if isinstance(address, str) else address
    return _load("pan-tilt head", parsed)(parsed, context)
