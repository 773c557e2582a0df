"""The relative pose of two calibrated cameras from simultaneous views: ``cv2.stereoCalibrate``.

Each camera's intrinsics are held fixed (``CALIB_FIX_INTRINSIC``): they come
from each camera's own intrinsics calibration, which sees the board over the
whole image, while the common views of a converging pair cover less of it.
The result is camera 2's pose from camera 1, ``X2 = R X1 + t``, at the head
angles the views were taken at (``head_angles_rad``, when known).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2
import numpy as np

from drivers.errors import ConfigurationError
from drivers.geometry import Pose
from runtime.calibration.calibration_file import Calibration
from runtime.calibration.outliers import fit_dropping_outliers
from runtime.calibration.quality import QualityLimits, check_views, enforce, opencv_refusal
from runtime.calibration.targets import MIN_CHARUCO_CORNERS, Detection

# stereoCalibrate with fixed intrinsics fits 6 numbers; 2 views are its minimum for the refit loop.
_MIN_VIEWS_TO_FIT = 2


def common_corners(
    first: Detection | None, second: Detection | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(object points, image points 1, image points 2)`` of the corners both views saw, or None."""
    if first is None or second is None:
        return None
    shared, i1, i2 = np.intersect1d(first.ids, second.ids, assume_unique=True, return_indices=True)
    if len(shared) < MIN_CHARUCO_CORNERS:
        return None
    return first.object_points[i1], first.image_points[i1], second.image_points[i2]


def calibrate_stereo(
    pairs: Sequence[tuple[Detection | None, Detection | None]],
    camera_1: Calibration,
    camera_2: Calibration,
    *,
    head_angles_rad: tuple[tuple[float, float], tuple[float, float]] | None = None,
    limits: QualityLimits | None = None,
) -> Calibration:
    """A ``stereo`` calibration from the target's corners in each pair of images (None: not found).

    ``camera_1`` and ``camera_2`` are calibrations carrying intrinsics (kind
    ``intrinsics`` or ``hand-eye``).  Raises ``CalibrationRejected`` when the
    pairs are too few or the fit is too poor.
    """
    limits = QualityLimits() if limits is None else limits
    for cam in (camera_1, camera_2):
        if cam.intrinsics is None or cam.distortion is None:
            raise ConfigurationError(f"a {cam.kind} calibration has no intrinsics to calibrate stereo with")
    views = [c for c in (common_corners(a, b) for a, b in pairs) if c is not None]
    check_views(
        "stereo", len(views), limits, f"target found by both cameras in {len(views)} of {len(pairs)} pairs"
    )
    k1, d1 = camera_1.camera_matrix(), camera_1.distortion_array()
    k2, d2 = camera_2.camera_matrix(), camera_2.distortion_array()
    size = (camera_1.intrinsics.width, camera_1.intrinsics.height)

    def fit(indices: list[int]) -> tuple[tuple, np.ndarray]:
        obj = [views[i][0].astype(np.float32) for i in indices]
        img1 = [views[i][1].astype(np.float32) for i in indices]
        img2 = [views[i][2].astype(np.float32) for i in indices]
        rms, *_, r, t, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
            obj, img1, img2, k1, d1, k2, d2, size, None, None, flags=cv2.CALIB_FIX_INTRINSIC
        )
        # Per view, the RMS over both images.
        return (rms, r, t), np.sqrt(np.mean(np.square(per_view), axis=1))

    try:
        (rms, r, t), used = fit_dropping_outliers(fit, len(views), _MIN_VIEWS_TO_FIT)
        sigma = _bootstrap_sigma(fit, list(used), np.asarray(r), np.asarray(t).ravel())
    except cv2.error as err:
        raise opencv_refusal(err) from None
    cal = Calibration(
        kind="stereo",
        views=len(used),
        rms_reprojection_px=float(rms),
        intrinsics=camera_1.intrinsics,
        distortion=camera_1.distortion,
        intrinsics_2=camera_2.intrinsics,
        distortion_2=camera_2.distortion,
        stereo=Pose(np.asarray(r, dtype=np.float64), np.asarray(t, dtype=np.float64).ravel()),
        stereo_sigma=sigma,
        head_angles_rad=head_angles_rad,
    )
    enforce(cal, limits)
    return cal


#: Resamples of the pairs for the pose's standard deviations (``_bootstrap_sigma``); seeded, so a
#: calibration is reproducible.
BOOTSTRAP_SAMPLES = 24


def _bootstrap_sigma(
    fit: Callable[[list[int]], tuple[tuple, np.ndarray]], used: list[int], r: np.ndarray, t: np.ndarray
) -> dict[str, float]:
    """1-sigma of the relative pose, by refitting on pairs drawn with replacement.

    The rotation's as the rotation vector of ``R_boot R^T`` (camera 2's frame), the
    translation's per axis.  The intrinsics are held fixed, as in the fit itself: their own
    sigma is in the intrinsics files, which the tracker propagates separately.
    """
    rng = np.random.default_rng(0)
    rotations, translations = [], []
    for _ in range(BOOTSTRAP_SAMPLES):
        sample = [used[i] for i in rng.integers(0, len(used), size=len(used))]
        (_, r_boot, t_boot), _ = fit(sample)
        rotations.append(cv2.Rodrigues(np.asarray(r_boot) @ r.T)[0].ravel())
        translations.append(np.asarray(t_boot).ravel() - t)
    rot_sd, t_sd = np.std(rotations, axis=0, ddof=1), np.std(translations, axis=0, ddof=1)
    return {
        "rx": float(rot_sd[0]),
        "ry": float(rot_sd[1]),
        "rz": float(rot_sd[2]),
        "tx": float(t_sd[0]),
        "ty": float(t_sd[1]),
        "tz": float(t_sd[2]),
    }
