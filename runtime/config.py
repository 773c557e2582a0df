"""The rig file: one TOML file parsed once into validated, frozen dataclasses.

``load_rig(path)`` reads a rig file; ``mock_rig()`` is the embedded mock rig
(every device ``sim://``), which ``gazeloop config --mock`` prints as a
commented rig file to start a real rig from.  Each field's ``doc`` is the
comment that file carries, with the range of every number.  Angles in the file
are radians, lengths metres.

One validation path.  Every settings object checks itself when constructed
(``drivers.fields``), and a ``RigConfig`` checks the rig as a whole: each device
address with its backend's own parser (``drivers.registry.check_board`` /
``check_head``: scheme, target, options), the devices that cannot run on the
virtual clock, and the CAN buses of the heads (node ids, options, drive limits,
the loop period, the bus load).  So a rig that loads (``gazeloop config``) is one
``gazeloop run`` can start, as far as the file can tell: whether the devices are
there is left to the run.  A rig built in code or by ``dataclasses.replace``
(``with_overrides``: the command line's ``--clock``, ``--scenario``,
``--self-window``) is checked the same way, and its errors name the rig file's
line too (``RigConfig.source``).

The ``[sim]`` table belongs to the simulated backends: its dataclass is the one their
``BackendSpec.sim_settings_class`` names, imported only for a rig with a simulated device (or
a ``[sim]`` table, checked as the built-in simulator's).  A rig with neither has no ``sim``.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, TypeVar

from drivers.cia402.settings import CanHeadConfig, CanSettings, Cia402AxisSettings
from drivers.errors import BackendUnavailableError, ConfigurationError
from drivers.fields import FieldError, Settings, doc
from drivers.geometry import CameraIntrinsics, HeadMount, Pose
from drivers.mock_geometry import MOCK_BASE_POSITIONS_M, MOCK_INTRINSICS
from drivers.registry import (
    BUILTIN_SIM_SETTINGS,
    BackendSpec,
    DeviceContext,
    backend_spec,
    check_board,
    check_head,
    parse_address,
)
from drivers.types import SELF_WINDOW_MODES, AxisLimits
from runtime.calibration.rig_geometry import resolve_path, tracking_geometry
from runtime.config_schema import Source, dump, load
from runtime.ros2.names import RosNameError, check_namespace, check_node_name
from runtime.text_file import parse_toml, read_text_file

_S = TypeVar("_S")


@dataclass(frozen=True)
class LoopSettings(Settings):
    rate_hz: float = field(
        default=1000.0,
        metadata=doc("base rate of the cycle, Hz (1000 = the reference paper's 1 ms)", 1.0, 20_000.0),
    )
    overrun: Literal["skip", "catch_up"] = field(
        default="skip", metadata=doc("late cycles: 'skip' missed slots, or 'catch_up' running them late")
    )
    clock: Literal["virtual", "realtime"] = field(
        default="realtime", metadata=doc("'realtime' for hardware; 'virtual' runs as fast as it can")
    )

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


@dataclass(frozen=True)
class RecordSettings(Settings):
    path: str = field(
        default="",
        metadata=doc(
            "record every run to this MCAP file (relative to the rig file's folder; '' = no recording,"
            " `gazeloop run --record FILE` sets it too)"
        ),
    )


@dataclass(frozen=True)
class LiveSettings(Settings):
    address: str = field(
        default="",
        metadata=doc(
            "serve a live Foxglove view of every run on HOST:PORT ('' = none; `gazeloop run --live`"
            " sets 127.0.0.1:8765); another host than 127.0.0.1 lets anyone on its network watch"
        ),
    )


@dataclass(frozen=True)
class PublishSettings(Settings):
    """Publishing a run's estimates on ROS 2 over Zenoh, in rmw_zenoh's wire format (docs/ros2.md).

    Safe by default: the session connects to a router on this machine and listens on
    localhost only, unless the endpoints here name other hosts; gazeloop subscribes to nothing.
    """

    middleware: Literal["", "zenoh"] = field(
        default="",
        metadata=doc(
            "publish every run over this middleware ('' = only with `gazeloop run --publish zenoh`)"
        ),
    )
    mode: Literal["peer", "client"] = field(
        default="peer",
        metadata=doc(
            "the Zenoh session's mode: 'peer' as a ROS node under rmw_zenoh (the router introduces"
            " its peers), 'client' (everything through the router)"
        ),
    )
    connect: tuple[str, ...] = field(
        default=("tcp/127.0.0.1:7447",),
        metadata=doc("Zenoh endpoints to connect to (rmw_zenoh's router, rmw_zenohd, listens on port 7447)"),
    )
    listen: tuple[str, ...] = field(
        default=("tcp/127.0.0.1:0",),
        metadata=doc("endpoints other peers connect to in 'peer' mode (port 0: any free one)"),
    )
    domain_id: int = field(default=0, metadata=doc("the ROS domain id (ROS_DOMAIN_ID)", 0, 232))
    namespace: str = field(default="/", metadata=doc("the ROS namespace of the node and its topics"))
    node: str = field(default="gazeloop", metadata=doc("the ROS node name"))
    zenoh_config: str = field(
        default="",
        metadata=doc(
            "a Zenoh JSON5 config file (TLS, access control; relative to the rig file's folder);"
            " the mode and endpoints above are set over it"
        ),
    )
    frames: bool = field(default=False, metadata=doc("also publish each view's feature frames"))
    rate_hz: float = field(
        default=100.0,
        metadata=doc(
            "the most messages a topic carries per second (the loop's rate: every cycle);"
            " diagnostics come once a second",
            1.0,
            20_000.0,
        ),
    )
    queue: int = field(
        default=1000,
        metadata=doc(
            "messages held for a slow network before the oldest are dropped (counted)", 10, 1_000_000
        ),
    )

    def check(self) -> None:
        try:
            check_namespace(self.namespace)
        except RosNameError as err:
            raise FieldError("namespace", str(err).partition(": ")[2], self.namespace) from None
        try:
            check_node_name(self.node)
        except RosNameError as err:
            raise FieldError("node", str(err).partition(": ")[2], self.node) from None
        for key in ("connect", "listen"):
            for i, endpoint in enumerate(getattr(self, key)):
                protocol, sep, address = endpoint.partition("/")
                if not (sep and protocol and address):
                    raise FieldError(
                        f"{key}[{i}]", "a Zenoh endpoint, PROTOCOL/ADDRESS (tcp/127.0.0.1:7447)", endpoint
                    )
        if not self.connect and not (self.mode == "peer" and self.listen):
            raise FieldError(
                "connect", "a session needs an endpoint to connect to or to listen on", self.connect
            )
        if self.zenoh_config and not Path(self.zenoh_config).is_file():
            raise FieldError("zenoh_config", "no such file", self.zenoh_config)


@dataclass(frozen=True)
class RealtimeSettings(Settings):
    """How a real-time run asks the OS for timeliness (see docs/realtime.md for the measurements).

    The defaults suit a shared machine or a VM: normal scheduling and a
    busy-wait through the whole period, so the CPU never idles between
    cycles (an idle vCPU wakes late and cold).  On a dedicated lab core, add
    ``priority`` (SCHED_FIFO) and ``cpu``; with both a FIFO priority and a
    whole-period busy-wait the kernel's RT throttling must be off
    (``kernel.sched_rt_runtime_us = -1``), or it stalls the loop for 50 ms
    every second: gazeloop warns when it would.
    """

    priority: int = field(
        default=0, metadata=doc("SCHED_FIFO priority for realtime runs, 0..99 (0 = off)", 0, 99)
    )
    cpu: int = field(
        default=-1, metadata=doc("pin the loop to this CPU; -1 = leave affinity alone", -1, 4095)
    )
    lock_memory: bool = field(default=True, metadata=doc("mlockall, so no page faults in the loop"))
    disable_gc: bool = field(default=True, metadata=doc("no garbage-collector pauses during the run"))
    spin_us: float = field(
        default=1000.0,
        metadata=doc("busy-wait this long before each deadline, us (>= the period: never sleep)", 0.0, 1e6),
    )
    gil_switch_us: float = field(
        default=100.0,
        metadata=doc(
            "a driver's I/O thread gets the GIL from the busy-waiting loop within this, us", 1.0, 1e5
        ),
    )
    cpu_dma_latency_us: int = field(
        default=-1,
        metadata=doc(
            "hold /dev/cpu_dma_latency at this, us, for the run: idle CPUs poll instead of"
            " sleeping (0 helps rigs with child processes and threads); -1 = leave it",
            -1,
            100_000,
        ),
    )


@dataclass(frozen=True)
class TrackingSettings(Settings):
    reacquire_after_frames: int = field(
        default=5,
        metadata=doc("frames without the target before the board searches the full frame", 1, 10_000),
    )
    max_ray_gap_m: float = field(
        default=0.01, metadata=doc("reject a 3D estimate whose two centroid rays miss by more, m", 1e-6, 1.0)
    )
    vision_timeout_s: float = field(
        default=0.05,
        metadata=doc("no fresh features for this long: the heads hold position, s", 1e-4, 10.0),
    )
    max_pair_skew_s: float = field(
        default=0.0006,
        metadata=doc(
            "pair the two views' frames exposed at most this far apart (boards not synchronised: ~T/2), s",
            1e-6,
            1.0,
        ),
    )
    self_window: str = field(
        default="2d",
        metadata=doc(
            "the boards' self-windowing: none (whole frame), 2d (conventional) or 3d (epipolar masks)"
        ),
    )
    mask_dilation_px: int = field(
        default=1, metadata=doc("3d: each epipolar line of a mask is moved this far outward, px", 0, 255)
    )
    perspective_correction: bool = field(
        default=True,
        metadata=doc("re-solve each 3D estimate with the centroids' predicted perspective offsets removed"),
    )
    covariance_every: int = field(
        default=100,
        metadata=doc(
            "propagate the moments' noise to the covariance of every Nth 3D estimate (0: never);"
            " each estimate carries the newest",
            0,
            1_000_000,
        ),
    )
    moment_noise_flip_prob: float = field(
        default=2e-4,
        metadata=doc(
            "probability that a board's thresholded pixel is wrong, per frame, for that covariance"
            " (the mock's: [sim.noise] pixel_flip_prob)",
            0.0,
            0.25,
        ),
    )
    moment_noise_window_px: int = field(
        default=3,
        metadata=doc(
            "the boards' self-window dilation, for that covariance (the mock's: [sim.board] dilation_px)",
            0,
            255,
        ),
    )
    shape_filter_s: float = field(
        default=0.25,
        metadata=doc(
            "time constant of the low-pass on the target's axis and semi-axes (0: none), s", 0.0, 60.0
        ),
    )
    min_vergence_ratio: float = field(
        default=0.5,
        metadata=doc(
            "no 3D solution while the optical axes converge less than this share of the angle between"
            " the two lines of sight to the target (heads that do not look at it: its axis is lost)",
            0.0,
            1.0,
        ),
    )
    min_ray_angle_rad: float = field(
        default=0.01,
        metadata=doc(
            "reject a 3D estimate whose two centroid rays are nearer parallel (depth ill-posed), rad",
            0.0,
            1.0,
        ),
    )
    min_semi_axis_m: float = field(
        default=0.002, metadata=doc("reject a 3D estimate with a semi-axis shorter than this, m", 1e-6, 10.0)
    )
    max_semi_axis_m: float = field(
        default=0.5, metadata=doc("reject a 3D estimate with a semi-axis longer than this, m", 1e-6, 100.0)
    )
    min_depth_m: float = field(
        default=0.2,
        metadata=doc(
            "reject a 3D estimate nearer to either camera than this (along its axis), m", 1e-3, 100.0
        ),
    )
    max_depth_m: float = field(
        default=5.0, metadata=doc("reject a 3D estimate further from either camera than this, m", 1e-3, 1e4)
    )
    max_target_speed_m_s: float = field(
        default=10.0,
        metadata=doc(
            "reject a 3D estimate further from the last accepted one than this speed reaches, m/s",
            1e-3,
            1e4,
        ),
    )
    jump_tolerance_m: float = field(
        default=0.01, metadata=doc("what that reach adds for the estimates' noise, m", 0.0, 10.0)
    )
    border_margin_px: float = field(
        default=1.0,
        metadata=doc(
            "reject a 3D estimate whose target comes this near an image border (truncated), px", 0.0, 64.0
        ),
    )

    def check(self) -> None:
        if self.self_window not in SELF_WINDOW_MODES:
            raise FieldError(
                "self_window", f"must be one of {', '.join(SELF_WINDOW_MODES)}", self.self_window
            )
        for low, high in (("min_semi_axis_m", "max_semi_axis_m"), ("min_depth_m", "max_depth_m")):
            if not getattr(self, low) < getattr(self, high):
                raise FieldError(high, f"must exceed {low} = {getattr(self, low)!r}", getattr(self, high))


@dataclass(frozen=True)
class ControlSettings(Settings):
    kp: float = field(
        default=60.0, metadata=doc("gaze PD proportional gain, 1/s (rad/s per rad of error)", 0.0, 10_000.0)
    )
    kd: float = field(
        default=0.0, metadata=doc("gaze PD derivative gain (rad/s per rad/s of error rate)", 0.0, 100.0)
    )
    feedforward: bool = field(
        default=False,
        metadata=doc("add the target's estimated angular velocity (head rate + error rate) to the command"),
    )
    derivative_tau_s: float = field(
        default=0.01,
        metadata=doc("low-pass time constant of the error rate (quantised centroids), s", 0.0, 10.0),
    )


# Largest sensor side accepted: the moments of a binary frame up to 4096 x 4096 stay
# exact in the emulator's float64 sums (w * h * max(w, h)^2 < 2^53).
MAX_SENSOR_PX = 4096


@dataclass(frozen=True)
class CameraSettings(Settings):
    # the defaults are the mock rig's cameras
    fx: float = field(default=MOCK_INTRINSICS.fx, metadata=doc("focal length along u, px", 1.0, 1e6))
    fy: float = field(default=MOCK_INTRINSICS.fy, metadata=doc("focal length along v, px", 1.0, 1e6))
    cx: float = field(
        default=MOCK_INTRINSICS.cx,
        metadata=doc("principal point u, px (pixel centres at integers)", -MAX_SENSOR_PX, 2 * MAX_SENSOR_PX),
    )
    cy: float = field(
        default=MOCK_INTRINSICS.cy, metadata=doc("principal point v, px", -MAX_SENSOR_PX, 2 * MAX_SENSOR_PX)
    )
    skew: float = field(default=MOCK_INTRINSICS.skew, metadata=doc("skew, px", -10_000.0, 10_000.0))
    width: int = field(default=MOCK_INTRINSICS.width, metadata=doc("sensor width, px", 1, MAX_SENSOR_PX))
    height: int = field(default=MOCK_INTRINSICS.height, metadata=doc("sensor height, px", 1, MAX_SENSOR_PX))
    calibration: str = field(
        default="",
        metadata=doc(
            "intrinsics file of `gazeloop calibrate intrinsics` (relative to this file); when set the"
            " tracker uses it, and the numbers above stay the devices' (the mock's truth)"
        ),
    )

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.fx, self.fy, self.cx, self.cy, self.skew, self.width, self.height)


@dataclass(frozen=True)
class MountSettings(Settings):
    base_position_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata=doc("head base origin in the rig frame, m", -100.0, 100.0)
    )
    base_rotation_rad: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0),
        metadata=doc("head base orientation (rx, ry, rz), R = Rz Ry Rx, rad", -10.0, 10.0),
    )
    camera_position_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata=doc("camera origin on the head (hand-eye offset), m", -100.0, 100.0)
    )
    camera_rotation_rad: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata=doc("camera orientation on the head (rx, ry, rz), rad", -10.0, 10.0)
    )
    hand_eye_calibration: str = field(
        default="",
        metadata=doc(
            "hand-eye file of `gazeloop calibrate hand-eye`; when set the tracker uses its camera pose"
        ),
    )

    def mount(self) -> HeadMount:
        return HeadMount(
            Pose.from_euler(self.base_position_m, self.base_rotation_rad),
            Pose.from_euler(self.camera_position_m, self.camera_rotation_rad),
        )


@dataclass(frozen=True)
class AxisSettings(Settings):
    min_rad: float = field(default=-0.5, metadata=doc("lowest position, rad", -10.0, 10.0))
    max_rad: float = field(default=0.5, metadata=doc("highest position, above min_rad, rad", -10.0, 10.0))
    max_velocity_rad_s: float = field(default=6.0, metadata=doc("speed limit, rad/s", 0.001, 1000.0))
    max_acceleration_rad_s2: float = field(
        default=300.0, metadata=doc("acceleration limit, rad/s^2", 0.001, 1e6)
    )
    drive: Cia402AxisSettings = field(
        default_factory=Cia402AxisSettings, metadata=doc("the axis' CiA 402 drive (can:// heads only)")
    )

    def check(self) -> None:
        if not self.min_rad < self.max_rad:
            raise FieldError("max_rad", f"must be above min_rad = {self.min_rad:g}", self.max_rad)

    def limits(self) -> AxisLimits:
        return AxisLimits(self.min_rad, self.max_rad, self.max_velocity_rad_s, self.max_acceleration_rad_s2)


@dataclass(frozen=True)
class ViewSettings(Settings):
    """One camera on one pan-tilt head."""

    name: str = field(metadata=doc("name of this view, used in logs and addresses"))
    board: str = field(metadata=doc("vision board address: sim://board/NAME, serial://..., usb://VID:PID"))
    head: str = field(metadata=doc("pan-tilt head address: sim://head/NAME, can://..."))
    camera: CameraSettings = field(default_factory=CameraSettings, metadata=doc("camera intrinsics"))
    mount: MountSettings = field(default_factory=MountSettings, metadata=doc("where head and camera sit"))
    pan: AxisSettings = field(default_factory=AxisSettings, metadata=doc("pan axis limits"))
    tilt: AxisSettings = field(default_factory=AxisSettings, metadata=doc("tilt axis limits"))

    def check(self) -> None:
        if not self.name:
            raise FieldError("name", "must not be empty", self.name)

    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        return self.pan.limits(), self.tilt.limits()


def _sim_table_class(built: Mapping[str, Any]) -> type:
    """The dataclass of a rig file's ``[sim]`` table (``built``: the rig's fields before it):
    the one its devices' backends read, else the built-in simulator's, checked all the same."""
    return _sim_settings_class(built["view"]) or _imported_class(BUILTIN_SIM_SETTINGS)


@dataclass(frozen=True)
class RigConfig(Settings):
    """A whole rig: the loop, tracking and control settings, two views, and, when a device reads
    it, the simulator's ``[sim]`` table (``sim``: None when none does and the file has none).

    ``source`` is the rig file it was read from (None for a rig built in code): errors found
    when a copy is made (``with_overrides``) name that file's lines.
    """

    view: tuple[ViewSettings, ...] = field(
        metadata=doc("the two views, first = camera 1 of the 3D math", entries=(2, 2))
    )
    loop: LoopSettings = field(default_factory=LoopSettings, metadata=doc("the cyclic loop"))
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings, metadata=doc("real-time runs"))
    tracking: TrackingSettings = field(default_factory=TrackingSettings, metadata=doc("the pipeline"))
    control: ControlSettings = field(default_factory=ControlSettings, metadata=doc("gaze control"))
    can: CanSettings = field(
        default_factory=CanSettings, metadata=doc("the CANopen bus of can:// heads: watchdogs, bus load")
    )
    sim: Any = field(
        default=None,
        metadata={**doc("the simulated world behind sim:// devices"), "table_class": _sim_table_class},
    )
    record: RecordSettings = field(
        default_factory=RecordSettings, metadata=doc("recording runs (docs/recording.md)")
    )
    live: LiveSettings = field(default_factory=LiveSettings, metadata=doc("the live view (docs/live.md)"))
    publish: PublishSettings = field(
        default_factory=PublishSettings, metadata=doc("ROS 2 over Zenoh (docs/ros2.md)")
    )
    stereo_calibration: str = field(
        default="",
        metadata=doc(
            "stereo file of `gazeloop calibrate stereo`; when set the tracker places head 2's base"
            " so that camera 2 sits where it says, relative to camera 1"
        ),
    )
    source: Source | None = field(default=None, compare=False, repr=False, metadata={"file": False})

    def __post_init__(self) -> None:
        # A rig whose devices read [sim] and whose file has none gets the table's defaults.
        if self.sim is None:
            table = _sim_settings_class(self.view)
            if table is not None:
                object.__setattr__(self, "sim", table())
        super().__post_init__()

    def check(self) -> None:
        if self.view[0].name == self.view[1].name:
            raise FieldError("view[1].name", "both views share the name", self.view[1].name)
        table = _sim_settings_class(self.view)
        if table is not None and not isinstance(self.sim, table):
            raise FieldError("sim", f"must be a {table.__name__}: the table the rig's simulated devices read")
        _check_devices(self)
        _check_can_heads(self)

    def uses_sim(self) -> bool:
        """Whether any device is simulated (its backend says so: then ``[sim]`` is in force)."""
        return any(
            spec is not None and spec.simulated
            for v in self.view
            for spec in (_spec("vision board", v.board), _spec("pan-tilt head", v.head))
        )

    def can_head(self, view: ViewSettings) -> CanHeadConfig:
        """The settings a CAN head of ``view`` gets: the bus's and its two drives'."""
        return CanHeadConfig(self.can, view.pan.drive, view.tilt.drive)

    def device_context(self, view: ViewSettings, seed: int, shared: dict[str, Any]) -> DeviceContext:
        """What the backends of ``view`` get from the rig file (``shared``: one dict per run)."""
        return DeviceContext(
            name=view.name,
            intrinsics=view.camera.intrinsics(),
            mount=view.mount.mount(),
            limits=view.limits(),
            period=self.loop.period_ns * 1e-9,
            seed=seed,
            settings=self._settings_for(_spec("vision board", view.board)),
            shared=shared,
            self_window=self.tracking.self_window,
        )

    def head_context(self, view: ViewSettings, context: DeviceContext) -> DeviceContext:
        """``context`` (the view's board's) for ``view``'s head, with the settings its backend
        declares: a CAN head's bus and drives (``CanHeadConfig``), the ``[sim]`` table, or none;
        a simulated CAN head also finds ``[sim]`` in ``shared["sim.settings"]``."""
        spec = _spec("pan-tilt head", view.head)
        if spec is not None and spec.simulated:
            context.shared.setdefault("sim.settings", self.sim)
        settings = (
            self.can_head(view) if spec is not None and spec.settings == "can" else self._settings_for(spec)
        )
        return replace(context, settings=settings)

    def _settings_for(self, spec: BackendSpec | None) -> Any:
        """What a backend's context carries as settings for a spec that asks for none or ``[sim]``."""
        return self.sim if spec is not None and spec.settings == "sim" else {}


def _spec(kind: str, address: str) -> BackendSpec | None:
    """The spec of ``address``'s backend, or None when there is none (the address's check says why)."""
    try:
        return backend_spec(kind, address_scheme(address))
    except BackendUnavailableError:
        return None


def _sim_settings_class(views: Sequence[ViewSettings]) -> type | None:
    """The dataclass of ``[sim]`` that the backends of ``views`` read (``BackendSpec.simulated``
    or ``settings="sim"``), imported; None when none reads it.  ``FieldError`` when they differ."""
    names = {
        spec.sim_settings_class
        for v in views
        for spec in (_spec("vision board", v.board), _spec("pan-tilt head", v.head))
        if spec is not None and (spec.simulated or spec.settings == "sim")
    }
    if len(names) > 1:
        raise FieldError(
            "sim", f"the rig's simulated backends read it as different classes: {', '.join(sorted(names))}"
        )
    return _imported_class(names.pop()) if names else None


def _imported_class(name: str) -> type:
    """The class ``module:Class``, imported; ``BackendUnavailableError`` if it cannot be."""
    module, _, attribute = name.partition(":")
    try:
        return getattr(importlib.import_module(module), attribute)
    except (ImportError, AttributeError) as err:
        raise BackendUnavailableError(f"the [sim] table's class {name!r} cannot be loaded: {err}") from None


def _is_can_head(view: ViewSettings) -> bool:
    spec = _spec("pan-tilt head", view.head)
    return spec is not None and spec.settings == "can"


def address_scheme(address: str) -> str:
    """The scheme of a device address, lower case: ``"sim+can"`` for ``sim+can://head/left``."""
    return address.partition("://")[0].lower()


# ---- the rig's devices ----------------------------------------------------------------------------


def _rule(err: Exception, address: str) -> str:
    """``err``'s message without the address it starts with (the key path shows it already)."""
    message = str(err)
    for prefix in (f"{address!r}: ", f"{address}: "):
        if message.startswith(prefix):
            return message[len(prefix) :]
    return message


def _check_devices(rig: RigConfig) -> None:
    """Each view's board and head address, as its backend would check it on opening, and the
    clock: a device that keeps time of its own cannot run on the virtual clock."""
    shared: dict[str, Any] = {}
    for i, view in enumerate(rig.view):
        context = rig.device_context(view, 0, shared)
        devices = (
            (f"view[{i}].board", view.board, "vision board", check_board, context),
            (f"view[{i}].head", view.head, "pan-tilt head", check_head, rig.head_context(view, context)),
        )
        for key, address, kind, check, device_context in devices:
            try:
                check(address, device_context)
            except (ConfigurationError, BackendUnavailableError) as err:
                raise FieldError(key, _rule(err, address), address) from None
            spec = _spec(kind, address)
            if spec is not None and spec.realtime_only and rig.loop.clock == "virtual":
                raise FieldError(key, f"{spec.realtime_only}: run this rig with --clock realtime", address)


def _check_can_heads(rig: RigConfig) -> None:
    """The CAN heads (their backends take ``can`` settings): each drive's limits against its axis',
    the loop period as the drives' interpolation period, and per bus distinct node ids, one set of
    options and a worst-case load within ``can.max_bus_load``."""
    heads = [(i, view) for i, view in enumerate(rig.view) if _is_can_head(view)]
    if not heads:
        return
    # Imported here: python-can is loaded only for rigs with CAN heads.
    from drivers.cia402.busload import bus_load, check_bus_load
    from drivers.cia402.dictionary import interpolation_period

    period = rig.loop.period_ns * 1e-9
    try:
        interpolation_period(period)
    except ConfigurationError as err:
        raise FieldError("loop.rate_hz", f"{err} (the CAN heads need one)", rig.loop.rate_hz) from None
    buses: dict[str, _Bus] = {}
    for i, view in heads:
        _check_drive_limits(i, view)
        named = _Bus.of(i, view)
        bus = buses.setdefault(named.key, named)
        bus.add_head(i, view, named.options)
        load = bus_load(
            bus.bitrate,
            period,
            [rig.can.heartbeat_producer_ms] * len(bus.drives),
            velocity_pdo=rig.can.velocity_pdo,
        )
        try:
            check_bus_load(load, rig.can.max_bus_load, rig.can.allow_overload)
        except ConfigurationError as err:
            raise FieldError(f"view[{i}].head", str(err), view.head) from None


def _check_drive_limits(i: int, view: ViewSettings) -> None:
    """A drive's own limits must not be tighter than its axis' (``drivers.cia402.settings``)."""
    for name in ("pan", "tilt"):
        axis = getattr(view, name)
        for key in ("max_velocity_rad_s", "max_acceleration_rad_s2"):
            limit, drive_limit = getattr(axis, key), getattr(axis.drive, key)
            if drive_limit < limit:
                raise FieldError(
                    f"view[{i}].{name}.drive.{key}",
                    f"below view[{i}].{name}.{key} = {limit:g}: the drive would lag setpoints"
                    " the runtime considers feasible",
                    drive_limit,
                )


@dataclass
class _Bus:
    """One CAN bus of a rig: its heads' address options and its drives (node id -> key path)."""

    key: str
    bitrate: int
    options: dict[str, Any]
    head: str  # the key path of the first head on it
    drives: dict[int, str] = field(default_factory=dict)

    @classmethod
    def of(cls, i: int, view: ViewSettings) -> _Bus:
        """The bus of view ``i``'s head: its address's, or a sim+can head's own virtual bus."""
        from drivers.cia402.address import DEFAULT_BITRATE, parse_can_address

        parsed = parse_address(view.head)
        if parsed.scheme != "can":
            return cls(f"{parsed.scheme}/{view.name}", DEFAULT_BITRATE, {}, f"view[{i}].head")
        can = parse_can_address(parsed)
        return cls(can.key, can.bitrate, can.bus_kwargs(), f"view[{i}].head")

    def add_head(self, i: int, view: ViewSettings, options: dict[str, Any]) -> None:
        """Put view ``i``'s drives on this bus (``options``: those its head's address gives the bus)."""
        if options != self.options:
            raise FieldError(
                f"view[{i}].head", f"names the bus of {self.head} ({self.key}) with other options", view.head
            )
        for name in ("pan", "tilt"):
            node_id, key = getattr(view, name).drive.node_id, f"view[{i}].{name}.drive.node_id"
            if node_id in self.drives:
                raise FieldError(key, f"{self.drives[node_id]} has it too, on the bus {self.key}", node_id)
            self.drives[node_id] = key


# ---- reading, writing, overriding -----------------------------------------------------------------


def load_rig(path: str | Path) -> RigConfig:
    """Read and validate a rig file; every problem is a one-line ``ConfigurationError``."""
    path = Path(path)
    return parse_rig(read_text_file(path, "rig"), str(path), base_dir=path.parent)


def parse_rig(
    text: str,
    source_name: str = "<rig>",
    base_dir: Path | None = None,
    files: Mapping[str, str] | None = None,
) -> RigConfig:
    """Validate rig-file ``text``; ``source_name`` names it in errors.  Calibration files are
    found relative to ``base_dir`` (the rig file's folder), read and checked here.  ``files``
    maps key paths (``view[0].camera.calibration``) to files that replace what the text names
    (a replay's copies of a recording's calibration files)."""
    table = parse_toml(text, source_name)
    for key, file in (files or {}).items():
        _set_key(table, key, file)
    source = Source(source_name, text)
    rig = load(RigConfig, _with_calibration_paths(table, base_dir), source=source, given={"source": source})
    try:
        tracking_geometry(rig)
    except ConfigurationError as err:
        raise ConfigurationError(f"{source_name}: {err}") from None
    return rig


def _set_key(table: dict[str, Any], key: str, value: str) -> None:
    """``table``'s entry at key path ``key`` (``a.b[1].c``) set to ``value``, where it exists."""
    node: Any = table
    *parents, last = re.split(r"\.|(?=\[)", key)
    for part in parents:
        node = node[int(part[1:-1])] if part.startswith("[") else node.get(part, {})
    if isinstance(node, dict):
        node[last] = value


def _with_calibration_paths(table: dict[str, Any], base_dir: Path | None) -> dict[str, Any]:
    """``table`` with every file's path (calibrations, the recording; where it is a string) made
    relative to ``base_dir``."""

    def resolved(parent: Any, key: str) -> None:
        if isinstance(parent, dict) and isinstance(parent.get(key), str):
            parent[key] = resolve_path(parent[key], base_dir)

    resolved(table, "stereo_calibration")
    resolved(table.get("record"), "path")
    resolved(table.get("publish"), "zenoh_config")
    for view in table.get("view", []) if isinstance(table.get("view"), list) else []:
        if isinstance(view, dict):
            resolved(view.get("camera"), "calibration")
            resolved(view.get("mount"), "hand_eye_calibration")
    return table


def mock_rig() -> RigConfig:
    """The embedded mock rig: the reference paper's geometry, two converging heads 10 cm apart.

    Both heads stand 5 cm either side of the rig origin looking along +z (``drivers.mock_geometry``,
    which the simulated firmware renders too); the target starts 0.8 m ahead.  The virtual clock is
    its default.
    """
    views = tuple(
        ViewSettings(
            name=name,
            board=f"sim://board/{name}",
            head=f"sim://head/{name}",
            mount=MountSettings(base_position_m=MOCK_BASE_POSITIONS_M[name]),
            # node ids for when the heads are CAN drives on one bus (sim+can:// or can://)
            pan=AxisSettings(drive=Cia402AxisSettings(node_id=pan_node)),
            tilt=AxisSettings(drive=Cia402AxisSettings(node_id=pan_node + 1)),
        )
        for name, pan_node in (("left", 1), ("right", 3))
    )
    return RigConfig(view=views, loop=LoopSettings(clock="virtual"))


def dump_rig(rig: RigConfig) -> str:
    """The rig as a commented TOML file that ``parse_rig`` reads back to an equal rig."""
    header = (
        "# gazeloop rig file (TOML).  Angles in radians (the [sim] fields named *_deg excepted),\n"
        "# lengths in metres; each number's comment ends with the range it must lie in.\n"
        "# Generated by `gazeloop config --mock`; edit the device addresses for a real rig.\n\n"
    )
    return header + dump(rig)


def _replaced(obj: _S, path: str, **changes: Any) -> _S:
    """``dataclasses.replace(obj, **changes)``, its errors' keys prefixed with ``path``, ``obj``'s."""
    try:
        return replace(obj, **changes)  # type: ignore[type-var]
    except FieldError as err:
        raise err.under(path) from None


def with_overrides(
    rig: RigConfig,
    *,
    scenario: str | None = None,
    clock: str | None = None,
    self_window: str | None = None,
) -> RigConfig:
    """A copy of ``rig`` with the command line's overrides applied, checked as if the rig file
    said so: an error is the one line that file would give (naming its line, ``rig.source``)."""
    try:
        tracking = rig.tracking
        if self_window is not None:
            tracking = _replaced(tracking, "tracking", self_window=self_window)
        sim = rig.sim
        if scenario is not None:
            if sim is None:
                raise FieldError(
                    "sim.scenario", "the rig has no simulated device to move a target for", scenario
                )
            sim = _replaced(sim, "sim", scenario=scenario)
        loop = rig.loop if clock is None else _replaced(rig.loop, "loop", clock=clock)
        return replace(rig, tracking=tracking, sim=sim, loop=loop)
    except FieldError as err:
        raise (err if rig.source is None else rig.source.error(err)) from None
