"""Rig calibration: intrinsics, stereo, hand-eye and pivot, each to a versioned file.

One module, one job:

* ``calibration_file``: the ``Calibration`` record and its JSON file (``write_calibration``,
  ``load_calibration``): what a rig file references.
* ``quality``: every refusal rule (minimum views, maximum reprojection error, pivot residual
  and conditioning, hand-eye motion) and ``CalibrationRejected``.
* ``targets``: planar calibration targets (checkerboard, ChArUco) and their detection.
* ``board_pose``: a target's pose in one view (``solvePnP``) and reprojection errors.
* ``intrinsics``, ``stereo``, ``hand_eye``, ``pivot``: the four estimators.
* ``outliers``: the views a fit drops as outliers.
* ``mock_views``: calibration images rendered through the mock rig's cameras, with their truth.
* ``inputs``: the commands' input files (images, head-angle CSV, tool-pose JSON).
* ``cli``: ``gazeloop calibrate ...`` (``run_calibrate``); its arguments in ``cli_arguments``
  (``add_calibrate_parser``, light, so the command line starts fast).
"""

from runtime.calibration.calibration_file import (
    CALIBRATION_FORMAT,
    CALIBRATION_VERSION,
    Calibration,
    PivotResult,
    load_calibration,
    write_calibration,
)
from runtime.calibration.quality import CalibrationRejected, QualityLimits

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
    "Calibration",
    "CalibrationRejected",
    "PivotResult",
    "QualityLimits",
    "load_calibration",
    "write_calibration",
]
