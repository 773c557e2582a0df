"""Pivot ("hot spot") calibration of a tracked tool (``docs/tracking-math.md`` section 10).

The tool is turned about its tip, which rests in a fixed divot.  Pose ``k``
maps tool to tracker coordinates, ``X = R_k X_tool + t_k``; the tip is the one
point fixed in both frames, ``R_k p_tool + t_k = p_world``, so

    [R_k  -I] [p_tool; p_world] = -t_k          (3 rows per pose)

stacked over the poses is a linear least-squares problem in six unknowns,
solved by SVD (``numpy.linalg.lstsq``).  Its conditioning is the smallest over
the largest singular value of the stacked matrix: 0 when every rotation
shares one axis (then ``p_tool + s a_tool`` and ``p_world + s a_world`` fit
equally well for any ``s``, the tip slides along the axis), which
``quality.check_pivot_condition`` refuses before a meaningless tip is written.
The residual is the RMS over poses of ``|R_k p_tool + t_k - p_world|``: how
far the tip wandered, in the poses' length unit (metres throughout gazeloop).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from drivers.geometry import Pose
from runtime.calibration.calibration_file import Calibration, PivotResult
from runtime.calibration.quality import QualityLimits, check_pivot_condition, check_views, enforce


def pivot_system(poses: Sequence[Pose]) -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)`` of ``A [p_tool; p_world] = b``, stacked: ``A`` is 3K x 6, ``b`` = -t stacked."""
    a = np.zeros((3 * len(poses), 6))
    b = np.zeros(3 * len(poses))
    for k, pose in enumerate(poses):
        a[3 * k : 3 * k + 3, :3] = pose.rotation
        a[3 * k : 3 * k + 3, 3:] = -np.eye(3)
        b[3 * k : 3 * k + 3] = -np.asarray(pose.translation, dtype=float)
    return a, b


def solve_pivot(poses: Sequence[Pose]) -> PivotResult:
    """The least-squares tip, fixed point, residual and conditioning of ``poses`` (at least 2)."""
    if len(poses) < 2:
        raise ValueError(f"a pivot needs at least 2 poses, got {len(poses)}")
    a, b = pivot_system(poses)
    singular = np.linalg.svd(a, compute_uv=False)
    solution = np.linalg.lstsq(a, b, rcond=None)[0]
    tip, fixed = solution[:3], solution[3:]
    misses = [pose.rotation @ tip + pose.translation - fixed for pose in poses]
    residual = float(np.sqrt(np.mean(np.sum(np.square(misses), axis=1))))
    return PivotResult(tip, fixed, residual, float(singular[-1] / singular[0]))


def calibrate_pivot(poses: Sequence[Pose], *, limits: QualityLimits | None = None) -> Calibration:
    """A ``pivot`` calibration from tool poses ``T_world<-tool``.

    Raises ``CalibrationRejected`` for too few poses, degenerate rotations or a
    residual above the limit.
    """
    limits = QualityLimits() if limits is None else limits
    check_views("pivot", len(poses), limits)
    result = solve_pivot(poses)
    check_pivot_condition(result.condition, limits)
    cal = Calibration(kind="pivot", views=len(poses), pivot=result)
    enforce(cal, limits)
    return cal
