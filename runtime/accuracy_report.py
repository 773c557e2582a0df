"""``gazeloop report accuracy``: the reference paper's Table 2 and 3D self-windowing, on the mock rig.

Every figure comes from seeded virtual-clock runs of the mock rig (bit-reproducible), compared
with the simulator's ground truth at each estimate's exposure time:

* Table 2, in the reference paper's shape: distance from each camera to the target centre, the axis'
  image angle theta_z and its tilt out of the image plane theta_y (both in camera 1, at the
  pose the estimate used), and the semi-axes a_s, b_s.  Per parameter: the mean estimate,
  the truth, the error of the mean in % of the truth (the reference paper's "error rate"), the RMS error
  over the run against its target (``TARGETS``), and the RMS error of the unfiltered
  single-pair estimates; the reference paper's own row beside it.  Distances come from the position,
  which is not filtered; the angles and semi-axes from the shape filter
  (``runtime.tracking.shape_filter``, ``tracking.shape_filter_s``).  The first ``SETTLE_S``
  of each run (acquisition, heads slewing, the filter filling) are left out.
* The sensitivity the reference paper suffered from: each parameter's change for a calibration error of
  the two cameras' relative rotation (``runtime.tracking.sensitivity``).
* The occlusion scenario with no, 2D and 3D self-windowing: RMS position error, RMS centroid
  error (the measured centroid against the centroid of the true target's exact image, both
  views: the bias an obstacle adds), and the share of cycles with an estimate.

The reference paper's Table 2 lost digits in transcription; ``PAPER_TABLE2`` restores them from its
error rates (e.g. "6cm 54cm 11.1%" is 60 cm against 54 cm), which fixes each one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np

from drivers.errors import ConfigurationError
from runtime.config import RigConfig, mock_rig, with_overrides
from runtime.pipeline import TargetEstimate
from runtime.scheduler import Cycle
from runtime.session import RunOptions, run_rig
from runtime.tracking.perspective import centroid_offset
from runtime.tracking.sensitivity import mock_scene, rotation_sensitivity
from runtime.tracking.spheroid import wrap_half_pi
from runtime.tracking.uncertainty import PARAMETERS, EstimateCovariance
from sim_backends.scene import Scene

#: The first seconds of each run are acquisition, slewing and the shape filter filling: left out.
SETTLE_S = 0.5

#: The accuracy gazeloop must reach, RMS over the run: (parameter, limit, "%" of the truth or the unit).
TARGETS: dict[str, tuple[float, str]] = {
    "distance to camera 1": (1.0, "%"),
    "distance to camera 2": (1.0, "%"),
    "theta_z": (1.0, "deg"),
    "theta_y": (3.0, "deg"),
    "a_s": (2.0, "%"),
    "b_s": (2.0, "%"),
}

#: The reference paper's Table 2: (parameter, unit, estimate, truth, error %), digits restored
#: (module docstring).
PAPER_TABLE2: tuple[tuple[str, str, float, float, float], ...] = (
    ("distance to camera 1", "cm", 71.0, 65.0, 9.2),
    ("distance to camera 2", "cm", 60.0, 54.0, 11.1),
    ("theta_z", "deg", 42.0, 40.0, 5.0),
    ("theta_y", "deg", 28.0, 40.0, 30.0),
    ("a_s", "cm", 21.0, 20.0, 5.0),
    ("b_s", "cm", 10.0, 10.0, 0.0),
)
_UNIT_SCALE = {"cm": 100.0, "deg": 180.0 / math.pi}


def axis_angles(axis_cam: Sequence[float]) -> tuple[float, float]:
    """``(theta_z, theta_y)`` of an axis direction in a camera frame, in the estimator's convention.

    ``axis = +-(cos tz cos ty, sin tz cos ty, -sin ty)`` with ``tz`` in (-pi/2, pi/2]
    (``runtime.tracking.spheroid``); the sign of the axis is meaningless, so it is chosen to
    make ``cos ty >= 0``.
    """
    ax, ay, az = (float(x) for x in axis_cam)
    tz = wrap_half_pi(math.atan2(ay, ax))
    planar = ax * math.cos(tz) + ay * math.sin(tz)
    sign = 1.0 if planar >= 0.0 else -1.0
    return tz, math.atan2(-sign * az, sign * planar)


class ParameterSample(NamedTuple):
    """The Table 2 parameters of one estimate, in SI units (m, rad)."""

    distance1: float
    distance2: float
    theta_z: float
    theta_y: float
    a_s: float
    b_s: float


def estimate_parameters(estimate: TargetEstimate, *, filtered: bool) -> ParameterSample:
    """The Table 2 parameters the estimate states: of its shape filter, or of its pair alone."""
    position = np.asarray(estimate.position)
    cam1, cam2 = estimate.cameras
    if filtered:
        theta_z, theta_y = axis_angles(cam1.rotation.T @ np.asarray(estimate.shape.axis_rig))
        semi_axes = estimate.shape.semi_axes
    else:
        shape = estimate.spheroid
        theta_z, theta_y, semi_axes = shape.theta_z[0], shape.theta_y[0], shape.semi_axes
    return ParameterSample(
        float(np.linalg.norm(position - cam1.translation)),
        float(np.linalg.norm(position - cam2.translation)),
        theta_z,
        theta_y,
        *semi_axes,
    )


def centroid_errors_px(scene: Scene, estimate: TargetEstimate, rig: RigConfig) -> tuple[float, float]:
    """Per view, the distance (px) from the measured centroid to the true target's image centroid
    (its exact perspective image, ``runtime.tracking.perspective``), at the pose the estimate used."""
    truth = scene.target_truth(estimate.time)
    centre, axis = np.asarray(truth.position), np.asarray(truth.axis)
    out = []
    for pose, view, (u, v) in zip(estimate.cameras, rig.view, estimate.centroids_px, strict=True):
        c = pose.rotation.T @ (centre - pose.translation)
        a = pose.rotation.T @ axis
        du, dv = centroid_offset(tuple(c.tolist()), tuple(a.tolist()), truth.semi_axes)
        x, y = c[0] / c[2] + du, c[1] / c[2] + dv
        k = view.camera.intrinsics()
        out.append(math.hypot(u - (k.fx * x + k.skew * y + k.cx), v - (k.fy * y + k.cy)))
    return out[0], out[1]


def true_parameters(scene: Scene, estimate: TargetEstimate) -> ParameterSample:
    """The true Table 2 parameters at the estimate's time, seen from the poses it used."""
    truth = scene.target_truth(estimate.time)
    centre = np.asarray(truth.position)
    cam1, cam2 = estimate.cameras
    theta_z, theta_y = axis_angles(cam1.rotation.T @ np.asarray(truth.axis))
    return ParameterSample(
        float(np.linalg.norm(centre - cam1.translation)),
        float(np.linalg.norm(centre - cam2.translation)),
        theta_z,
        theta_y,
        *truth.semi_axes,
    )


@dataclass
class ParameterRecorder:
    """Collects the parameters (filtered and raw) and the truth of every estimate after ``settle_s``."""

    scene: Scene
    settle_s: float = SETTLE_S
    estimated: list[ParameterSample] = field(default_factory=list)
    raw: list[ParameterSample] = field(default_factory=list)
    truth: list[ParameterSample] = field(default_factory=list)
    sigma: list[ParameterSample] = field(default_factory=list)  # predicted for a single pair, or NaN

    def record(self, cycle: Cycle) -> None:
        estimate = cycle.estimate
        if estimate is None or estimate.time < self.settle_s:
            return
        self.estimated.append(estimate_parameters(estimate, filtered=True))
        self.raw.append(estimate_parameters(estimate, filtered=False))
        self.truth.append(true_parameters(self.scene, estimate))
        uncertainty = estimate.uncertainty
        self.sigma.append(_NO_SIGMA if uncertainty is None else predicted_sigma(uncertainty.covariance))


# Rows of uncertainty.PARAMETERS for the Table 2 parameters; a distance to a camera is, to first
# order, its depth (the heads keep the target near the optical axes).
_SIGMA_ROWS = (PARAMETERS.index("depth1"), PARAMETERS.index("depth2"), PARAMETERS.index("theta_z1"))
_SIGMA_ROWS += (PARAMETERS.index("theta_y1"), PARAMETERS.index("a_s"), PARAMETERS.index("b_s"))


_NO_SIGMA = ParameterSample(*[math.nan] * 6)


def predicted_sigma(covariance: EstimateCovariance) -> ParameterSample:
    """The first-order standard deviations of a single pair's Table 2 parameters (m, rad)."""
    variances = np.diag(covariance.parameters)[list(_SIGMA_ROWS)]
    return ParameterSample(*(math.sqrt(v) if v >= 0.0 else math.nan for v in variances))


@dataclass
class CentroidRecorder:
    """Collects both views' centroid errors (px) at every estimate."""

    scene: Scene
    rig: RigConfig
    errors: list[tuple[float, float]] = field(default_factory=list)

    def record(self, cycle: Cycle) -> None:
        if cycle.estimate is not None:
            self.errors.append(centroid_errors_px(self.scene, cycle.estimate, self.rig))

    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.errors)))) if self.errors else math.nan


class Table2Row(NamedTuple):
    parameter: str
    unit: str
    estimate: float  # mean over the estimates, in ``unit``
    truth: float  # mean truth, in ``unit``
    error_pct: float  # |estimate - truth| / |truth|, % (the reference paper's error rate)
    rms_error: float  # RMS error over the run, in ``unit``
    rms_error_pct: float  # the same in % of the truth
    raw_rms_error: float  # RMS error of the unfiltered single-pair estimates, in ``unit``
    sigma: float  # the covariance's predicted standard deviation of a single pair, median, in ``unit``
    raw_within_3sigma_pct: float  # single-pair errors within 3 predicted sigma, %
    target: str  # the accuracy target, e.g. "<= 1 %"
    meets_target: bool | None  # None: the scenario is not held to the targets
    paper_estimate: float
    paper_truth: float
    paper_error_pct: float


def _errors(estimated: np.ndarray, truth: np.ndarray, k: int, angle: bool) -> np.ndarray:
    error = estimated[:, k] - truth[:, k]
    if angle:
        error = np.remainder(error + math.pi / 2, math.pi) - math.pi / 2  # an axis is a line
    return error


def _median_known(values: np.ndarray) -> float:
    """Median of the non-NaN ``values``, NaN when there are none."""
    known = values[~np.isnan(values)]
    return float(np.median(known)) if known.size else math.nan


def _within_3sigma_pct(errors: np.ndarray, sigma: np.ndarray) -> float:
    """Share (%) of ``errors`` within 3 of their own predicted sigma (NaN sigma: no covariance yet)."""
    if len(sigma) != len(errors):
        return math.nan  # no sigma recorded (a recorder filled by hand)
    known = ~np.isnan(sigma)
    return 100.0 * float(np.mean(np.abs(errors[known]) <= 3.0 * sigma[known])) if known.any() else math.nan


def table2(recorders: Sequence[ParameterRecorder], *, judged: bool = True) -> list[Table2Row]:
    """Table 2 over the estimates of all ``recorders`` (each of a seeded run); ``judged``: the rows
    are held to ``TARGETS`` (else ``meets_target`` is None)."""
    estimated = np.array([s for r in recorders for s in r.estimated], dtype=float)
    raw = np.array([s for r in recorders for s in r.raw], dtype=float)
    truth = np.array([s for r in recorders for s in r.truth], dtype=float)
    sigma = np.array([s for r in recorders for s in r.sigma], dtype=float).reshape(-1, len(PAPER_TABLE2))
    if estimated.size == 0:
        raise ValueError("no estimate after the settling time: nothing to report")
    rows = []
    for k, (name, unit, p_est, p_truth, p_err) in enumerate(PAPER_TABLE2):
        scale = _UNIT_SCALE[unit]
        angle = name.startswith("theta")
        error = _errors(estimated, truth, k, angle)
        mean_truth = float(truth[:, k].mean())
        mean_estimate = mean_truth + float(error.mean())
        rms = float(np.sqrt(np.mean(error**2)))
        rms_pct = 100.0 * float(np.sqrt(np.mean((error / truth[:, k]) ** 2)))
        limit, kind = TARGETS[name]
        meets = (rms_pct if kind == "%" else scale * rms) <= limit
        rows.append(
            Table2Row(
                name,
                unit,
                scale * mean_estimate,
                scale * mean_truth,
                100.0 * abs(mean_estimate - mean_truth) / abs(mean_truth),
                scale * rms,
                rms_pct,
                scale * float(np.sqrt(np.mean(_errors(raw, truth, k, angle) ** 2))),
                scale * _median_known(sigma[:, k]),
                _within_3sigma_pct(_errors(raw, truth, k, angle), sigma[:, k]),
                f"<= {limit:g} {kind}",
                bool(meets) if judged else None,
                p_est,
                p_truth,
                p_err,
            )
        )
    return rows


class OcclusionRow(NamedTuple):
    self_window: str
    position_rms_error_mm: float
    centroid_rms_error_px: float  # both views
    estimate_share_pct: float  # cycles with a 3D estimate, %


@dataclass(frozen=True)
class ReportSettings:
    seeds: tuple[int, ...] = (0, 1, 2)
    duration_s: float = 5.0  # per Table 2 run
    # The targets hold on the default scenario; a static target is shown for the reference paper's setting,
    # but one pose's quantisation error does not average out over a run, so it is not judged.
    scenarios: tuple[str, ...] = ("circular", "static")
    occlusion_duration_s: float = 4.0  # a whole sweep of the obstacle past both views
    rig: RigConfig = field(default_factory=mock_rig)
    rig_name: str = "mock rig"


class PositionRow(NamedTuple):
    """The 3D position over a scenario's runs, and how well its covariance describes its error."""

    rms_error_mm: float
    sigma3_semi_axes_mm: list[float]  # the 3-sigma ellipsoid, median over estimates and runs
    nees: float  # mean e^T Sigma^-1 e: 3 for a correct covariance
    within_3sigma_pct: float  # 97.1 for a correct covariance
    worst_error_mm: float  # the worst estimate of the whole runs, the first SETTLE_S included
    worst_at_s: float  # its time in its run: before SETTLE_S it is acquisition's


def table2_runs(settings: ReportSettings) -> dict[str, tuple[list[Table2Row], PositionRow]]:
    """Table 2 and the position row per scenario, over ``settings.seeds``."""
    out = {}
    for scenario in settings.scenarios:
        rig = with_overrides(settings.rig, scenario=scenario)
        recorders, summaries = [], []
        for seed in settings.seeds:
            recorder = ParameterRecorder(Scene(rig.sim, seed))
            summaries.append(run_rig(rig, RunOptions(settings.duration_s, seed), (recorder,)).summary)
            recorders.append(recorder)
        position = PositionRow(
            1000.0 * math.sqrt(float(np.mean([s["position_rms_error_m"] ** 2 for s in summaries]))),
            [float(x) for x in np.median([s["position_3sigma_mm"] for s in summaries], axis=0)],
            float(np.mean([s["position_nees"] for s in summaries])),
            float(np.mean([s["within_3sigma_pct"] for s in summaries])),
            *_worst(summaries),
        )
        out[scenario] = (table2(recorders, judged=scenario == settings.rig.sim.scenario), position)
    return out


def _worst(summaries: Sequence[dict[str, Any]]) -> tuple[float, float]:
    """The worst position error (mm) of the runs, over every estimate (acquisition's too), and when."""
    worst = max(summaries, key=lambda s: s["position_max_error_m"] or 0.0)
    if worst["position_max_error_m"] is None:
        return math.nan, math.nan
    return 1000.0 * worst["position_max_error_m"], worst["position_max_error_at_s"]


def occlusion_runs(settings: ReportSettings) -> list[OcclusionRow]:
    """The occlusion scenario with each self-window mode, first seed."""
    rows = []
    seed = settings.seeds[0]
    for mode in ("none", "2d", "3d"):
        rig = with_overrides(settings.rig, scenario="occlusion", self_window=mode)
        centroids = CentroidRecorder(Scene(rig.sim, seed), rig)
        summary = run_rig(rig, RunOptions(settings.occlusion_duration_s, seed), (centroids,)).summary
        error = summary["position_rms_error_m"]
        rows.append(
            OcclusionRow(
                mode,
                math.nan if error is None else 1000.0 * error,
                centroids.rms_px(),
                100.0 * summary["estimates_compared"] / summary["cycles"],
            )
        )
    return rows


def sensitivity_rows(settings: ReportSettings) -> list[dict[str, float | str]]:
    """How a calibration error of ``R_b`` moves each parameter (``runtime.tracking.sensitivity``),
    on noise-free exact images of the rig's target."""
    table = rotation_sensitivity(mock_scene(settings.rig))
    return [
        {
            "axis": row.axis,
            "angle_deg": row.angle_deg,
            "distance1_pct": row.errors.depth_pct[0],
            "distance2_pct": row.errors.depth_pct[1],
            "theta_y_deg": row.errors.theta_y_deg[0],
            "a_s_pct": row.errors.semi_axes_pct[0],
            "b_s_pct": row.errors.semi_axes_pct[1],
            "position_mm": row.errors.position_norm_mm,
        }
        for row in table.rows
        if row.angle_deg > 0.0
    ]


def accuracy_report(settings: ReportSettings) -> dict[str, Any]:
    """Everything the report prints, as plain data (``--json``)."""
    return {
        "settings": {
            "rig": settings.rig_name,
            "seeds": list(settings.seeds),
            "duration_s": settings.duration_s,
            "settle_s": SETTLE_S,
            "shape_filter_s": settings.rig.tracking.shape_filter_s,
            "occlusion_duration_s": settings.occlusion_duration_s,
        },
        "table2": {
            s: {"rows": [r._asdict() for r in rows], "position": position._asdict()}
            for s, (rows, position) in table2_runs(settings).items()
        },
        "occlusion": [r._asdict() for r in occlusion_runs(settings)],
        "sensitivity": sensitivity_rows(settings),
    }


def format_report(report: dict[str, Any]) -> str:
    """The report as text tables."""
    s = report["settings"]
    lines = [
        f"gazeloop accuracy report: {s['rig']}, seeds {s['seeds']}, {s['duration_s']} s per run"
        f" (first {s['settle_s']} s left out); shape filter tau = {s['shape_filter_s']} s",
    ]
    for scenario, table in report["table2"].items():
        rows, position = table["rows"], table["position"]
        lines += [
            "",
            f"Table 2, {scenario} target.  mean: mean estimate; err: error of the mean (% of truth);"
            " rms: RMS error over the run; raw: RMS of single unfiltered pairs; sigma: their predicted"
            " standard deviation (first order); in 3s: share of their errors within 3 sigma",
            f"  {'parameter':<27}{'mean':>8}{'truth':>8}{'err':>7}{'rms':>8}{'raw':>8}{'sigma':>8}"
            f"{'in 3s':>7}  {'target':<14}| {'paper':>5}{'truth':>6}{'err':>7}",
        ]
        for r in rows:
            met = r["meets_target"]
            verdict = "" if met is None else ("ok " if met else "NO ") + r["target"]
            lines.append(
                f"  {r['parameter'] + ' (' + r['unit'] + ')':<27}{r['estimate']:>8.2f}{r['truth']:>8.2f}"
                f"{r['error_pct']:>6.2f}%{r['rms_error']:>8.3f}{r['raw_rms_error']:>8.3f}{r['sigma']:>8.3f}"
                f"{r['raw_within_3sigma_pct']:>6.1f}%  {verdict:<14}"
                f"| {r['paper_estimate']:>5.0f}{r['paper_truth']:>6.0f}{r['paper_error_pct']:>6.1f}%"
            )
        axes = ", ".join(f"{x:.2f}" for x in position["sigma3_semi_axes_mm"])
        lines.append(
            f"  position: RMS error {position['rms_error_mm']:.2f} mm; 3-sigma ellipsoid {axes} mm;"
            f" NEES {position['nees']:.2f} (3 if the covariance is right);"
            f" within 3 sigma {position['within_3sigma_pct']:.1f} % (97.1)"
        )
        when = (
            "acquisition, left out above" if position["worst_at_s"] < s["settle_s"] else "after acquisition"
        )
        lines.append(
            f"  worst estimate of the whole run: {position['worst_error_mm']:.1f} mm at"
            f" {position['worst_at_s']:.3f} s ({when})"
        )
    lines += [
        "",
        f"Occlusion scenario ({s['occlusion_duration_s']} s, seed {s['seeds'][0]}): an obstacle passes"
        " just above the target in one view while the other sees them apart",
        f"  {'self-window':<12}{'position RMS':>14}{'centroid RMS':>15}{'cycles with an estimate':>26}",
    ]
    for r in report["occlusion"]:
        lines.append(
            f"  {r['self_window']:<12}{r['position_rms_error_mm']:>11.1f} mm"
            f"{r['centroid_rms_error_px']:>12.2f} px{r['estimate_share_pct']:>25.1f}%"
        )
    lines += [
        "",
        "Sensitivity to a calibration error of the cameras' relative rotation R_b (turned about camera 2's"
        " axis), exact images without noise: change of each parameter",
        f"  {'axis':<6}{'angle':>8}{'dist 1':>9}{'dist 2':>9}{'theta_y':>9}{'a_s':>8}{'b_s':>8}"
        f"{'position':>11}",
    ]
    for r in report["sensitivity"]:
        lines.append(
            f"  {r['axis']:<6}{r['angle_deg']:>6.2f} d{r['distance1_pct']:>8.2f}%{r['distance2_pct']:>8.2f}%"
            f"{r['theta_y_deg']:>7.2f} d{r['a_s_pct']:>7.2f}%{r['b_s_pct']:>7.2f}%{r['position_mm']:>8.1f} mm"
        )
    lines.append(
        "  (the reference paper's 9-11 % distance errors fit ~1 deg about camera 2's y axis,"
        " its 30 % theta_y error ~1 deg about its z axis: errors of the initial camera rotations,"
        " as its authors suspected)"
    )
    return "\n".join(lines)


def settings_with(
    settings: ReportSettings, *, seeds: int | None = None, duration_s: float | None = None
) -> ReportSettings:
    """``settings`` with the command line's choices; ``ConfigurationError`` for a run too short."""
    if seeds is not None:
        settings = replace(settings, seeds=tuple(range(seeds)))
    if duration_s is not None:
        if not duration_s > SETTLE_S:
            raise ConfigurationError(
                f"--duration {duration_s:g}: runs must be longer than the {SETTLE_S} s left out at the start"
            )
        settings = replace(settings, duration_s=duration_s)
    return settings
