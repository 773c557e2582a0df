"""Settings of the simulated rig: the rig file's ``[sim]`` table as frozen dataclasses.

The runtime's TOML parser maps each table onto the dataclass of the same
field name (``[sim.target]`` -> ``SimSettings.target`` ...), so every field is
a plain ``float``/``int``/``str``/``bool``/``tuple[float, ...]`` or a nested
dataclass, and carries a ``doc`` with its meaning, unit and, for a number, its
range (``drivers.fields``).  The defaults are the mock rig.  Every object checks
its values when constructed and raises a ``FieldError`` naming the offending
field relative to itself (``scenario``, ``board.threshold``); ``validate()``
runs the same checks again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivers.fields import FieldError, Settings, doc

# The scenarios sim_backends.scene implements (one branch each in Scene.target_centre);
# "occlusion" is a static target with an obstacle sweeping in front of it (Scene docstring).
SCENARIO_NAMES = ("static", "linear", "circular", "lissajous", "random_walk", "occlusion")


# Widest 2D self-window dilation accepted, px.
MAX_DILATION_PX = 32


@dataclass(frozen=True)
class TargetSettings(Settings):
    """The tracked prolate spheroid and its mean pose."""

    semi_axes_m: tuple[float, float] = field(
        default=(0.10, 0.05),
        metadata=doc("semi-axes (a_s along the symmetry axis, b_s across), m; a_s >= b_s", 1e-4, 10.0),
    )
    centre_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.8),
        metadata=doc(
            "mean centre of the target in the rig frame (x right, y down, z ahead), m", -100.0, 100.0
        ),
    )
    orientation_deg: tuple[float, float, float] = field(
        default=(0.0, 20.0, 30.0),
        metadata=doc(
            "Euler angles (rx, ry, rz), R = Rz.Ry.Rx, of the body frame whose x is the axis, deg",
            -360.0,
            360.0,
        ),
    )
    axis_rotation_rate_deg_s: float = field(
        default=0.0,
        metadata=doc(
            "rate of a slow rotation of the target about axis_rotation_about (0: fixed), deg/s",
            -3600.0,
            3600.0,
        ),
    )
    axis_rotation_about: tuple[float, float, float] = field(
        default=(0.0, 1.0, 0.0),
        metadata=doc(
            "rig-frame direction the target rotates about (normalised on use), unitless", -100.0, 100.0
        ),
    )

    def check(self) -> None:
        if self.semi_axes_m[0] < self.semi_axes_m[1]:
            raise FieldError("semi_axes_m", "a prolate spheroid needs a_s >= b_s", self.semi_axes_m)
        if math.hypot(*self.axis_rotation_about) == 0.0:
            raise FieldError("axis_rotation_about", "must be a non-zero direction", self.axis_rotation_about)


@dataclass(frozen=True)
class MotionSettings(Settings):
    """Parameters of the target-centre trajectory (their use depends on ``SimSettings.scenario``)."""

    amplitude_m: tuple[float, float, float] = field(
        default=(0.05, 0.03, 0.02),
        metadata=doc(
            "per-axis (x, y, z) excursion of the centre from centre_m, m (a bound in every scenario)",
            0.0,
            10.0,
        ),
    )
    frequency_hz: float = field(
        default=0.5,
        metadata=doc("base frequency of the motion, Hz (random_walk: mean component frequency)", 0.0, 100.0),
    )
    lissajous_ratios: tuple[float, float, float] = field(
        default=(3.0, 2.0, 1.0),
        metadata=doc("lissajous: per-axis multipliers of frequency_hz, unitless", 0.01, 100.0),
    )
    random_walk_components: int = field(
        default=2,
        metadata=doc("random_walk: number of seeded sinusoids summed per axis, count", 1, 64),
    )


@dataclass(frozen=True)
class ObstacleSettings(Settings):
    """A sphere that may move through the scene: the window merge of ``docs/tracking-math.md`` section 8."""

    enabled: bool = field(default=False, metadata=doc("whether the obstacle sphere exists"))
    radius_m: float = field(default=0.03, metadata=doc("radius of the obstacle sphere, m", 1e-4, 10.0))
    centre_m: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.6),
        metadata=doc("mean centre of the obstacle in the rig frame, m", -100.0, 100.0),
    )
    amplitude_m: tuple[float, float, float] = field(
        default=(0.15, 0.0, 0.0),
        metadata=doc("per-axis amplitude of the obstacle's sinusoidal sweep, m", 0.0, 10.0),
    )
    frequency_hz: float = field(
        default=0.25, metadata=doc("frequency of the obstacle's sweep, Hz", 0.0, 100.0)
    )
    phase_deg: float = field(
        default=-90.0,
        metadata=doc(
            "phase of the sweep at t = 0, deg (-90: starts at centre_m - amplitude_m)", -360.0, 360.0
        ),
    )


@dataclass(frozen=True)
class NoiseSettings(Settings):
    """Seeded imperfections of the vision board."""

    pixel_flip_prob: float = field(
        default=2e-4,
        metadata=doc(
            "probability that a pixel is inverted (target <-> background), per pixel per frame", 0.0, 1.0
        ),
    )
    drop_prob: float = field(
        default=0.0,
        metadata=doc(
            "probability that a frame is lost on the link (the chip still processed it), per frame", 0.0, 1.0
        ),
    )
    exposure_jitter_s: float = field(
        default=20e-6,
        metadata=doc(
            "standard deviation of the exposure time about k / frame_rate (clipped at 3 sigma;"
            " 3 sigma below half a frame period), s",
            0.0,
            0.1,
        ),
    )


@dataclass(frozen=True)
class BoardSettings(Settings):
    """The CPV board: sensor grey levels, threshold, self-window, timing."""

    frame_rate_hz: float = field(default=1000.0, metadata=doc("frames exposed per second, Hz", 1.0, 10_000.0))
    latency_s: float = field(
        default=0.5e-3,
        metadata=doc("time from a frame's exposure to its features being readable by the host, s", 0.0, 1.0),
    )
    threshold: int = field(
        default=128,
        metadata=doc(
            "binarisation threshold: a pixel is target iff grey >= threshold, grey level 0..255;"
            " background_level < threshold <= target_level",
            0,
            255,
        ),
    )
    target_level: int = field(
        default=200, metadata=doc("grey level of target and obstacle pixels, 0..255", 0, 255)
    )
    background_level: int = field(default=30, metadata=doc("grey level of background pixels, 0..255", 0, 255))
    dilation_px: int = field(
        default=3,
        metadata=doc(
            "self-window dilation radius r (square (2r+1)x(2r+1) element), px; wider no longer separates"
            " the target from its surroundings",
            0,
            MAX_DILATION_PX,
        ),
    )

    def check(self) -> None:
        if not self.background_level < self.threshold <= self.target_level:
            raise FieldError(
                "threshold", "must satisfy background_level < threshold <= target_level", self.threshold
            )


@dataclass(frozen=True)
class HeadDynamicsSettings(Settings):
    """Closed-loop dynamics of each simulated servo axis (second order, CSP)."""

    natural_freq_hz: float = field(
        default=40.0, metadata=doc("natural frequency of the position loop, Hz", 0.1, 1000.0)
    )
    damping: float = field(
        default=0.9, metadata=doc("damping ratio of the position loop, unitless", 0.01, 10.0)
    )
    substeps: int = field(
        default=1,
        metadata=doc("integration steps per control period (exact for the linear loop), count", 1, 64),
    )
    history_s: float = field(
        default=0.1,
        metadata=doc(
            "how far back the axis state can be interpolated (frames' exposure times), s", 0.001, 2.0
        ),
    )


@dataclass(frozen=True)
class AxisPhysics(Settings):
    """One simulated CiA 402 drive axis (``sim_backends.cia402``); defaults: a small direct-drive
    camera pan-tilt axis.

    With them the axis accelerates at up to ~1230 rad/s^2, so it follows a 1 kHz CSP trajectory of
    3 rad/s and 100 rad/s^2 with a following error of at most ~5 counts (2.4e-4 rad).  A
    ``sim+can://`` head takes ``counts_per_rev``, ``gear_ratio`` and the initial position from the
    rig's ``view.pan.drive`` / ``view.tilt.drive`` and the head's start pose instead.
    """

    inertia_kg_m2: float = field(
        default=2.0e-4, metadata=doc("camera, bracket and rotor, reflected to the axis, kg m^2", 1e-7, 10.0)
    )
    viscous_friction_nm_s: float = field(
        default=2.0e-4, metadata=doc("viscous friction, N m per rad/s", 0.0, 10.0)
    )
    coulomb_friction_nm: float = field(
        default=4.0e-3, metadata=doc("Coulomb (dry) friction, N m", 0.0, 100.0)
    )
    torque_limit_nm: float = field(
        default=0.25, metadata=doc("torque limit at the axis, above the Coulomb friction, N m", 1e-6, 1000.0)
    )
    counts_per_rev: int = field(
        default=131072, metadata=doc("encoder counts per motor revolution (17 bit)", 1, 2**31 - 1)
    )
    gear_ratio: float = field(
        default=1.0, metadata=doc("motor revolutions per axis revolution", 0.001, 10000.0)
    )
    control_rate_hz: float = field(
        default=8000.0, metadata=doc("the drive's servo loop rate, Hz", 100.0, 100_000.0)
    )
    position_gain_per_s: float = field(default=200.0, metadata=doc("position loop gain Kp, 1/s", 0.0, 1e5))
    velocity_gain_nm_s: float = field(
        default=0.2, metadata=doc("velocity loop gain Kv, N m per rad/s", 0.0, 1000.0)
    )
    velocity_integral_nm: float = field(
        default=40.0,
        metadata=doc("velocity loop integral gain Ki, N m per rad of integrated error", 0.0, 1e6),
    )
    velocity_filter_hz: float = field(
        default=1500.0, metadata=doc("low-pass of the encoder velocity estimate, Hz", 0.1, 1e6)
    )
    max_velocity_rad_s: float = field(
        default=20.0, metadata=doc("the position loop's velocity clamp, rad/s", 0.001, 1000.0)
    )
    negative_limit_rad: float = field(
        default=-3.0, metadata=doc("negative limit switch position, rad", -100.0, 100.0)
    )
    positive_limit_rad: float = field(
        default=3.0, metadata=doc("positive limit switch position, rad", -100.0, 100.0)
    )
    initial_position_rad: float = field(
        default=0.0,
        metadata=doc("where the axis is at power-on, between the limit switches, rad", -100.0, 100.0),
    )
    standstill_velocity_rad_s: float = field(
        default=0.02,
        metadata=doc("below this (and a demand at rest) the axis has stopped, rad/s", 1e-6, 10.0),
    )

    def check(self) -> None:
        if self.coulomb_friction_nm >= self.torque_limit_nm:
            raise FieldError(
                "torque_limit_nm", "must exceed coulomb_friction_nm (or nothing moves)", self.torque_limit_nm
            )
        if not self.negative_limit_rad < self.initial_position_rad < self.positive_limit_rad:
            raise FieldError(
                "initial_position_rad", "must lie between the two limit switches", self.initial_position_rad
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
class SimSettings(Settings):
    """Everything the simulated rig needs besides the rig geometry and the seed."""

    scenario: str = field(
        default="circular",
        metadata=doc("target trajectory: static, linear, circular, lissajous, random_walk or occlusion"),
    )
    target: TargetSettings = field(default_factory=TargetSettings, metadata=doc("the tracked spheroid"))
    motion: MotionSettings = field(default_factory=MotionSettings, metadata=doc("the target's motion"))
    obstacle: ObstacleSettings = field(default_factory=ObstacleSettings, metadata=doc("an optional occluder"))
    noise: NoiseSettings = field(default_factory=NoiseSettings, metadata=doc("sensor and link noise"))
    board: BoardSettings = field(default_factory=BoardSettings, metadata=doc("the CPV board"))
    heads: HeadDynamicsSettings = field(
        default_factory=HeadDynamicsSettings, metadata=doc("servo axis dynamics, both heads")
    )
    pan_drive: AxisPhysics = field(
        default_factory=AxisPhysics, metadata=doc("the pan axes as simulated CAN drives (sim+can:// heads)")
    )
    tilt_drive: AxisPhysics = field(
        default_factory=AxisPhysics, metadata=doc("the tilt axes as simulated CAN drives (sim+can:// heads)")
    )

    def check(self) -> None:
        if self.scenario not in SCENARIO_NAMES:
            raise FieldError(
                "scenario", f"unknown scenario (valid: {', '.join(SCENARIO_NAMES)})", self.scenario
            )
        # Frames must stay in exposure order: the 3-sigma jitter clip below half a frame period.
        if 3.0 * self.noise.exposure_jitter_s >= 0.5 / self.board.frame_rate_hz:
            raise FieldError(
                "noise.exposure_jitter_s",
                f"3 sigma must be below half a frame period ({0.5 / self.board.frame_rate_hz:g} s)",
                self.noise.exposure_jitter_s,
            )
