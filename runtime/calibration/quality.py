"""When a calibration is refused: every rule, its default, and the error that says why.

A calibration that is clearly bad must never reach a rig file, so each
estimator checks its input with ``check_views`` / ``check_motion`` /
``check_pivot_condition`` before fitting and its result with ``enforce``
before returning it.  The defaults below are the documented limits; the CLI
overrides them (``--min-views``, ``--max-rms-px``, ``--max-residual-m``)
through a ``QualityLimits``.

Why these numbers:

* ``MIN_VIEWS``: Zhang's method needs 3 board poses in principle, but with
  fewer than ~8 the focal length and principal point trade off against the
  board distances (measured on the mock rig: 8 views leave ~1 % in fx, 20
  views ~0.5 %).  A hand-eye fit needs 2 motions about different axes; 5
  poses leave 4 independent motions.  A pivot needs 2 poses, 6 average the
  tracker's noise.
* ``MAX_RMS_PX``: corner detection is good to ~0.1 px; an RMS of a whole
  pixel means wrong corners, a moved board or the wrong distortion model.
* ``MAX_PIVOT_RESIDUAL_M``: the tip wandering 2 mm RMS is a slipping tip or a
  bad tracker, not noise.
* ``MIN_PIVOT_CONDITION``: the smallest over the largest singular value of
  the stacked pivot system; ~0.01 per +-5 deg of wobble about two axes, and 0
  when every rotation shares one axis (the tip's position along that axis is
  then unobservable).
* ``MIN_MOTION_SPREAD_RAD``: each head axis must move by at least ~3 deg
  during a hand-eye sweep, or the rotation about the other axis is all the
  data says anything about.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.errors import ConfigurationError
from runtime.calibration.calibration_file import Calibration

MIN_VIEWS = {"intrinsics": 8, "stereo": 8, "hand-eye": 5, "pivot": 6}
# Below these the problem is underdetermined (Zhang's method needs 3 board poses, a hand-eye fit 2
# motions, a pivot 2 poses; one stereo pair fixes 6 numbers): a lowered ``min_views`` stops here.
FEWEST_VIEWS = {"intrinsics": 3, "stereo": 1, "hand-eye": 3, "pivot": 2}
MAX_RMS_PX = 1.0
MAX_PIVOT_RESIDUAL_M = 0.002
MIN_PIVOT_CONDITION = 0.01
MIN_MOTION_SPREAD_RAD = 0.05


class CalibrationRejected(ConfigurationError):
    """A calibration was refused; the message (one line, starting ``refused:``) says why."""


@dataclass(frozen=True)
class QualityLimits:
    """The limits a calibration must meet; ``min_views`` None means ``MIN_VIEWS`` of the kind."""

    min_views: int | None = None
    max_rms_px: float = MAX_RMS_PX
    max_residual_m: float = MAX_PIVOT_RESIDUAL_M
    min_pivot_condition: float = MIN_PIVOT_CONDITION
    min_motion_spread_rad: float = MIN_MOTION_SPREAD_RAD

    def __post_init__(self) -> None:
        if self.min_views is not None and self.min_views < 1:
            raise ConfigurationError(f"min_views = {self.min_views}: must be >= 1")
        for name in ("max_rms_px", "max_residual_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigurationError(f"{name} = {value}: must be a positive number")
        if not self.min_pivot_condition >= 0 or not self.min_motion_spread_rad >= 0:
            raise ConfigurationError("min_pivot_condition and min_motion_spread_rad must be >= 0")

    def views_needed(self, kind: str) -> int:
        return MIN_VIEWS[kind] if self.min_views is None else max(self.min_views, FEWEST_VIEWS[kind])


def check_views(kind: str, views: int, limits: QualityLimits, detail: str = "") -> None:
    """Refuse ``views`` usable views (or poses) for a ``kind`` calibration if too few."""
    need = limits.views_needed(kind)
    if views < need:
        noun = "poses" if kind in ("hand-eye", "pivot") else "views"
        suffix = f" ({detail})" if detail else ""
        raise CalibrationRejected(f"refused: {views} {noun}, need >= {need}{suffix}")


def check_motion(pan_spread_rad: float, tilt_spread_rad: float, limits: QualityLimits) -> None:
    """Refuse a hand-eye sweep that does not move both head axes."""
    for axis, spread in (("pan", pan_spread_rad), ("tilt", tilt_spread_rad)):
        if not spread >= limits.min_motion_spread_rad:
            raise CalibrationRejected(
                f"refused: the sweep moves {axis} by {spread:.3f} rad, need >= "
                f"{limits.min_motion_spread_rad:g} rad on both axes"
            )


def check_pivot_condition(condition: float, limits: QualityLimits) -> None:
    """Refuse pivot poses whose rotations do not pin the tip down (e.g. all about one axis)."""
    if not condition >= limits.min_pivot_condition:
        raise CalibrationRejected(
            f"refused: pivot poses are degenerate (condition {condition:.2g} < "
            f"{limits.min_pivot_condition:g}): rotate the tool about two axes"
        )


def opencv_refusal(err: Exception) -> CalibrationRejected:
    """The refusal for data OpenCV could not fit (a ``cv2.error``: degenerate or inconsistent views)."""
    lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
    return CalibrationRejected(f"refused: OpenCV could not fit the views ({lines[-1] if lines else err!r})")


def enforce(cal: Calibration, limits: QualityLimits) -> None:
    """Every rule for ``cal``'s kind; raises ``CalibrationRejected`` on the first one broken."""
    check_views(cal.kind, cal.views, limits)
    if cal.rms_reprojection_px is not None and not cal.rms_reprojection_px <= limits.max_rms_px:
        raise CalibrationRejected(
            f"refused: RMS reprojection error {cal.rms_reprojection_px:.3f} px,"
            f" limit {limits.max_rms_px:g} px"
        )
    if cal.motion_spread_rad is not None:
        check_motion(*cal.motion_spread_rad, limits)
    if cal.pivot is not None:
        check_pivot_condition(cal.pivot.condition, limits)
        if not cal.pivot.residual_rms_m <= limits.max_residual_m:
            raise CalibrationRejected(
                f"refused: pivot residual {cal.pivot.residual_rms_m * 1e3:.3f} mm RMS, "
                f"limit {limits.max_residual_m * 1e3:g} mm"
            )
