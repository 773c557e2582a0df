"""Where to look from next: rank candidate head poses by the predicted error-ellipsoid volume.

Kinoshita ("3D accuracy improvement from an image evaluation and viewpoint
dependency") re-estimates 3D points with their full covariance when a new view
comes and moves the camera to the viewpoint that minimises the error-ellipsoid
volume.  Here the unknown is the target, with the minimal state

    s = (P (3, rig frame), axis (2: tangent-plane coordinates), a_s, b_s)     (:data:`STATE`)

whose covariance follows from a two-view estimate's (:func:`target_state`).  A
new view from camera pose ``T_rig<-cam`` measures the normalised ellipse
``z = (x, y, F00, F01, F11)`` (centre and shape matrix: defined for a round image
too) with the weak-perspective model of ``runtime.tracking.spheroid``:

    C = R^T (P - t),  (x, y) = (C_x, C_y) / C_z,  F = S_c[:2, :2] / C_z^2,
    S_c = b_s^2 I + (a_s^2 - b_s^2) d d^T,  d = R^T axis,

with Jacobian ``H = dz/ds`` (analytic) and noise ``R`` from the moment-covariance
model (``runtime.tracking.uncertainty``) at the predicted image's moments.  New
views are fused in information form,

    Sigma_new^-1 = Sigma^-1 + sum_views H^T R^-1 H,

and the candidates ranked by the ``sigma``-ellipsoid volume of ``Sigma_new``'s
position block (smallest first; ties keep the candidates' order).  A candidate
in which the predicted image (grown by the self-window) leaves a camera's frame,
or the target is behind it, measures nothing reliable and is left out.

On pan-tilt heads whose camera centre sits on the pan and tilt axes (the mock
rig: no hand-eye offset) turning a head does not change the direction it sees
the target from, only where the target lands in the image; the differences
between candidates then come from that alone (off-axis the image is larger and
a pixel subtends less), and are modest.  Kinoshita's 2-3x between viewpoints
needs cameras that translate: a hand-eye offset, or a moving base.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from drivers.geometry import CameraIntrinsics, HeadMount, Pose, camera_pose
from runtime.tracking.uncertainty import (
    EstimateCovariance,
    PixelNoise,
    moment_covariance,
    normalised_shape_jacobian,
)

__all__ = [
    "STATE",
    "TargetState",
    "ViewCandidate",
    "ViewPrediction",
    "Viewpoint",
    "grid_viewpoints",
    "predict_view",
    "rank_next_views",
    "target_state",
    "view_information",
]

Matrix = NDArray[np.float64]

#: The state's coordinates: position (rig frame, m), the axis' tangent-plane coordinates (rad), a_s, b_s (m).
STATE = ("x", "y", "z", "axis_1", "axis_2", "a_s", "b_s")


class TargetState(NamedTuple):
    """The target's estimate in the minimal state :data:`STATE`, rig frame."""

    position: Matrix  # (3,), m
    axis: Matrix  # (3,), unit (sign meaningless)
    tangents: Matrix  # 3 x 2, orthonormal, perpendicular to axis: axis_1, axis_2 perturb along them
    semi_axes: tuple[float, float]  # (a_s, b_s), m
    covariance: Matrix  # 7 x 7 in STATE order


class Viewpoint(NamedTuple):
    """One head at one pose."""

    view: int  # 0 or 1: the rig's first or second view (camera 1 or 2 of the estimate)
    pan: float  # rad
    tilt: float  # rad
    camera: Pose  # T_rig<-cam at (pan, tilt)


class ViewCandidate(NamedTuple):
    """A set of new views (one per head that looks) and the covariance after fusing them."""

    viewpoints: tuple[Viewpoint, ...]
    volume: float  # sigma-ellipsoid volume of the fused position covariance, m^3
    position_covariance: Matrix  # 3 x 3, rig frame, m^2
    covariance: Matrix  # 7 x 7, STATE order


def target_state(cov: EstimateCovariance, pose1: Pose) -> TargetState:
    """The estimate of ``cov`` (``estimate_covariance``'s result) as a :class:`TargetState`.

    The axis is ``(cos th_z1 cos th_y1, sin th_z1 cos th_y1, -sin th_y1)`` in camera 1;
    its tangents are ``d axis / d th_y1`` and ``axis x`` that, turned into the rig frame
    by ``pose1`` (``T_rig<-cam1``).  ``ValueError`` when the covariance has NaN (the
    estimator clamped ``a_s``) or the axis lies along camera 1's optical axis.
    """
    if not np.all(np.isfinite(cov.parameters)):
        raise ValueError("the estimate's covariance is not finite (a_s was clamped to 0)")
    est = cov.estimate
    rot = pose1.rotation
    th_z, th_y = est.theta_z[0], est.theta_y[0]
    cz, sz, cy, sy = math.cos(th_z), math.sin(th_z), math.cos(th_y), math.sin(th_y)
    if abs(cy) < 1e-9:
        raise ValueError("the axis lies along camera 1's optical axis: theta_z is undefined")
    axis = rot @ np.array([cz * cy, sz * cy, -sy])
    d_theta_z = rot @ np.array([-sz * cy, cz * cy, 0.0])
    d_theta_y = rot @ np.array([-cz * sy, -sz * sy, -cy])  # unit, perpendicular to axis
    t1 = d_theta_y
    t2 = np.cross(axis, t1)
    # s = G p, p the estimate's PARAMETERS: position (0-2), theta_z1 (5), theta_y1 (7), a_s (9), b_s (10).
    g = np.zeros((7, 11))
    g[:3, :3] = rot
    for row, t in ((3, t1), (4, t2)):
        g[row, 5] = t @ d_theta_z
        g[row, 7] = t @ d_theta_y
    g[5, 9] = g[6, 10] = 1.0
    return TargetState(
        pose1.apply(est.position_cam1),
        axis,
        np.stack([t1, t2], axis=1),
        est.semi_axes,
        g @ cov.parameters @ g.T,
    )


class ViewPrediction(NamedTuple):
    """The predicted measurement of one view."""

    z: Matrix  # (x, y, F00, F01, F11): normalised centroid and shape matrix
    jacobian: Matrix  # 5 x 7: dz / d(STATE)
    moments: tuple[float, float, float, float, float, float]  # the predicted image's raw moments, pixels


def predict_view(
    state: TargetState, camera: Pose, intrinsics: CameraIntrinsics, dilation_px: int
) -> ViewPrediction | None:
    """The weak-perspective image of ``state`` from ``camera`` (``T_rig<-cam``), or None if it sees nothing.

    None when the target is behind the camera or its predicted image, grown by
    ``dilation_px``, does not lie wholly inside the frame.
    """
    rt = camera.rotation.T
    c = rt @ (state.position - camera.translation)
    if not c[2] > 0.0:
        return None
    inv_z = 1.0 / c[2]
    x, y = c[0] * inv_z, c[1] * inv_z
    a_s, b_s = state.semi_axes
    d = rt @ state.axis
    spread = a_s * a_s - b_s * b_s
    s_c = b_s * b_s * np.eye(3) + spread * np.outer(d, d)
    scale = inv_z * inv_z
    f = s_c[:2, :2] * scale
    k = intrinsics.matrix()
    a = k[:2, :2]
    centre = a @ (x, y) + k[:2, 2]
    e = a @ f @ a.T
    half = np.sqrt(np.diag(e)) + dilation_px
    low, high = centre - half, centre + half
    if low[0] < 0.0 or low[1] < 0.0 or high[0] > intrinsics.width - 1 or high[1] > intrinsics.height - 1:
        return None
    m00 = math.pi * math.sqrt(np.linalg.det(e))
    u, v = centre
    mu = 0.25 * m00 * e
    moments = (m00, m00 * u, m00 * v, mu[0, 0] + m00 * u * u, mu[0, 1] + m00 * u * v, mu[1, 1] + m00 * v * v)
    # H, rows (x, y, F00, F01, F11), columns STATE.
    h = np.zeros((5, 7))
    h[0, :3] = (rt[0] - x * rt[2]) * inv_z
    h[1, :3] = (rt[1] - y * rt[2]) * inv_z
    for row, value in enumerate((f[0, 0], f[0, 1], f[1, 1]), start=2):
        h[row, :3] = -2.0 * value * inv_z * rt[2]  # F ~ 1 / C_z^2
    for col, t in enumerate((rt @ state.tangents).T, start=3):
        ds = spread * (np.outer(t, d) + np.outer(d, t))
        h[2:, col] = (ds[0, 0] * scale, ds[0, 1] * scale, ds[1, 1] * scale)
    dd = np.outer(d, d)
    h[2:, 5] = (2.0 * a_s * scale) * np.array((dd[0, 0], dd[0, 1], dd[1, 1]))
    h[2:, 6] = (2.0 * b_s * scale) * np.array((1.0 - dd[0, 0], -dd[0, 1], 1.0 - dd[1, 1]))
    return ViewPrediction(np.array((x, y, f[0, 0], f[0, 1], f[1, 1])), h, moments)


def view_information(
    state: TargetState,
    camera: Pose,
    intrinsics: CameraIntrinsics,
    noise: PixelNoise,
    dilation_px: int,
) -> Matrix | None:
    """``H^T R^-1 H`` (7 x 7) of one new view from ``camera``, or None if it sees nothing (``predict_view``).

    ``R``: the moment covariance model at the predicted image's moments, carried to
    ``(x, y, F)`` by ``normalised_shape_jacobian``.
    """
    pred = predict_view(state, camera, intrinsics, dilation_px)
    if pred is None:
        return None
    cov_m = moment_covariance(
        pred.moments, noise, dilation_px=dilation_px, width=intrinsics.width, height=intrinsics.height
    )
    jn = normalised_shape_jacobian(pred.moments, intrinsics.inverse_matrix())
    r = jn @ cov_m @ jn.T
    h = pred.jacobian
    return h.T @ np.linalg.solve(r, h)


def grid_viewpoints(
    view: int,
    mount: HeadMount,
    centre: tuple[float, float],
    span: float,
    step: float,
    limits: tuple[tuple[float, float], tuple[float, float]] | None = None,
) -> list[Viewpoint]:
    """A pan x tilt grid ``centre +- span`` (rad) in steps of ``step`` (rad), inside ``limits``.

    ``limits``: ``((pan_min, pan_max), (tilt_min, tilt_max))``, or None for no limits.
    ``ValueError`` for a step that is not positive or a negative span.
    """
    if not step > 0.0 or not span >= 0.0:
        raise ValueError(f"a grid needs step > 0 and span >= 0, got step {step}, span {span}")
    count = math.floor(span / step + 1e-9)
    offsets = [i * step for i in range(-count, count + 1)]
    points = []
    for dp in offsets:
        for dt in offsets:
            pan, tilt = centre[0] + dp, centre[1] + dt
            if limits is not None:
                (p0, p1), (t0, t1) = limits
                if not (p0 <= pan <= p1 and t0 <= tilt <= t1):
                    continue
            points.append(Viewpoint(view, pan, tilt, camera_pose(mount, pan, tilt)))
    return points


def rank_next_views(
    state: TargetState,
    candidates: Sequence[Sequence[Viewpoint]],
    intrinsics: Sequence[CameraIntrinsics],
    noise: PixelNoise,
    dilation_px: int,
    *,
    sigma: float = 3.0,
) -> list[ViewCandidate]:
    """The candidates that see the target, best (smallest fused position volume) first.

    Each candidate is the set of viewpoints whose frames are fused (e.g. both heads at
    new poses, or one head moved and the other where it is); ``intrinsics[view]`` is
    the camera of ``Viewpoint.view``.  Deterministic: a stable sort on the volume.
    ``ValueError`` when ``state.covariance`` is singular.
    """
    try:
        prior = np.linalg.inv(state.covariance)
    except np.linalg.LinAlgError:
        raise ValueError("the state covariance is singular: no prior to fuse with") from None
    cache: dict[tuple[int, float, float], Matrix | None] = {}
    kept: list[tuple[tuple[Viewpoint, ...], Matrix]] = []
    for candidate in candidates:
        info = prior.copy()
        for vp in candidate:
            key = (vp.view, vp.pan, vp.tilt)
            if key not in cache:
                cache[key] = view_information(state, vp.camera, intrinsics[vp.view], noise, dilation_px)
            part = cache[key]
            if part is None:
                break
            info += part
        else:
            kept.append((tuple(candidate), info))
    if not kept:
        return []
    fused = np.linalg.inv(np.stack([info for _, info in kept]))
    # The 3-D ellipsoid volume (as ellipsoid_volume), batched: 4/3 pi sigma^3 sqrt(det).
    volumes = (4.0 / 3.0 * math.pi * sigma**3) * np.sqrt(np.linalg.det(fused[:, :3, :3]))
    ranked = [
        ViewCandidate(vps, float(volume), cov[:3, :3], cov)
        for (vps, _), volume, cov in zip(kept, volumes, fused, strict=True)
    ]
    ranked.sort(key=lambda c: c.volume)
    return ranked
