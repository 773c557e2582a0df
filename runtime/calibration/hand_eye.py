"""Where a camera sits on its pan-tilt head: ``cv2.calibrateHandEye`` from a sweep of head poses.

The "gripper" is the head's moving part; its pose in the head's base frame
comes from the encoder angles alone, ``T_base<-head = (Ry(pan) Rx(-tilt), 0)``
(``drivers.geometry.head_rotation``: the two axes meet at the head's
origin).  The "target" is the board, standing still, whose pose in each view
``T_cam<-board`` comes from ``cv2.solvePnP`` with the camera's intrinsics.
The result is ``T_head<-cam`` (``X_head = R X_cam + t``), the rig file's
camera mount.

AX = XB stays solvable with the gripper never translating: the translation
rows read ``(R_A - I) t_X = R_X t_B``, of full rank once the rotations have two
different axes, which ``quality.check_motion`` demands.

Each of OpenCV's five methods is tried and the one whose model reprojects
the corners best starts a Levenberg-Marquardt refinement of ``X`` and of the
board's pose in the base frame ``B`` on every corner of every view, with
``T_cam<-board,k = X^-1 H_k^-1 B``.  The RMS of that model over all corners is
the calibration's ``rms_reprojection_px``: it measures the whole head model,
so a wrong angle file or a board that moved shows up in it.  Measured on the
mock rig with its true intrinsics: on 12 poses of +-0.1 rad the closed forms
alone left 1.4 deg and 3 mm; refined, 20 poses of +-0.14 rad leave <= 0.18 deg
and <= 1.5 mm over 6 seeds.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import cv2
import numpy as np

from drivers.errors import ConfigurationError
from drivers.geometry import Pose, head_rotation
from runtime.calibration.board_pose import board_pose, project
from runtime.calibration.calibration_file import Calibration
from runtime.calibration.outliers import fit_dropping_outliers
from runtime.calibration.quality import (
    FEWEST_VIEWS,
    CalibrationRejected,
    QualityLimits,
    check_motion,
    check_views,
    enforce,
    opencv_refusal,
)
from runtime.calibration.targets import Detection

METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
_LM_ITERATIONS = 30
_JACOBIAN_STEP = 1e-7  # rad and m: forward differences on a well-scaled problem
# Three poses give two motions, the least calibrateHandEye solves; the refit never drops below.
_MIN_VIEWS_TO_FIT = FEWEST_VIEWS["hand-eye"]


def _mean_rotation(rotations: Sequence[np.ndarray]) -> np.ndarray:
    """The rotation nearest (Frobenius) to the mean of ``rotations``."""
    u, _, vt = np.linalg.svd(np.sum(rotations, axis=0))
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return r


def board_in_base(hand_eye: Pose, heads: Sequence[Pose], boards: Sequence[Pose]) -> Pose:
    """``T_base<-board`` averaged over the views: ``H_k . X . T_cam<-board,k``."""
    in_base = [h.compose(hand_eye).compose(b) for h, b in zip(heads, boards, strict=True)]
    return Pose(
        _mean_rotation([p.rotation for p in in_base]), np.mean([p.translation for p in in_base], axis=0)
    )


@contextmanager
def _opencv_quiet() -> Iterator[None]:
    """Silence OpenCV's own log while a method that may fail is tried (the failure is handled)."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


def _solve(
    heads: Sequence[Pose], boards: Sequence[Pose], method: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(R, t)`` of ``T_head<-cam`` by one method, or None where it fails (Tsai refuses small motions)."""
    try:
        with _opencv_quiet():
            r, t = cv2.calibrateHandEye(
                [h.rotation for h in heads],
                [h.translation.reshape(3, 1) for h in heads],
                [b.rotation for b in boards],
                [b.translation.reshape(3, 1) for b in boards],
                method=method,
            )
    except cv2.error:
        return None
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))) or abs(np.linalg.det(r) - 1.0) > 1e-3:
        return None
    if np.array_equal(r, np.eye(3)) and not np.any(t):
        return None  # OpenCV 5's Tsai logs "not enough informative motions" and returns exactly (I, 0)
    return r, t


def _residuals(
    hand_eye: Pose,
    board: Pose,
    detections: Sequence[Detection],
    heads: Sequence[Pose],
    k: np.ndarray,
    d: np.ndarray,
) -> list[np.ndarray]:
    """Per view, the (u, v) reprojection residuals of the model ``T_cam<-board = X^-1 H_k^-1 B``."""
    eye = hand_eye.inverse()
    return [
        (project(det.object_points, eye.compose(h.inverse()).compose(board), k, d) - det.image_points).ravel()
        for det, h in zip(detections, heads, strict=True)
    ]


def _rms_px(residual: np.ndarray) -> float:
    """RMS reprojection error (px, per corner) of interleaved (u, v) residuals."""
    return float(np.sqrt(2.0 * np.mean(np.square(residual))))


def _closed_form(
    detections: Sequence[Detection],
    heads: Sequence[Pose],
    boards: Sequence[Pose],
    k: np.ndarray,
    d: np.ndarray,
) -> tuple[Pose, Pose]:
    """``(X, B)`` of the OpenCV method whose model reprojects best."""
    best: tuple[float, Pose, Pose] | None = None
    for method in METHODS.values():
        solved = _solve(heads, boards, method)
        if solved is None:
            continue
        hand_eye = Pose(_mean_rotation([solved[0]]), solved[1].ravel())
        board = board_in_base(hand_eye, heads, boards)
        cost = float(np.sum(np.square(np.concatenate(_residuals(hand_eye, board, detections, heads, k, d)))))
        if best is None or cost < best[0]:
            best = (cost, hand_eye, board)
    if best is None:
        raise CalibrationRejected(
            "refused: no hand-eye method solved the sweep (motions too small or about one axis)"
        )
    return best[1], best[2]


def _perturbed(pose: Pose, delta: np.ndarray) -> Pose:
    """``pose`` moved by ``delta`` = (rotation vector applied on the left, translation), 6 numbers."""
    return Pose(cv2.Rodrigues(delta[:3])[0] @ pose.rotation, pose.translation + delta[3:])


def refine(
    hand_eye: Pose,
    board: Pose,
    detections: Sequence[Detection],
    heads: Sequence[Pose],
    k: np.ndarray,
    d: np.ndarray,
) -> tuple[Pose, Pose]:
    """``(X, B)`` refined jointly on the reprojection error of every corner (Levenberg-Marquardt).

    The closed-form methods fit the per-view PnP poses, whose rotation and
    translation errors are correlated (strongly so at 128 px and a narrow field
    of view); with the sweep's small motions that leaves ~1 deg in X.  Fitting
    the corners themselves, with the board held still, removes most of it.
    """

    def residual(x: Pose, b: Pose) -> np.ndarray:
        return np.concatenate(_residuals(x, b, detections, heads, k, d))

    r = residual(hand_eye, board)
    cost, damping = float(r @ r), 1e-3
    for _ in range(_LM_ITERATIONS):
        jacobian = np.empty((r.size, 12))
        for j in range(12):
            step = np.zeros(12)
            step[j] = _JACOBIAN_STEP
            jacobian[:, j] = (
                residual(_perturbed(hand_eye, step[:6]), _perturbed(board, step[6:])) - r
            ) / _JACOBIAN_STEP
        normal = jacobian.T @ jacobian
        gradient = jacobian.T @ r
        while True:
            delta = np.linalg.solve(normal + damping * np.diag(np.diag(normal)), -gradient)
            trial_x, trial_b = _perturbed(hand_eye, delta[:6]), _perturbed(board, delta[6:])
            trial = residual(trial_x, trial_b)
            trial_cost = float(trial @ trial)
            if trial_cost < cost:
                break
            damping *= 10.0
            if damping > 1e8:
                return hand_eye, board
        hand_eye, board, r, damping = trial_x, trial_b, trial, max(damping / 10.0, 1e-9)
        converged = cost - trial_cost < 1e-12 * cost
        cost = trial_cost
        if converged:
            break
    return hand_eye, board


def calibrate_hand_eye(
    detections: Sequence[Detection | None],
    angles_rad: Sequence[tuple[float, float]],
    camera: Calibration,
    *,
    limits: QualityLimits | None = None,
) -> Calibration:
    """A ``hand-eye`` calibration from the board seen at each ``(pan, tilt)`` (None: not found).

    ``camera`` carries the intrinsics (kind ``intrinsics``).  Raises
    ``CalibrationRejected`` when the poses are too few, the sweep moves only one
    axis, or the model reprojects the corners too poorly.
    """
    limits = QualityLimits() if limits is None else limits
    if len(detections) != len(angles_rad):
        raise ConfigurationError(f"{len(detections)} images but {len(angles_rad)} head poses")
    if camera.intrinsics is None or camera.distortion is None:
        raise ConfigurationError(f"a {camera.kind} calibration has no intrinsics to calibrate hand-eye with")
    k, d = camera.camera_matrix(), camera.distortion_array()
    views: list[tuple[Detection, Pose, Pose]] = []  # detection, T_base<-head, T_cam<-board
    angles_seen: list[tuple[float, float]] = []
    for detection, (pan, tilt) in zip(detections, angles_rad, strict=True):
        fitted = None if detection is None else board_pose(detection, k, d)
        if fitted is not None:
            views.append((detection, Pose(head_rotation(pan, tilt), np.zeros(3)), fitted[0]))
            angles_seen.append((pan, tilt))
    check_views(
        "hand-eye", len(views), limits, f"board pose found in {len(views)} of {len(detections)} images"
    )
    pan_spread, tilt_spread = (float(s) for s in np.ptp(np.array(angles_seen), axis=0))
    check_motion(pan_spread, tilt_spread, limits)

    def fit(indices: list[int]) -> tuple[tuple[Pose, float], np.ndarray]:
        detections_used = [views[i][0] for i in indices]
        heads = [views[i][1] for i in indices]
        hand_eye, board = _closed_form(detections_used, heads, [views[i][2] for i in indices], k, d)
        hand_eye, board = refine(hand_eye, board, detections_used, heads, k, d)
        residuals = _residuals(hand_eye, board, detections_used, heads, k, d)
        per_view = np.array([_rms_px(r) for r in residuals])
        return (hand_eye, _rms_px(np.concatenate(residuals))), per_view

    try:
        (hand_eye, rms), used = fit_dropping_outliers(fit, len(views), _MIN_VIEWS_TO_FIT)
    except cv2.error as err:
        raise opencv_refusal(err) from None
    cal = Calibration(
        kind="hand-eye",
        views=len(used),
        rms_reprojection_px=rms,
        intrinsics=camera.intrinsics,
        distortion=camera.distortion,
        hand_eye=hand_eye,
        motion_spread_rad=(pan_spread, tilt_spread),
    )
    enforce(cal, limits)
    return cal
