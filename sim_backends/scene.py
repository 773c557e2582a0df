"""The simulated scene: a prolate spheroid on an analytic trajectory, and an optional obstacle.

Everything is a pure function of ``(settings, seed, t)``: there is no
stepping, so a frame exposed at any time (jittered, out of cycle phase) sees
exactly the scene at that time, and two scenes built alike agree bit for bit.

Trajectories of the target centre, ``c(t) = centre_m + offset(t)`` with
``A = motion.amplitude_m`` (per axis), ``w = 2 pi frequency_hz``:

* ``static``:      offset = 0
* ``linear``:      offset = A * tri(f t), tri the unit triangle wave (0 at t = 0,
                   rising); back and forth along the direction of A
* ``circular``:    offset = (Ax cos wt, Ay sin wt, Az sin wt): an ellipse through
                   centre + (Ax, 0, 0) at t = 0
* ``lissajous``:   offset_i = A_i sin(r_i w t + phi_i), r = lissajous_ratios,
                   phi = (pi/2, 0, 0)
* ``random_walk``: offset_i = A_i sum_k a_ik sin(2 pi f_ik t + phi_ik), K seeded
                   components per axis with f_ik in [0.3, 1.5] * frequency_hz,
                   phases uniform and weights a_ik > 0 summing to 1: band
                   limited, smooth, and bounded by A_i

* ``occlusion``:   offset = 0, and an obstacle sweeps in front of the target: the sphere
                   of ``[sim.obstacle]`` when it is enabled, else ``OCCLUSION_OBSTACLE``,
                   made for the mock rig (cameras 10 cm apart, target at 0.8 m): a 1.2 cm
                   sphere at 0.3 m that passes 2 px above the top of the target in one
                   camera's image (well within the chip's self-window dilation, so a 2D
                   window swallows it) while the other camera, 42 px of disparity away,
                   sees the two apart (the reference paper's Fig. 7); it passes the left view first,
                   then the right.  It stays clear of the rows (the epipolar band) the
                   target spans: a wedge mask cuts across epipolar lines only, so obstacle
                   pixels inside the target's own band would stay in a 3D window too.

In every scenario ``|offset_i| <= A_i``.  The body frame has the symmetry axis
along x; its rotation is ``R(t) = Rot(about, rate * t) . R0`` with
``R0 = Rz . Ry . Rx(orientation_deg)``.  The obstacle is a sphere whose centre
is ``obstacle.centre_m + obstacle.amplitude_m * sin(w_o t + phase)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from drivers.geometry import rotation_zyx
from drivers.types import TargetTruth
from sim_backends.noise import rng_stream
from sim_backends.settings import ObstacleSettings, SimSettings

Vector = NDArray[np.float64]


#: The obstacle of the ``occlusion`` scenario when ``[sim.obstacle]`` is not enabled (module docstring).
#: At t = 0 it is outside both images, so acquisition finds the target alone; it crosses the
#: target in the left image at t = 1 s and in the right image at about t = 1.3 s.
OCCLUSION_OBSTACLE = ObstacleSettings(
    enabled=True,
    radius_m=0.012,
    centre_m=(-0.03125, -0.0375, 0.3),
    amplitude_m=(0.135, 0.0, 0.0),
    frequency_hz=0.25,
    phase_deg=-90.0,
)


def _axis_angle(direction: tuple[float, float, float], angle: float) -> Vector:
    """Rodrigues' rotation by ``angle`` (rad) about ``direction`` (normalised here)."""
    k = np.asarray(direction, dtype=float)
    k = k / np.linalg.norm(k)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


class Scene:
    """The target and the obstacle as functions of time (seconds on the run's clock)."""

    def __init__(self, settings: SimSettings, seed: int) -> None:
        self.settings = settings.validate()
        self.seed = seed
        target, motion = settings.target, settings.motion
        self._scenario = settings.scenario
        self._centre = np.asarray(target.centre_m, dtype=float)
        self._amplitude = np.asarray(motion.amplitude_m, dtype=float)
        # the same as plain floats, for the scenarios target_centre computes on floats
        self._centre_xyz = tuple(self._centre.tolist())
        self._amplitude_xyz = tuple(self._amplitude.tolist())
        self._rest_centre = tuple((self._centre + np.zeros(3)).tolist())  # centre + a zero offset
        self._omega = 2.0 * math.pi * motion.frequency_hz
        self._ratios = np.asarray(motion.lissajous_ratios, dtype=float)
        self._rotation0 = rotation_zyx(*(math.radians(a) for a in target.orientation_deg))
        self._spin_rate = math.radians(target.axis_rotation_rate_deg_s)
        self._spin_about = target.axis_rotation_about
        a_s, b_s = target.semi_axes_m
        self._semi_axes = (float(a_s), float(b_s))
        self._body_shape = np.diag([1.0 / a_s**2, 1.0 / b_s**2, 1.0 / b_s**2])
        self._shape0 = self._rotation0 @ self._body_shape @ self._rotation0.T
        self._shape0.flags.writeable = False
        ux, uy, uz = self._rotation0[:, 0].tolist()
        self._axis0 = (ux, uy, uz)  # the symmetry axis while the target does not spin
        if self._scenario == "random_walk":
            rng = rng_stream(seed, "scene", "random_walk")
            k = motion.random_walk_components
            self._rw_freq = 2.0 * math.pi * motion.frequency_hz * rng.uniform(0.3, 1.5, size=(3, k))
            self._rw_phase = rng.uniform(0.0, 2.0 * math.pi, size=(3, k))
            weights = rng.uniform(0.5, 1.0, size=(3, k))
            self._rw_weight = weights / weights.sum(axis=1, keepdims=True)
        obstacle = settings.obstacle
        if self._scenario == "occlusion" and not obstacle.enabled:
            obstacle = OCCLUSION_OBSTACLE
        self._obstacle_enabled = obstacle.enabled
        self._obstacle_omega = 2.0 * math.pi * obstacle.frequency_hz
        self._obstacle_phase = math.radians(obstacle.phase_deg)
        self._obstacle_radius = float(obstacle.radius_m)
        # (centre, amplitude) as plain floats
        self._obstacle_xyz = (tuple(map(float, obstacle.centre_m)), tuple(map(float, obstacle.amplitude_m)))

    def target_centre(self, t: float) -> Vector:
        """Centre of the target in the rig frame at time ``t``, m (a new array)."""
        a, w = self._amplitude, self._omega
        s = self._scenario
        # The scenarios with a scalar offset compute ``centre + a * offset`` on plain floats: the
        # same IEEE operations as numpy's element by element, with one small array instead of four.
        if s in ("static", "occlusion"):
            return np.array(self._rest_centre)
        if s == "linear":
            # (2/pi) asin(sin x): the unit triangle wave, exact, with period 2 pi.
            k = (2.0 / math.pi) * math.asin(math.sin(w * t))
            (cx, cy, cz), (ax, ay, az) = self._centre_xyz, self._amplitude_xyz
            return np.array((cx + ax * k, cy + ay * k, cz + az * k))
        if s == "circular":
            c, sn = math.cos(w * t), math.sin(w * t)
            (cx, cy, cz), (ax, ay, az) = self._centre_xyz, self._amplitude_xyz
            return np.array((cx + ax * c, cy + ay * sn, cz + az * sn))
        if s == "lissajous":
            phase = self._ratios * (w * t)
            phase[0] += 0.5 * math.pi
            offset = a * np.sin(phase)
        else:  # random_walk
            offset = a * (self._rw_weight * np.sin(self._rw_freq * t + self._rw_phase)).sum(axis=1)
        return self._centre + offset

    def target_rotation(self, t: float) -> Vector:
        """Rotation body -> rig of the target at ``t``; the body x axis is the symmetry axis."""
        if self._spin_rate == 0.0:
            return self._rotation0
        return _axis_angle(self._spin_about, self._spin_rate * t) @ self._rotation0

    def target_shape(self, t: float) -> tuple[Vector, Vector]:
        """``(centre, Q)`` with the target = ``{X : (X - centre)^T Q (X - centre) <= 1}``, rig frame, m.

        ``Q`` may be a shared read-only array.
        """
        if self._spin_rate == 0.0:
            return self.target_centre(t), self._shape0  # constant: computed once (hot path)
        r = self.target_rotation(t)
        return self.target_centre(t), r @ self._body_shape @ r.T

    def target_truth(self, t: float) -> TargetTruth:
        """The target's true state at ``t`` (``drivers.interfaces.GroundTruthSource``)."""
        x, y, z = self.target_centre(t).tolist()
        if self._spin_rate == 0.0:
            axis = self._axis0
        else:
            ux, uy, uz = self.target_rotation(t)[:, 0].tolist()
            axis = (ux, uy, uz)
        return TargetTruth(position=(x, y, z), axis=axis, semi_axes=self._semi_axes)

    def obstacle_at(self, t: float) -> tuple[Vector, float] | None:
        """``(centre, radius)`` of the obstacle sphere at ``t`` (rig frame, m), or None if disabled."""
        if not self._obstacle_enabled:
            return None
        s = math.sin(self._obstacle_omega * t + self._obstacle_phase)
        # centre + amplitude * s on plain floats, as target_centre does
        (cx, cy, cz), (ax, ay, az) = self._obstacle_xyz
        return np.array((cx + ax * s, cy + ay * s, cz + az * s)), self._obstacle_radius
