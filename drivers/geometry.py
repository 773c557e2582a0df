"""Rig geometry shared by the estimator (runtime) and the simulator (sim_backends).

It lives in ``drivers``, below both: ``sim_backends`` may not import
``runtime``, and the estimator in ``runtime`` must not depend on the simulator.
Conventions (also in ``docs/architecture.md``):

* Camera frame: OpenCV's, x right, y down, z along the optical axis.
* Rig frame: the same axes as a camera with both head axes at zero, origin
  where the rig file puts it (the mock rig: midway between the heads).
* Poses map child to parent coordinates: ``X_parent = R @ X_child + t``.
* Head: ``T_rig<-cam(pan, tilt) = T_rig<-base . Ry(pan) . Rx(-tilt) . T_head<-cam``,
  so positive pan turns the optical axis towards +x (right in the image)
  and positive tilt towards +y (down in the image): the gaze errors of
  ``docs/tracking-math.md`` section 7 map onto (pan, tilt) with no sign flips.
* Euler angles in the rig file: ``R = Rz(rz) . Ry(ry) . Rx(rx)`` (the reference paper's order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Matrix = NDArray[np.float64]


def rot_x(angle: float) -> Matrix:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> Matrix:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> Matrix:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_zyx(rx: float, ry: float, rz: float) -> Matrix:
    """``Rz(rz) @ Ry(ry) @ Rx(rx)``, angles in radians."""
    return rot_z(rz) @ rot_y(ry) @ rot_x(rx)


class Pose(NamedTuple):
    """A rigid transform child -> parent: ``X_parent = rotation @ X_child + translation``."""

    rotation: Matrix
    translation: Matrix

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_euler(cls, position: tuple[float, float, float], rxyz: tuple[float, float, float]) -> Pose:
        return cls(rotation_zyx(*rxyz), np.asarray(position, dtype=float))

    def compose(self, child: Pose) -> Pose:
        """``self . child``: first ``child``, then ``self``."""
        return Pose(self.rotation @ child.rotation, self.rotation @ child.translation + self.translation)

    def inverse(self) -> Pose:
        rt = self.rotation.T
        return Pose(rt, -(rt @ self.translation))

    def apply(self, points: Matrix) -> Matrix:
        """Map points (shape (3,) or (N, 3)) from child to parent coordinates."""
        return points @ self.rotation.T + self.translation


class CameraIntrinsics(NamedTuple):
    """Pinhole intrinsics ``K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` and sensor size."""

    fx: float
    fy: float
    cx: float
    cy: float
    skew: float = 0.0
    width: int = 128
    height: int = 128

    def matrix(self) -> Matrix:
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def inverse_matrix(self) -> Matrix:
        return np.linalg.inv(self.matrix())


@dataclass(frozen=True, eq=False)
class HeadMount:
    """Where a head stands on the rig and where its camera sits on the head."""

    base: Pose  # T_rig<-base
    hand_eye: Pose  # T_head<-cam
    # (base, hand_eye) as 4 x 4 matrices, built once: camera_pose is then two products.
    homogeneous: tuple[Matrix, Matrix] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "homogeneous", (_homogeneous(self.base), _homogeneous(self.hand_eye)))


def _homogeneous(pose: Pose) -> Matrix:
    out = np.eye(4)
    out[:3, :3] = pose.rotation
    out[:3, 3] = pose.translation
    return out


def head_rotation(pan: float, tilt: float) -> Matrix:
    """``Ry(pan) @ Rx(-tilt)``: the head's moving part relative to its base."""
    return _head_h(pan, tilt)[:3, :3]


_IDENTITY4 = np.eye(4)
_IDENTITY4.flags.writeable = False


def _head_h(pan: float, tilt: float) -> Matrix:
    cp, sp = math.cos(pan), math.sin(pan)
    ct, st = math.cos(tilt), math.sin(tilt)
    # Ry(pan) @ Rx(-tilt) written out, in homogeneous form, into a copy of the identity: eight
    # element stores cost half of building the array from nested lists.
    h = _IDENTITY4.copy()
    h[0, 0] = cp
    h[0, 1] = -sp * st
    h[0, 2] = sp * ct
    h[1, 1] = ct
    h[1, 2] = st
    h[2, 0] = -sp
    h[2, 1] = -cp * st
    h[2, 2] = cp * ct
    return h


def camera_matrix(mount: HeadMount, pan: float, tilt: float) -> Matrix:
    """``T_rig<-cam`` as a 4 x 4 matrix: ``base . head(pan, tilt) . hand_eye``."""
    # Two 4 x 4 products on prebuilt factors rather than Pose.compose twice: this
    # runs several times per 1 ms cycle, and each numpy temporary avoided is ~1 us.
    base, hand_eye = mount.homogeneous
    return base @ _head_h(pan, tilt) @ hand_eye


def camera_pose(mount: HeadMount, pan: float, tilt: float) -> Pose:
    """``T_rig<-cam`` for the given head angles (see ``camera_matrix``)."""
    base, hand_eye = mount.homogeneous
    t = base @ _head_h(pan, tilt) @ hand_eye  # camera_matrix, inlined: one call fewer in the hot path
    return Pose(t[:3, :3], t[:3, 3])


def relative_pose(cam1: Pose, cam2: Pose) -> Pose:
    """``(R_b, T_b)`` with ``X2 = R_b X1 + T_b`` from two ``T_rig<-cam`` poses."""
    r2t = cam2.rotation.T
    return Pose(r2t @ cam1.rotation, r2t @ (cam1.translation - cam2.translation))


def look_at_angles(mount: HeadMount, target_rig: Matrix) -> tuple[float, float]:
    """Head angles that put ``target_rig`` on the optical axis (hand-eye rotation ignored).

    Used to start a simulated run with the target in view and by tests; the
    closed loop itself steers by image error.
    """
    d = mount.base.inverse().apply(np.asarray(target_rig, dtype=float)) - mount.hand_eye.translation
    pan = math.atan2(d[0], d[2])
    tilt = math.atan2(d[1], math.hypot(d[0], d[2]))
    return pan, tilt


def gaze_offset_px(
    pose: Pose, k: CameraIntrinsics, point: tuple[float, float, float]
) -> tuple[float, float] | None:
    """Where ``point`` (rig frame) images, in pixels from the principal point of a camera at
    ``pose`` with intrinsics ``k``: the gaze error when ``point`` is the target's centre.  None
    when it is behind the camera."""
    # Plain floats: a dozen numpy calls on 3-vectors would cost more than the rest of this.
    tx, ty, tz = pose.translation.tolist()
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = pose.rotation.tolist()
    dx, dy, dz = point[0] - tx, point[1] - ty, point[2] - tz
    # the point in the camera frame, R^T (p - t)
    x = r00 * dx + r10 * dy + r20 * dz
    y = r01 * dx + r11 * dy + r21 * dz
    z = r02 * dx + r12 * dy + r22 * dz
    if z <= 0.0:
        return None
    return (k.fx * x + k.skew * y) / z, k.fy * y / z
