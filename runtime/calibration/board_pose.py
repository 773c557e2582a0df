"""The pose of a planar target in one view (``cv2.solvePnP``) and reprojection errors."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.geometry import Pose
from runtime.calibration.targets import Detection

Matrix = NDArray[np.float64]


def project(points: Matrix, board_in_camera: Pose, camera_matrix: Matrix, distortion: Matrix) -> Matrix:
    """Image points (N, 2) of board points (N, 3) seen with ``board_in_camera`` = ``T_cam<-board``."""
    rvec, _ = cv2.Rodrigues(np.asarray(board_in_camera.rotation, dtype=np.float64))
    tvec = np.asarray(board_in_camera.translation, dtype=np.float64)
    image, _ = cv2.projectPoints(np.asarray(points, dtype=np.float64), rvec, tvec, camera_matrix, distortion)
    return image.reshape(-1, 2)


def reprojection_errors(
    detection: Detection, board_in_camera: Pose, camera_matrix: Matrix, distortion: Matrix
) -> Matrix:
    """Per-corner distance (px) between the detected corners and the corners reprojected from the pose."""
    predicted = project(detection.object_points, board_in_camera, camera_matrix, distortion)
    return np.linalg.norm(predicted - detection.image_points, axis=1)


def board_pose(detection: Detection, camera_matrix: Matrix, distortion: Matrix) -> tuple[Pose, float] | None:
    """``(T_cam<-board, RMS reprojection error px)`` for one view, or None if no pose fits.

    IPPE (exact for a plane) gives the start, Levenberg-Marquardt refines it on
    the reprojection error.
    """
    obj = np.ascontiguousarray(detection.object_points, dtype=np.float64)
    img = np.ascontiguousarray(detection.image_points, dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera_matrix, distortion, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera_matrix, distortion, rvec, tvec)
    pose = Pose(cv2.Rodrigues(rvec)[0], tvec.ravel())
    if pose.translation[2] <= 0.0:
        return None
    errors = reprojection_errors(detection, pose, camera_matrix, distortion)
    return pose, float(np.sqrt(np.mean(errors**2)))
