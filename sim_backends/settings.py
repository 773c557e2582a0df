"""Settings of the simulated rig: the rig file's ``[sim]`` table as frozen dataclasses.

The runtime's TOML parser maps each table onto the dataclass of the same
field name (``[sim.target]`` -> ``SimSettings.target`` ...), so every field is
a plain ``float``/``int``/``str``/``bool``/``tuple[float, ...]`` or a nested
dataclass, and carries ``metadata={"doc": ...}`` with its meaning and unit.
The defaults are the mock rig.  Values are checked by ``SimSettings.validate()``,
which raises ``ConfigurationError`` naming the offending field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivers.errors import ConfigurationError

# The scenarios sim_backends.scene implements (one branch each in Scene.target_centre);
# "occlusion" is a static target with an obstacle sweeping in front of it (Scene docstring).
SCENARIO_NAMES = ("static", "linear", "circular", "lissajous", "random_walk", "occlusion")


# Widest 2D self-window dilation accepted, px.
MAX_DILATION_PX = 32


def _doc(text: str) -> dict[str, str]:
    return {"doc": text}


@dataclass(frozen=True)
class TargetSettings:
    """The tracked prolate spheroid and its mean pose."""

    semi_axes_m: tuple[float, float] = field(
        default=(0.10, 0.05),
        metadata=_doc("semi-axes (a_s along the symmetry axis, b_s across), m; a_s >= b_s"),
    )
    centre_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.8),
        metadata=_doc("mean centre of the target in the rig frame (x right, y down, z ahead), m"),
    )
    orientation_deg: tuple[float, float, float] = field(
        default=(0.0, 20.0, 30.0),
        metadata=_doc("Euler angles (rx, ry, rz), R = Rz.Ry.Rx, of the body frame whose x is the axis, deg"),
    )
    axis_rotation_rate_deg_s: float = field(
        default=0.0,
        metadata=_doc("rate of a slow rotation of the target about axis_rotation_about (0: fixed), deg/s"),
    )
    axis_rotation_about: tuple[float, float, float] = field(
        default=(0.0, 1.0, 0.0),
        metadata=_doc("rig-frame direction the target rotates about (normalised on use), unitless"),
    )


@dataclass(frozen=True)
class MotionSettings:
    """Parameters of the target-centre trajectory (their use depends on ``SimSettings.scenario``)."""

    amplitude_m: tuple[float, float, float] = field(
        default=(0.05, 0.03, 0.02),
        metadata=_doc(
            "per-axis (x, y, z) excursion of the centre from centre_m, m (a bound in every scenario)"
        ),
    )
    frequency_hz: float = field(
        default=0.5,
        metadata=_doc("base frequency of the motion, Hz (random_walk: mean component frequency)"),
    )
    lissajous_ratios: tuple[float, float, float] = field(
        default=(3.0, 2.0, 1.0),
        metadata=_doc("lissajous: per-axis multipliers of frequency_hz, unitless"),
    )
    random_walk_components: int = field(
        default=2,
        metadata=_doc("random_walk: number of seeded sinusoids summed per axis, count"),
    )


@dataclass(frozen=True)
class ObstacleSettings:
    """An optional sphere that moves through the scene: the section 8 window-merge test case."""

    enabled: bool = field(default=False, metadata=_doc("whether the obstacle sphere exists"))
    radius_m: float = field(default=0.03, metadata=_doc("radius of the obstacle sphere, m"))
    centre_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.6),
        metadata=_doc("mean centre of the obstacle in the rig frame, m"),
    )
    amplitude_m: tuple[float, float, float] = field(
        default=(0.15, 0.0, 0.0),
        metadata=_doc("per-axis amplitude of the obstacle's sinusoidal sweep, m"),
    )
    frequency_hz: float = field(default=0.25, metadata=_doc("frequency of the obstacle's sweep, Hz"))
    phase_deg: float = field(
        default=-90.0,
        metadata=_doc("phase of the sweep at t = 0, deg (-90: starts at centre_m - amplitude_m)"),
    )


@dataclass(frozen=True)
class NoiseSettings:
    """Seeded imperfections of the vision board."""

    pixel_flip_prob: float = field(
        default=2e-4,
        metadata=_doc("probability that a pixel is inverted (target <-> background), per pixel per frame"),
    )
    drop_prob: float = field(
        default=0.0,
        metadata=_doc(
            "probability that a frame is lost on the link (the chip still processed it), per frame"
        ),
    )
    exposure_jitter_s: float = field(
        default=20e-6,
        metadata=_doc("standard deviation of the exposure time about k / frame_rate (clipped at 3 sigma), s"),
    )


@dataclass(frozen=True)
class BoardSettings:
    """The CPV board: sensor grey levels, threshold, self-window, timing."""

    frame_rate_hz: float = field(default=1000.0, metadata=_doc("frames exposed per second, Hz"))
    latency_s: float = field(
        default=0.5e-3,
        metadata=_doc("time from a frame's exposure to its features being readable by the host, s"),
    )
    threshold: int = field(
        default=128,
        metadata=_doc("binarisation threshold: a pixel is target iff grey >= threshold, grey level 0..255"),
    )
    target_level: int = field(default=200, metadata=_doc("grey level of target and obstacle pixels, 0..255"))
    background_level: int = field(default=30, metadata=_doc("grey level of background pixels, 0..255"))
    dilation_px: int = field(
        default=3,
        metadata=_doc("self-window dilation radius r (square (2r+1)x(2r+1) element), px"),
    )


@dataclass(frozen=True)
class HeadDynamicsSettings:
    """Closed-loop dynamics of each simulated servo axis (second order, CSP)."""

    natural_freq_hz: float = field(default=40.0, metadata=_doc("natural frequency of the position loop, Hz"))
    damping: float = field(default=0.9, metadata=_doc("damping ratio of the position loop, unitless"))
    substeps: int = field(
        default=1,
        metadata=_doc("integration steps per control period (exact for the linear loop), count"),
    )
    history_s: float = field(
        default=0.1,
        metadata=_doc("how far back the axis state can be interpolated (frames' exposure times), s"),
    )


@dataclass(frozen=True)
class AxisPhysics:
    """One simulated CiA 402 drive axis (``sim_backends.cia402``); defaults: a small direct-drive
    camera pan-tilt axis.

    With them the axis accelerates at up to ~1230 rad/s^2, so it follows a 1 kHz CSP trajectory of
    3 rad/s and 100 rad/s^2 with a following error of at most ~5 counts (2.4e-4 rad).  A
    ``sim+can://`` head takes ``counts_per_rev``, ``gear_ratio`` and the initial position from the
    rig's ``view.pan.drive`` / ``view.tilt.drive`` and the head's start pose instead.
    """

    inertia_kg_m2: float = field(
        default=2.0e-4, metadata=_doc("camera, bracket and rotor, reflected to the axis, kg m^2")
    )
    viscous_friction_nm_s: float = field(default=2.0e-4, metadata=_doc("viscous friction, N m per rad/s"))
    coulomb_friction_nm: float = field(default=4.0e-3, metadata=_doc("Coulomb (dry) friction, N m"))
    torque_limit_nm: float = field(default=0.25, metadata=_doc("torque limit at the axis, N m"))
    counts_per_rev: int = field(default=131072, metadata=_doc("encoder counts per motor revolution (17 bit)"))
    gear_ratio: float = field(default=1.0, metadata=_doc("motor revolutions per axis revolution"))
    control_rate_hz: float = field(default=8000.0, metadata=_doc("the drive's servo loop rate, Hz"))
    position_gain_per_s: float = field(default=200.0, metadata=_doc("position loop gain Kp, 1/s"))
    velocity_gain_nm_s: float = field(default=0.2, metadata=_doc("velocity loop gain Kv, N m per rad/s"))
    velocity_integral_nm: float = field(
        default=40.0, metadata=_doc("velocity loop integral gain Ki, N m per rad of integrated error")
    )
    velocity_filter_hz: float = field(
        default=1500.0, metadata=_doc("low-pass of the encoder velocity estimate, Hz")
    )
    max_velocity_rad_s: float = field(
        default=20.0, metadata=_doc("the position loop's velocity clamp, rad/s")
    )
    negative_limit_rad: float = field(
        default=-3.0, metadata=_doc("negative limit switch position, rad (-inf: none)")
    )
    positive_limit_rad: float = field(
        default=3.0, metadata=_doc("positive limit switch position, rad (inf: none)")
    )
    initial_position_rad: float = field(default=0.0, metadata=_doc("where the axis is at power-on, rad"))
    standstill_velocity_rad_s: float = field(
        default=0.02, metadata=_doc("below this (and a demand at rest) the axis has stopped, rad/s")
    )

    def __post_init__(self) -> None:
        positive = {
            "inertia_kg_m2": self.inertia_kg_m2,
            "torque_limit_nm": self.torque_limit_nm,
            "counts_per_rev": self.counts_per_rev,
            "gear_ratio": self.gear_ratio,
            "control_rate_hz": self.control_rate_hz,
            "velocity_filter_hz": self.velocity_filter_hz,
            "max_velocity_rad_s": self.max_velocity_rad_s,
            "standstill_velocity_rad_s": self.standstill_velocity_rad_s,
        }
        for name, value in positive.items():
            if not value > 0.0:
                raise ConfigurationError(f"AxisPhysics.{name} must be > 0, got {value}")
        non_negative = {
            "viscous_friction_nm_s": self.viscous_friction_nm_s,
            "coulomb_friction_nm": self.coulomb_friction_nm,
            "position_gain_per_s": self.position_gain_per_s,
            "velocity_gain_nm_s": self.velocity_gain_nm_s,
            "velocity_integral_nm": self.velocity_integral_nm,
        }
        for name, value in non_negative.items():
            if not value >= 0.0:
                raise ConfigurationError(f"AxisPhysics.{name} must be >= 0, got {value}")
        if self.coulomb_friction_nm >= self.torque_limit_nm:
            raise ConfigurationError(
                "AxisPhysics.torque_limit_nm must exceed coulomb_friction_nm (or nothing moves)"
            )
        if not self.negative_limit_rad < self.initial_position_rad < self.positive_limit_rad:
            raise ConfigurationError(
                "AxisPhysics.initial_position_rad must lie between the two limit switches"
            )

    @property
    def counts_per_rad(self) -> float:
        """Encoder counts per radian of the axis."""
        return self.counts_per_rev * self.gear_ratio / (2.0 * math.pi)

    @property
    def max_acceleration_rad_s2(self) -> float:
        """The largest acceleration the torque limit allows against Coulomb friction."""
        return (self.torque_limit_nm - self.coulomb_friction_nm) / self.inertia_kg_m2


@dataclass(frozen=True)
class SimSettings:
    """Everything the simulated rig needs besides the rig geometry and the seed."""

    scenario: str = field(
        default="circular",
        metadata=_doc("target trajectory: static, linear, circular, lissajous, random_walk or occlusion"),
    )
    target: TargetSettings = field(default_factory=TargetSettings, metadata=_doc("the tracked spheroid"))
    motion: MotionSettings = field(default_factory=MotionSettings, metadata=_doc("the target's motion"))
    obstacle: ObstacleSettings = field(
        default_factory=ObstacleSettings, metadata=_doc("an optional occluder")
    )
    noise: NoiseSettings = field(default_factory=NoiseSettings, metadata=_doc("sensor and link noise"))
    board: BoardSettings = field(default_factory=BoardSettings, metadata=_doc("the CPV board"))
    heads: HeadDynamicsSettings = field(
        default_factory=HeadDynamicsSettings, metadata=_doc("servo axis dynamics, both heads")
    )
    pan_drive: AxisPhysics = field(
        default_factory=AxisPhysics, metadata=_doc("the pan axes as simulated CAN drives (sim+can:// heads)")
    )
    tilt_drive: AxisPhysics = field(
        default_factory=AxisPhysics, metadata=_doc("the tilt axes as simulated CAN drives (sim+can:// heads)")
    )

    def validate(self) -> SimSettings:
        """Check every value; raise ``ConfigurationError`` naming the first bad field.  Returns self."""
        if self.scenario not in SCENARIO_NAMES:
            raise ConfigurationError(
                f"sim.scenario: unknown scenario {self.scenario!r} (valid: {', '.join(SCENARIO_NAMES)})"
            )
        t, m, o, n, b, h = self.target, self.motion, self.obstacle, self.noise, self.board, self.heads
        _positive("sim.target.semi_axes_m", *t.semi_axes_m)
        if t.semi_axes_m[0] < t.semi_axes_m[1]:
            raise ConfigurationError("sim.target.semi_axes_m: a prolate spheroid needs a_s >= b_s")
        if math.hypot(*t.axis_rotation_about) == 0.0:
            raise ConfigurationError("sim.target.axis_rotation_about: must be a non-zero direction")
        _non_negative("sim.motion.amplitude_m", *m.amplitude_m)
        _non_negative("sim.motion.frequency_hz", m.frequency_hz)
        _positive("sim.motion.lissajous_ratios", *m.lissajous_ratios)
        _positive("sim.motion.random_walk_components", m.random_walk_components)
        _positive("sim.obstacle.radius_m", o.radius_m)
        _non_negative("sim.obstacle.amplitude_m", *o.amplitude_m)
        _non_negative("sim.obstacle.frequency_hz", o.frequency_hz)
        _probability("sim.noise.pixel_flip_prob", n.pixel_flip_prob)
        _probability("sim.noise.drop_prob", n.drop_prob)
        _non_negative("sim.noise.exposure_jitter_s", n.exposure_jitter_s)
        _positive("sim.board.frame_rate_hz", b.frame_rate_hz)
        _non_negative("sim.board.latency_s", b.latency_s)
        # Frames must stay in exposure order: the 3-sigma jitter clip below half a frame period.
        if 3.0 * n.exposure_jitter_s >= 0.5 / b.frame_rate_hz:
            raise ConfigurationError("sim.noise.exposure_jitter_s: 3 sigma must be below half a frame period")
        for name in ("threshold", "target_level", "background_level"):
            value = getattr(b, name)
            if not 0 <= value <= 255:
                raise ConfigurationError(f"sim.board.{name}: {value} is not a grey level in 0..255")
        if not b.background_level < b.threshold <= b.target_level:
            raise ConfigurationError(
                "sim.board.threshold: must satisfy background_level < threshold <= target_level"
            )
        if not 0 <= b.dilation_px <= MAX_DILATION_PX:
            raise ConfigurationError(
                f"sim.board.dilation_px: {b.dilation_px} is outside 0..{MAX_DILATION_PX}"
                " (a wider self-window no longer separates the target from its surroundings)"
            )
        _positive("sim.heads.natural_freq_hz", h.natural_freq_hz)
        _positive("sim.heads.damping", h.damping)
        _positive("sim.heads.substeps", h.substeps)
        _positive("sim.heads.history_s", h.history_s)
        return self


def _positive(name: str, *values: float) -> None:
    if not all(v > 0 for v in values):
        raise ConfigurationError(f"{name}: must be > 0, got {values if len(values) > 1 else values[0]!r}")


def _non_negative(name: str, *values: float) -> None:
    if not all(v >= 0 for v in values):
        raise ConfigurationError(f"{name}: must be >= 0, got {values if len(values) > 1 else values[0]!r}")


def _probability(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ConfigurationError(f"{name}: a probability must be in [0, 1], got {value!r}")
