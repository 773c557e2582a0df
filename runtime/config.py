"""The rig file: one TOML file parsed once into validated, frozen dataclasses.

``load_rig(path)`` reads a rig file; ``mock_rig()`` is the embedded mock rig
(every device ``sim://``), which ``gazeloop config --mock`` prints as a
commented rig file to start a real rig from.  Each field's ``doc`` is the
comment that file carries.  Angles in the file are radians, lengths metres.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from drivers.cia402.settings import CanHeadConfig, CanSettings, Cia402AxisSettings
from drivers.errors import ConfigurationError
from drivers.geometry import CameraIntrinsics, HeadMount, Pose
from drivers.types import SELF_WINDOW_MODES, AxisLimits
from runtime.calibration.rig_geometry import resolve_path, tracking_geometry
from runtime.config_schema import doc, dump, load
from runtime.text_file import read_text_file
from sim_backends.settings import SimSettings


@dataclass(frozen=True)
class LoopSettings:
    rate_hz: float = field(
        default=1000.0, metadata=doc("base rate of the cycle, Hz (1000 = the seed's 1 ms)")
    )
    overrun: Literal["skip", "catch_up"] = field(
        default="skip", metadata=doc("late cycles: 'skip' missed slots, or 'catch_up' running them late")
    )
    clock: Literal["virtual", "realtime"] = field(
        default="realtime", metadata=doc("'realtime' for hardware; 'virtual' runs as fast as it can")
    )

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 20_000.0:
            raise ConfigurationError(f"loop.rate_hz = {self.rate_hz}: must lie in 1 .. 20000")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


@dataclass(frozen=True)
class RealtimeSettings:
    """How a real-time run asks the OS for timeliness (see docs/realtime.md for the measurements).

    The defaults suit a shared machine or a VM: normal scheduling and a
    busy-wait through the whole period, so the CPU never idles between
    cycles (an idle vCPU wakes late and cold).  On a dedicated lab core, add
    ``priority`` (SCHED_FIFO) and ``cpu``; with both a FIFO priority and a
    whole-period busy-wait the kernel's RT throttling must be off
    (``kernel.sched_rt_runtime_us = -1``), or it stalls the loop for 50 ms
    every second: gazeloop warns when it would.
    """

    priority: int = field(default=0, metadata=doc("SCHED_FIFO priority 1..99 for realtime runs; 0 = off"))
    cpu: int = field(default=-1, metadata=doc("pin the loop to this CPU; -1 = leave affinity alone"))
    lock_memory: bool = field(default=True, metadata=doc("mlockall, so no page faults in the loop"))
    disable_gc: bool = field(default=True, metadata=doc("no garbage-collector pauses during the run"))
    spin_us: float = field(
        default=1000.0,
        metadata=doc("busy-wait this long before each deadline, us (>= the period: never sleep)"),
    )
    gil_switch_us: float = field(
        default=100.0,
        metadata=doc("a driver's I/O thread gets the GIL from the busy-waiting loop within this, us"),
    )
    cpu_dma_latency_us: int = field(
        default=-1,
        metadata=doc(
            "hold /dev/cpu_dma_latency at this, us, for the run: idle CPUs poll instead of"
            " sleeping (0 helps rigs with child processes and threads); -1 = leave it"
        ),
    )

    def __post_init__(self) -> None:
        if not 0 <= self.priority <= 99:
            raise ConfigurationError(f"realtime.priority = {self.priority}: must lie in 0 .. 99")
        if self.spin_us < 0:
            raise ConfigurationError(f"realtime.spin_us = {self.spin_us}: must be >= 0")
        if not self.gil_switch_us > 0:
            raise ConfigurationError(f"realtime.gil_switch_us = {self.gil_switch_us}: must be > 0")
        if self.cpu_dma_latency_us < -1:
            raise ConfigurationError(
                f"realtime.cpu_dma_latency_us = {self.cpu_dma_latency_us}: must be >= 0, or -1 (leave it)"
            )


@dataclass(frozen=True)
class TrackingSettings:
    reacquire_after_frames: int = field(
        default=5, metadata=doc("frames without the target before the board searches the full frame")
    )
    max_ray_gap_m: float = field(
        default=0.01, metadata=doc("reject a 3D estimate whose two centroid rays miss by more, m")
    )
    vision_timeout_s: float = field(
        default=0.05, metadata=doc("no fresh features for this long: the heads hold position, s")
    )
    max_pair_skew_s: float = field(
        default=0.0006,
        metadata=doc(
            "pair the two views' frames exposed at most this far apart (boards not synchronised: ~T/2), s"
        ),
    )
    self_window: str = field(
        default="2d",
        metadata=doc(
            "the boards' self-windowing: none (whole frame), 2d (conventional) or 3d (epipolar masks)"
        ),
    )
    mask_dilation_px: int = field(
        default=1, metadata=doc("3d: each epipolar line of a mask is moved this far outward, px")
    )
    perspective_correction: bool = field(
        default=True,
        metadata=doc("re-solve each 3D estimate with the centroids' predicted perspective offsets removed"),
    )
    covariance_every: int = field(
        default=100,
        metadata=doc(
            "propagate the moments' noise to the covariance of every Nth 3D estimate (0: never);"
            " each estimate carries the newest"
        ),
    )
    moment_noise_flip_prob: float = field(
        default=2e-4,
        metadata=doc(
            "probability that a board's thresholded pixel is wrong, per frame, for that covariance"
            " (the mock's: [sim.noise] pixel_flip_prob)"
        ),
    )
    moment_noise_window_px: int = field(
        default=3,
        metadata=doc(
            "the boards' self-window dilation, for that covariance (the mock's: [sim.board] dilation_px)"
        ),
    )
    shape_filter_s: float = field(
        default=0.25,
        metadata=doc("time constant of the low-pass on the target's axis and semi-axes (0: none), s"),
    )
    min_vergence_ratio: float = field(
        default=0.5,
        metadata=doc(
            "no 3D solution while the optical axes converge less than this share of the angle between"
            " the two lines of sight to the target (heads that do not look at it: its axis is lost)"
        ),
    )
    min_ray_angle_rad: float = field(
        default=0.01,
        metadata=doc(
            "reject a 3D estimate whose two centroid rays are nearer parallel (depth ill-posed), rad"
        ),
    )
    min_semi_axis_m: float = field(
        default=0.002, metadata=doc("reject a 3D estimate with a semi-axis shorter than this, m")
    )
    max_semi_axis_m: float = field(
        default=0.5, metadata=doc("reject a 3D estimate with a semi-axis longer than this, m")
    )
    min_depth_m: float = field(
        default=0.2,
        metadata=doc("reject a 3D estimate nearer to either camera than this (along its axis), m"),
    )
    max_depth_m: float = field(
        default=5.0, metadata=doc("reject a 3D estimate further from either camera than this, m")
    )
    max_target_speed_m_s: float = field(
        default=10.0,
        metadata=doc("reject a 3D estimate further from the last accepted one than this speed reaches, m/s"),
    )
    jump_tolerance_m: float = field(
        default=0.01, metadata=doc("what that reach adds for the estimates' noise, m")
    )
    border_margin_px: float = field(
        default=1.0,
        metadata=doc("reject a 3D estimate whose target comes this near an image border (truncated), px"),
    )

    def __post_init__(self) -> None:
        if self.reacquire_after_frames < 1:
            raise ConfigurationError("tracking.reacquire_after_frames must be >= 1")
        if self.self_window not in SELF_WINDOW_MODES:
            raise ConfigurationError(
                f"tracking.self_window: {self.self_window!r} is not one of {', '.join(SELF_WINDOW_MODES)}"
            )
        if not 0 <= self.mask_dilation_px <= 255:
            raise ConfigurationError("tracking.mask_dilation_px must be in 0..255")
        if not self.shape_filter_s >= 0:
            raise ConfigurationError("tracking.shape_filter_s must be >= 0")
        if self.covariance_every < 0 or self.moment_noise_window_px < 0:
            raise ConfigurationError(
                "tracking.covariance_every and tracking.moment_noise_window_px must be >= 0"
            )
        if not 0 <= self.moment_noise_flip_prob < 0.5:
            raise ConfigurationError("tracking.moment_noise_flip_prob must be in [0, 0.5)")
        if self.max_ray_gap_m <= 0 or self.vision_timeout_s <= 0 or self.max_pair_skew_s <= 0:
            raise ConfigurationError(
                "tracking.max_ray_gap_m, tracking.vision_timeout_s and tracking.max_pair_skew_s must be > 0"
            )
        if not 0 <= self.min_vergence_ratio <= 1:
            raise ConfigurationError("tracking.min_vergence_ratio must be in [0, 1]")
        if not 0 <= self.min_ray_angle_rad <= 1:
            raise ConfigurationError("tracking.min_ray_angle_rad must be in [0, 1] rad")
        # an infinite upper bound (TOML inf) turns its check off
        if not 0 < self.min_semi_axis_m < self.max_semi_axis_m:
            raise ConfigurationError("tracking: need 0 < min_semi_axis_m < max_semi_axis_m")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ConfigurationError("tracking: need 0 < min_depth_m < max_depth_m")
        if not (self.max_target_speed_m_s > 0 and self.jump_tolerance_m >= 0):
            raise ConfigurationError("tracking.max_target_speed_m_s must be > 0 and jump_tolerance_m >= 0")
        if not 0 <= self.border_margin_px <= 64:
            raise ConfigurationError("tracking.border_margin_px must be in [0, 64]")


@dataclass(frozen=True)
class ControlSettings:
    kp: float = field(default=60.0, metadata=doc("gaze PD proportional gain, 1/s (rad/s per rad of error)"))
    kd: float = field(default=0.0, metadata=doc("gaze PD derivative gain (rad/s per rad/s of error rate)"))
    feedforward: bool = field(
        default=False,
        metadata=doc("add the target's estimated angular velocity (head rate + error rate) to the command"),
    )
    derivative_tau_s: float = field(
        default=0.01, metadata=doc("low-pass time constant of the error rate (quantised centroids), s")
    )

    def __post_init__(self) -> None:
        if self.kp < 0 or self.kd < 0 or self.derivative_tau_s < 0:
            raise ConfigurationError("control.kp, control.kd and control.derivative_tau_s must be >= 0")


# Largest sensor side accepted: the moments of a binary frame up to 4096 x 4096 stay
# exact in the emulator's float64 sums (w * h * max(w, h)^2 < 2^53).
MAX_SENSOR_PX = 4096


@dataclass(frozen=True)
class CameraSettings:
    fx: float = field(default=200.0, metadata=doc("focal length along u, px"))
    fy: float = field(default=200.0, metadata=doc("focal length along v, px"))
    cx: float = field(default=63.5, metadata=doc("principal point u, px (pixel centres at integers)"))
    cy: float = field(default=63.5, metadata=doc("principal point v, px"))
    skew: float = field(default=0.0, metadata=doc("skew, px"))
    width: int = field(default=128, metadata=doc("sensor width, px"))
    height: int = field(default=128, metadata=doc("sensor height, px"))
    calibration: str = field(
        default="",
        metadata=doc(
            "intrinsics file of `gazeloop calibrate intrinsics` (relative to this file); when set the"
            " tracker uses it, and the numbers above stay the devices' (the mock's truth)"
        ),
    )

    def __post_init__(self) -> None:
        if self.fx <= 0 or self.fy <= 0:
            raise ConfigurationError("camera fx and fy must be > 0")
        if not (0 < self.width <= MAX_SENSOR_PX and 0 < self.height <= MAX_SENSOR_PX):
            raise ConfigurationError(
                f"camera width and height must lie in 1 .. {MAX_SENSOR_PX} px,"
                f" got {self.width} x {self.height}"
            )

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.fx, self.fy, self.cx, self.cy, self.skew, self.width, self.height)


@dataclass(frozen=True)
class MountSettings:
    base_position_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata=doc("head base origin in the rig frame, m")
    )
    base_rotation_rad: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata=doc("head base orientation (rx, ry, rz), R = Rz Ry Rx, rad")
    )
    camera_position_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata=doc("camera origin on the head (hand-eye offset), m")
    )
    camera_rotation_rad: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata=doc("camera orientation on the head (rx, ry, rz), rad")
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
class AxisSettings:
    min_rad: float = field(default=-0.5, metadata=doc("lowest position, rad"))
    max_rad: float = field(default=0.5, metadata=doc("highest position, rad"))
    max_velocity_rad_s: float = field(default=6.0, metadata=doc("speed limit, rad/s"))
    max_acceleration_rad_s2: float = field(default=300.0, metadata=doc("acceleration limit, rad/s^2"))
    drive: Cia402AxisSettings = field(
        default_factory=Cia402AxisSettings, metadata=doc("the axis' CiA 402 drive (can:// heads only)")
    )

    def __post_init__(self) -> None:
        if not self.min_rad < self.max_rad:
            raise ConfigurationError(f"axis min_rad {self.min_rad} must be below max_rad {self.max_rad}")
        if self.max_velocity_rad_s <= 0 or self.max_acceleration_rad_s2 <= 0:
            raise ConfigurationError("axis max_velocity_rad_s and max_acceleration_rad_s2 must be > 0")

    def limits(self) -> AxisLimits:
        return AxisLimits(self.min_rad, self.max_rad, self.max_velocity_rad_s, self.max_acceleration_rad_s2)


@dataclass(frozen=True)
class ViewSettings:
    """One camera on one pan-tilt head."""

    name: str = field(metadata=doc("name of this view, used in logs and addresses"))
    board: str = field(metadata=doc("vision board address: sim://board/NAME, serial://..., usb://VID:PID"))
    head: str = field(metadata=doc("pan-tilt head address: sim://head/NAME, can://..."))
    camera: CameraSettings = field(default_factory=CameraSettings, metadata=doc("camera intrinsics"))
    mount: MountSettings = field(default_factory=MountSettings, metadata=doc("where head and camera sit"))
    pan: AxisSettings = field(default_factory=AxisSettings, metadata=doc("pan axis limits"))
    tilt: AxisSettings = field(default_factory=AxisSettings, metadata=doc("tilt axis limits"))

    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        return self.pan.limits(), self.tilt.limits()


@dataclass(frozen=True)
class RigConfig:
    """A whole rig: the loop, tracking and control settings, two views, and the simulator."""

    view: tuple[ViewSettings, ...] = field(metadata=doc("the two views, first = camera 1 of the 3D math"))
    loop: LoopSettings = field(default_factory=LoopSettings, metadata=doc("the cyclic loop"))
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings, metadata=doc("real-time runs"))
    tracking: TrackingSettings = field(default_factory=TrackingSettings, metadata=doc("the pipeline"))
    control: ControlSettings = field(default_factory=ControlSettings, metadata=doc("gaze control"))
    can: CanSettings = field(
        default_factory=CanSettings, metadata=doc("the CANopen bus of can:// heads: watchdogs, bus load")
    )
    sim: SimSettings = field(
        default_factory=SimSettings, metadata=doc("the simulated world behind sim:// devices")
    )
    stereo_calibration: str = field(
        default="",
        metadata=doc(
            "stereo file of `gazeloop calibrate stereo`; when set the tracker places head 2's base"
            " so that camera 2 sits where it says, relative to camera 1"
        ),
    )

    def __post_init__(self) -> None:
        if len(self.view) != 2:
            raise ConfigurationError(f"a rig has exactly two [[view]] tables, this one has {len(self.view)}")
        if self.view[0].name == self.view[1].name:
            raise ConfigurationError(f"the two views share the name {self.view[0].name!r}")

    def uses_sim(self) -> bool:
        """Whether any device is simulated, ``sim://`` or ``sim+...://`` (then ``[sim]`` is validated
        and passed to them)."""
        return any(address_scheme(a).partition("+")[0] == "sim" for v in self.view for a in (v.board, v.head))

    def can_head(self, view: ViewSettings) -> CanHeadConfig:
        """The settings a CAN head of ``view`` gets: the bus's and its two drives'."""
        return CanHeadConfig(self.can, view.pan.drive, view.tilt.drive)


def address_scheme(address: str) -> str:
    """The scheme of a device address, lower case: ``"sim+can"`` for ``sim+can://head/left``."""
    return address.partition("://")[0].lower()


def load_rig(path: str | Path) -> RigConfig:
    """Read and validate a rig file; every problem is a one-line ``ConfigurationError``."""
    path = Path(path)
    return parse_rig(read_text_file(path, "rig"), str(path), base_dir=path.parent)


def parse_rig(text: str, source_name: str = "<rig>", base_dir: Path | None = None) -> RigConfig:
    """Validate rig-file ``text``; ``source_name`` names it in errors.  Calibration files are
    found relative to ``base_dir`` (the rig file's folder), read and checked here."""
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigurationError(f"{source_name}: not valid TOML: {err}") from None
    rig = load(RigConfig, table, source_name=source_name, text=text)
    if rig.uses_sim():
        try:
            rig.sim.validate()
        except ConfigurationError as err:
            raise ConfigurationError(f"{source_name}: sim: {err}") from None
    rig = _with_calibration_paths(rig, base_dir)
    try:
        tracking_geometry(rig)
    except ConfigurationError as err:
        raise ConfigurationError(f"{source_name}: {err}") from None
    return rig


def _with_calibration_paths(rig: RigConfig, base_dir: Path | None) -> RigConfig:
    """``rig`` with every calibration file's path made relative to ``base_dir``."""
    views = tuple(
        replace(
            v,
            camera=replace(v.camera, calibration=resolve_path(v.camera.calibration, base_dir)),
            mount=replace(v.mount, hand_eye_calibration=resolve_path(v.mount.hand_eye_calibration, base_dir)),
        )
        for v in rig.view
    )
    return replace(rig, view=views, stereo_calibration=resolve_path(rig.stereo_calibration, base_dir))


def mock_rig() -> RigConfig:
    """The embedded mock rig: the seed's geometry, two converging heads 10 cm apart.

    Both heads stand 5 cm either side of the rig origin looking along +z;
    the target starts 0.8 m ahead.  The virtual clock is its default.
    """
    half_baseline = 0.05
    views = tuple(
        ViewSettings(
            name=name,
            board=f"sim://board/{name}",
            head=f"sim://head/{name}",
            mount=MountSettings(base_position_m=(x, 0.0, 0.0)),
            # node ids for when the heads are CAN drives on one bus (sim+can:// or can://)
            pan=AxisSettings(drive=Cia402AxisSettings(node_id=pan_node)),
            tilt=AxisSettings(drive=Cia402AxisSettings(node_id=pan_node + 1)),
        )
        for name, x, pan_node in (("left", -half_baseline, 1), ("right", half_baseline, 3))
    )
    return RigConfig(view=views, loop=LoopSettings(clock="virtual"))


def dump_rig(rig: RigConfig) -> str:
    """The rig as a commented TOML file that ``parse_rig`` reads back to an equal rig."""
    header = (
        "# gazeloop rig file (TOML).  Angles in radians (the [sim] fields named *_deg excepted),\n"
        "# lengths in metres.\n"
        "# Generated by `gazeloop config --mock`; edit the device addresses for a real rig.\n\n"
    )
    return header + dump(rig)


def with_overrides(
    rig: RigConfig,
    *,
    scenario: str | None = None,
    clock: str | None = None,
    self_window: str | None = None,
) -> RigConfig:
    """A copy of ``rig`` with the command line's overrides applied and checked."""
    if self_window is not None:
        rig = replace(rig, tracking=replace(rig.tracking, self_window=self_window))
    if scenario is not None:
        rig = replace(rig, sim=replace(rig.sim, scenario=scenario))
        rig.sim.validate()
    if clock is not None:
        rig = replace(rig, loop=replace(rig.loop, clock=clock))
    return rig
