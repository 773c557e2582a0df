"""The geometry the tracker believes: the rig file's numbers, or the calibration files it references.

A rig file states each camera's intrinsics and mount as numbers; for the mock rig those are
the simulated world's truth.  When the rig file references calibration files the tracker
uses those instead, while the devices (and the simulator's truth) keep the numbers:

* ``[view.camera] calibration``: an intrinsics (or stereo) file; its camera matrix replaces
  fx, fy, cx, cy, skew.  Its sensor size must equal the rig's.
* ``[view.mount] hand_eye_calibration``: a hand-eye file; its ``T_head<-cam`` replaces
  camera_position_m / camera_rotation_rad.
* ``stereo_calibration`` (top level): a stereo file ``X2 = R X1 + t`` taken at head angles
  ``(theta_1, theta_2)``.  Camera 1 stays where its mount puts it; head 2's base becomes

      T_rig<-base2 = T_rig<-cam1(theta_1) . T_cam1<-cam2 . (H(theta_2) . T_head2<-cam2)^-1

  so that at those head angles camera 2 sits exactly where the calibration saw it.
  A file without head angles is taken at (0, 0) for both heads.

``calibration_sigma`` gathers the files' own 1-sigma (intrinsics, stereo pose), which the
tracker adds to every covariance (``runtime.tracking.calibration_uncertainty``).

Lens distortion is not modelled by the tracker (the moments are of the distorted image);
a file whose distortion would move an image point by more than ``MAX_DISTORTION_PX`` at
the sensor's corner is refused, so a badly distorted lens cannot pass silently.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from drivers.errors import ConfigurationError
from drivers.geometry import CameraIntrinsics, HeadMount, Pose, camera_matrix, head_rotation
from runtime.calibration.calibration_file import Calibration, load_calibration

if TYPE_CHECKING:
    from runtime.config import RigConfig, ViewSettings
    from runtime.tracking.calibration_uncertainty import CalibrationSigma

#: A lens whose distortion moves the sensor's corner by more than this is refused (module docstring), px.
MAX_DISTORTION_PX = 1.0


class ViewGeometry(NamedTuple):
    """What the tracker takes one view's camera and mount to be."""

    intrinsics: CameraIntrinsics
    mount: HeadMount


def _corner_shift_px(intrinsics: CameraIntrinsics, distortion: tuple[float, ...]) -> float:
    """How far OpenCV's distortion model moves the sensor corner farthest from the principal point."""
    k1, k2, p1, p2, k3 = (list(distortion) + [0.0] * 5)[:5]
    corners = [(0.0, 0.0), (intrinsics.width - 1.0, 0.0), (0.0, intrinsics.height - 1.0)]
    corners.append((intrinsics.width - 1.0, intrinsics.height - 1.0))
    worst = 0.0
    for u, v in corners:
        x, y = (u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy
        r2 = x * x + y * y
        radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2**3
        dx = x * (radial - 1.0) + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = y * (radial - 1.0) + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        worst = max(worst, math.hypot(dx * intrinsics.fx, dy * intrinsics.fy))
    return worst


def _calibrated_intrinsics(view: ViewSettings) -> CameraIntrinsics:
    nominal = view.camera.intrinsics()
    path = view.camera.calibration
    if not path:
        return nominal
    cal = load_calibration(path, kinds=("intrinsics", "stereo"))
    intrinsics = cal.intrinsics
    assert intrinsics is not None  # both kinds carry camera 1's intrinsics
    if (intrinsics.width, intrinsics.height) != (nominal.width, nominal.height):
        raise ConfigurationError(
            f"{path}: calibrated for a {intrinsics.width} x {intrinsics.height} sensor,"
            f" view {view.name} has {nominal.width} x {nominal.height}"
        )
    if (
        cal.distortion is not None
        and (shift := _corner_shift_px(intrinsics, cal.distortion)) > MAX_DISTORTION_PX
    ):
        raise ConfigurationError(
            f"{path}: its lens distortion moves the sensor corner by {shift:.1f} px; the tracker does"
            f" not undistort (at most {MAX_DISTORTION_PX} px)"
        )
    return intrinsics


def _calibrated_mount(view: ViewSettings) -> HeadMount:
    nominal = view.mount.mount()
    path = view.mount.hand_eye_calibration
    if not path:
        return nominal
    cal = load_calibration(path, kinds=("hand-eye",))
    assert cal.hand_eye is not None
    return HeadMount(nominal.base, cal.hand_eye)


def _base_from_stereo(cal: Calibration, mount1: HeadMount, mount2: HeadMount) -> Pose:
    """Head 2's base that puts camera 2 where the stereo calibration saw it (module docstring)."""
    assert cal.stereo is not None
    (pan1, tilt1), (pan2, tilt2) = cal.head_angles_rad or ((0.0, 0.0), (0.0, 0.0))
    cam1 = camera_matrix(mount1, pan1, tilt1)
    cam2_from_cam1 = np.eye(4)
    cam2_from_cam1[:3, :3], cam2_from_cam1[:3, 3] = cal.stereo.rotation, cal.stereo.translation
    head_to_cam2 = np.eye(4)
    head_to_cam2[:3, :3] = head_rotation(pan2, tilt2)
    base2 = cam1 @ np.linalg.inv(cam2_from_cam1) @ np.linalg.inv(head_to_cam2 @ mount2.homogeneous[1])
    return Pose(base2[:3, :3], base2[:3, 3])


def tracking_geometry(rig: RigConfig) -> tuple[ViewGeometry, ViewGeometry]:
    """Both views' geometry as the tracker uses it; ``ConfigurationError`` (one line, naming the
    file) for a missing, malformed or mismatched calibration file."""
    first, second = rig.view
    mounts = [_calibrated_mount(first), _calibrated_mount(second)]
    if rig.stereo_calibration:
        cal = load_calibration(rig.stereo_calibration, kinds=("stereo",))
        mounts[1] = HeadMount(_base_from_stereo(cal, mounts[0], mounts[1]), mounts[1].hand_eye)
    return (
        ViewGeometry(_calibrated_intrinsics(first), mounts[0]),
        ViewGeometry(_calibrated_intrinsics(second), mounts[1]),
    )


def calibration_sigma(rig: RigConfig) -> CalibrationSigma:
    """The 1-sigma of what the rig's calibration files calibrated (``intrinsics_sigma`` of each
    view's intrinsics file, ``stereo_sigma`` of the stereo file); None entries where a value
    comes from the rig file's numbers, which carry no sigma."""
    intrinsics = []
    for view in rig.view:
        path = view.camera.calibration
        intrinsics.append(load_calibration(path).intrinsics_sigma if path else None)
    stereo = load_calibration(rig.stereo_calibration).stereo_sigma if rig.stereo_calibration else None
    # Imported here: the uncertainty propagation compiles numba kernels, which loading and
    # checking a rig file (runtime.config imports this module) has no use for.
    from runtime.tracking.calibration_uncertainty import CalibrationSigma

    return CalibrationSigma((intrinsics[0], intrinsics[1]), stereo)


def resolve_path(path: str, base_dir: Path | None) -> str:
    """``path`` relative to ``base_dir`` (the rig file's folder) unless absolute or empty."""
    if not path or base_dir is None or Path(path).is_absolute():
        return path
    return str(base_dir / path)
