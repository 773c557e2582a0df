"""Camera intrinsics from views of a planar target: Zhang's method, ``cv2.calibrateCamera``.

OpenCV does not estimate skew: it comes out 0.  The distortion model is a
choice (``DISTORTION_MODELS``); the default ``k1k2`` (two radial terms, no
tangential, k3 fixed at 0) suits the narrow field of view of the CPV cameras:
on the mock rig, freeing p1, p2 moves the principal point by up to 2.5 px
(they trade off against it), and k3 is not observable at +-18 deg.  The
coefficients are always written as five, ``k1 k2 p1 p2 k3``.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from drivers.geometry import CameraIntrinsics
from runtime.calibration.calibration_file import Calibration
from runtime.calibration.distortion import DEFAULT_DISTORTION, DISTORTION_MODEL_NAMES
from runtime.calibration.outliers import fit_dropping_outliers
from runtime.calibration.quality import FEWEST_VIEWS, QualityLimits, check_views, enforce, opencv_refusal
from runtime.calibration.targets import Detection

_FIX_ALL = cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
# Each model's calibrateCamera flags, in the order of its names (kept beside the CLI's arguments,
# which list them without loading OpenCV).
DISTORTION_MODELS = dict(
    zip(
        DISTORTION_MODEL_NAMES,
        (
            _FIX_ALL,
            cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
            cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
            cv2.CALIB_FIX_K3,
            0,
        ),
        strict=True,
    )
)
# Zhang's method itself needs 3 views; the refit never drops below that.
_MIN_VIEWS_TO_FIT = FEWEST_VIEWS["intrinsics"]


def usable(detections: Sequence[Detection | None]) -> tuple[list[Detection], str]:
    """The views where the target was found, and a note saying how many of how many."""
    found = [d for d in detections if d is not None]
    return found, f"target found in {len(found)} of {len(detections)} images"


def calibrate_intrinsics(
    detections: Sequence[Detection | None],
    image_size: tuple[int, int],
    *,
    distortion: str = DEFAULT_DISTORTION,
    limits: QualityLimits | None = None,
) -> Calibration:
    """An ``intrinsics`` calibration from the target's corners in each image (None: not found).

    ``image_size`` is ``(width, height)``.  Raises ``CalibrationRejected`` when the
    views are too few or the fit is too poor (``quality``).
    """
    limits = QualityLimits() if limits is None else limits
    if distortion not in DISTORTION_MODELS:
        raise ValueError(f"distortion model {distortion!r}: one of {', '.join(DISTORTION_MODELS)}")
    views, note = usable(detections)
    check_views("intrinsics", len(views), limits, note)
    flags = DISTORTION_MODELS[distortion]
    width, height = image_size

    def fit(indices: list[int]) -> tuple[tuple, Sequence[float]]:
        obj = [views[i].object_points.astype(np.float32) for i in indices]
        img = [views[i].image_points.astype(np.float32) for i in indices]
        rms, k, d, _, _, sigma, _, per_view = cv2.calibrateCameraExtended(
            obj, img, (width, height), None, None, flags=flags
        )
        return (rms, k, d, sigma), per_view.ravel()

    try:
        (rms, k, d, sigma), used = fit_dropping_outliers(fit, len(views), _MIN_VIEWS_TO_FIT)
    except cv2.error as err:
        raise opencv_refusal(err) from None
    coefficients = np.zeros(5)
    coefficients[: min(5, d.size)] = d.ravel()[:5]
    sigma = sigma.ravel()
    cal = Calibration(
        kind="intrinsics",
        views=len(used),
        rms_reprojection_px=float(rms),
        intrinsics=CameraIntrinsics(
            float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), 0.0, width, height
        ),
        distortion=tuple(float(c) for c in coefficients),
        intrinsics_sigma={name: float(sigma[i]) for i, name in enumerate(("fx", "fy", "cx", "cy"))},
    )
    enforce(cal, limits)
    return cal
