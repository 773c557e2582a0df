"""How a calibration error in the cameras' relative rotation ``R_b`` moves every estimated parameter.

The reference paper's Table 2 was 9-11 % off in the distances and about 30 % in
``theta_y``, which its authors put down to the calibration of the cameras'
initial rotations (``docs/tracking-math.md`` section 5).  This module makes that
sensitivity visible, free of any pixel noise: the two images are the exact
perspective projections of the true spheroid (``drivers.ellipsoid_image.image_conic``,
the filled conic's moments), the estimator runs once with the true ``R_b`` (the
*calibrated* estimate) and once per error with ``R_b' = Rot(axis, angle) R_b``,
a rotation about camera 2's own x, y or z axis, ``T_b`` unchanged.  Each row gives
the change of every parameter against the calibrated estimate, so a zero error
is a zero row; the calibrated estimate's own offset from the truth (the weak-
perspective model's bias, ``docs/tracking-math.md`` section 4) is reported once beside them.

``rotation_sensitivity(scene)`` returns the table; ``mock_scene(rig)`` builds the
mock rig's default scene (heads looking at the target, as the simulator starts).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers.ellipsoid_image import image_conic
from drivers.geometry import CameraIntrinsics, Pose, camera_pose, look_at_angles, relative_pose, rotation_zyx
from runtime.config import RigConfig
from runtime.tracking.ellipse import ellipse_from_moments, normalise_ellipse
from runtime.tracking.spheroid import SpheroidEstimate, estimate_spheroid

__all__ = [
    "DEFAULT_ANGLES_DEG",
    "ParameterErrors",
    "SensitivityRow",
    "SensitivityTable",
    "StereoScene",
    "exact_moments",
    "mock_scene",
    "rotation_sensitivity",
    "spheroid_shape",
]

Matrix = NDArray[np.float64]

#: The calibration errors of the table, deg.
DEFAULT_ANGLES_DEG = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0)

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


class StereoScene(NamedTuple):
    """A true spheroid seen by two cameras."""

    cameras: tuple[Pose, Pose]  # T_rig<-cam of camera 1 and 2
    intrinsics: tuple[CameraIntrinsics, CameraIntrinsics]
    centre: Matrix  # rig frame, m, shape (3,)
    rotation: Matrix  # body -> rig; the body x axis is the symmetry axis
    semi_axes: tuple[float, float]  # (a_s, b_s), m


class ParameterErrors(NamedTuple):
    """Differences of the estimated parameters (estimate minus reference)."""

    depth_pct: tuple[float, float]  # Tz1, Tz2 (the paper's distance to each camera), % of the reference
    theta_z_deg: tuple[float, float]  # per view, deg, as line angles (modulo 180 deg)
    theta_y_deg: tuple[float, float]  # per view, deg, modulo 180 deg
    axis_deg: float  # angle between the symmetry axes (lines), deg: theta_y's sign-free summary
    semi_axes_pct: tuple[float, float]  # a_s, b_s, % of the reference
    position_mm: tuple[float, float, float]  # centre, rig frame, mm
    position_norm_mm: float  # |position difference|, mm


class SensitivityRow(NamedTuple):
    axis: str  # "x", "y" or "z": camera 2's axis the calibration error turns about
    angle_deg: float  # the calibration error, deg
    errors: ParameterErrors  # against the calibrated estimate


class SensitivityTable(NamedTuple):
    rows: list[SensitivityRow]  # axis by axis, angles in the order given
    calibrated: SpheroidEstimate  # the estimate with the true R_b
    calibrated_vs_truth: ParameterErrors  # the model's own bias (no calibration error, no pixel noise)


def exact_moments(
    intrinsics: CameraIntrinsics, camera: Pose, centre: Matrix, shape: Matrix
) -> tuple[float, float, float, float, float, float]:
    """Raw moments (pixels, ``Moments`` order) of the filled exact image of an ellipsoid.

    The image of ``{X : (X - centre)^T shape (X - centre) <= 1}`` (rig frame) is the
    conic ``p^T C p >= 0`` of ``image_conic``; with ``C = [[A, b], [b^T, c]]`` its
    centre is ``x0 = -A^-1 b`` and its shape matrix ``E = (c - b^T A^-1 b) (-A)^-1``,
    so ``m00 = pi sqrt(det E)`` and the second central moments are ``m00 E / 4``.
    ``ValueError`` when the camera is inside the ellipsoid or the image is no ellipse.
    """
    conic = image_conic(intrinsics.inverse_matrix(), camera, centre, shape)
    if conic is None:
        raise ValueError("the camera is inside the ellipsoid")
    c = conic[0]
    a = c[:2, :2]
    b = c[:2, 2]
    a_inv_b = np.linalg.solve(a, b)
    scale = c[2, 2] - b @ a_inv_b
    e = scale * np.linalg.inv(-a)
    if not (e[0, 0] > 0.0 and np.linalg.det(e) > 0.0):
        raise ValueError("the image of the ellipsoid is not an ellipse (it reaches behind the camera)")
    u, v = -a_inv_b
    m00 = math.pi * math.sqrt(np.linalg.det(e))
    mu = 0.25 * m00 * e
    return (m00, m00 * u, m00 * v, mu[0, 0] + m00 * u * u, mu[0, 1] + m00 * u * v, mu[1, 1] + m00 * v * v)


def spheroid_shape(rotation: Matrix, semi_axes: tuple[float, float]) -> Matrix:
    """``Q = R diag(1/a_s^2, 1/b_s^2, 1/b_s^2) R^T`` (rig frame)."""
    a_s, b_s = semi_axes
    return rotation @ np.diag([1.0 / a_s**2, 1.0 / b_s**2, 1.0 / b_s**2]) @ rotation.T


def mock_scene(rig: RigConfig) -> StereoScene:
    """The rig's ``[sim.target]`` at its mean pose, both heads looking at its centre."""
    target = rig.sim.target
    centre = np.asarray(target.centre_m, dtype=float)
    cameras = []
    for view in rig.view:
        mount = view.mount.mount()
        cameras.append(camera_pose(mount, *look_at_angles(mount, centre)))
    rotation = rotation_zyx(*(math.radians(a) for a in target.orientation_deg))
    intrinsics = (rig.view[0].camera.intrinsics(), rig.view[1].camera.intrinsics())
    return StereoScene((cameras[0], cameras[1]), intrinsics, centre, rotation, tuple(target.semi_axes_m))


def _line_diff_deg(a: float, b: float) -> float:
    """``a - b`` for angles of lines (modulo pi), in (-90, 90] deg."""
    d = (a - b) % math.pi
    if d > 0.5 * math.pi:
        d -= math.pi
    return math.degrees(d)


def _errors(est: SpheroidEstimate, ref: SpheroidEstimate, pose1: Pose) -> ParameterErrors:
    # The angle between two lines: atan2(|a x b|, |a . b|) keeps its precision near 0, where
    # acos of a cosine that rounds to 1 - 1e-16 is off by ~1e-8 rad.
    a, b = est.axis_cam1, ref.axis_cam1
    axis_angle = math.atan2(float(np.linalg.norm(np.cross(a, b))), abs(float(a @ b)))
    dp = pose1.rotation @ (est.position_cam1 - ref.position_cam1) * 1e3
    return ParameterErrors(
        tuple(100.0 * (float(e) / float(r) - 1.0) for e, r in zip(est.depths, ref.depths, strict=True)),
        tuple(_line_diff_deg(e, r) for e, r in zip(est.theta_z, ref.theta_z, strict=True)),
        tuple(_line_diff_deg(e, r) for e, r in zip(est.theta_y, ref.theta_y, strict=True)),
        math.degrees(axis_angle),
        tuple(100.0 * (float(e) / float(r) - 1.0) for e, r in zip(est.semi_axes, ref.semi_axes, strict=True)),
        (float(dp[0]), float(dp[1]), float(dp[2])),
        float(np.linalg.norm(dp)),
    )


def _truth_as_estimate(scene: StereoScene) -> SpheroidEstimate:
    """The true parameters in the estimator's terms (angles of the axis seen from each camera)."""
    axis_rig = scene.rotation[:, 0]
    centres, th_z, th_y = [], [], []
    for cam in scene.cameras:
        centres.append(cam.inverse().apply(scene.centre))
        d = cam.rotation.T @ axis_rig
        # axis = +-(cos th_z cos th_y, sin th_z cos th_y, -sin th_y), th_z in (-90, 90] deg as estimated.
        z = math.atan2(d[1], d[0])
        y = math.atan2(-d[2], math.hypot(d[0], d[1]))
        if not -0.5 * math.pi < z <= 0.5 * math.pi:
            z, y = z - math.copysign(math.pi, z), -y
        th_z.append(z)
        th_y.append(y)
    axis_cam1 = scene.cameras[0].rotation.T @ axis_rig
    return SpheroidEstimate(
        centres[0],
        (float(centres[0][2]), float(centres[1][2])),
        0.0,
        (th_z[0], th_z[1]),
        (th_y[0], th_y[1]),
        scene.semi_axes,
        axis_cam1,
        math.nan,  # a figure of the pair's rays, not of the truth
    )


def rotation_sensitivity(
    scene: StereoScene,
    angles_deg: Sequence[float] = DEFAULT_ANGLES_DEG,
    axes: Sequence[str] = ("x", "y", "z"),
) -> SensitivityTable:
    """The table: for each axis of camera 2 and each angle, the parameters' change (module docstring).

    ``ValueError`` if the estimator has no solution for the exact images or for a
    perturbed ``R_b`` (e.g. an error so large the rays meet behind a camera).
    """
    shape = spheroid_shape(scene.rotation, scene.semi_axes)
    ellipses = []
    for intr, cam in zip(scene.intrinsics, scene.cameras, strict=True):
        raw = ellipse_from_moments(exact_moments(intr, cam, scene.centre, shape))
        assert raw is not None  # m00 = pi sqrt(det E) > 0 by construction
        ellipses.append(normalise_ellipse(raw, intr.inverse_matrix()))
    base = relative_pose(*scene.cameras)
    calibrated = estimate_spheroid(ellipses[0], ellipses[1], base.rotation, base.translation)
    if calibrated is None:
        raise ValueError("the estimator has no solution for this scene's exact images")
    pose1 = scene.cameras[0]
    rows = []
    for name in axes:
        for angle in angles_deg:
            r_err = _rotation(_AXES[name], math.radians(angle))
            est = estimate_spheroid(ellipses[0], ellipses[1], r_err @ base.rotation, base.translation)
            if est is None:
                raise ValueError(f"no estimate with a {angle} deg error about camera 2's {name} axis")
            rows.append(SensitivityRow(name, float(angle), _errors(est, calibrated, pose1)))
    return SensitivityTable(rows, calibrated, _errors(calibrated, _truth_as_estimate(scene), pose1))


def _rotation(axis: tuple[float, float, float], angle: float) -> Matrix:
    """Rodrigues' rotation by ``angle`` about the unit ``axis``."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)
