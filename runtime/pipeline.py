"""The tracking task: one cycle's host-side compute, from features to setpoints.

Per view (camera + head), every cycle:

    newest frame -> ellipse (tracking.ellipse) -> gaze error (tracking.gaze)
                 -> PD velocity command -> safety.SetpointLimiter -> setpoint
    no target for N frames -> BoardRequest(reacquire=True)      (``docs/tracking-math.md`` section 8)
    no frame for vision_timeout -> hold position
    the head reports a fault -> DeviceFaultError (the run stops; devices are deactivated)

in 3D self-windowing (``tracking.self_window = "3d"``), the other board's epipolar mask
from each new sighting's frontier points (``runtime.epipolar_masker``, section 9);
and, whenever a new ellipse arrives in either view, the two-view spheroid
estimate (tracking.spheroid) from it and the other view's ellipse exposed
closest in time (within ``tracking.max_pair_skew_s``), with each camera's pose from its
head encoders interpolated to that frame's exposure time (section 6), kept only if it passes
the plausibility gate (``runtime.tracking.gate``).

Every cycle either yields an estimate (counted ``estimates``) or is counted once under the cause
that kept it from one (``NO_ESTIMATE_CAUSES``), so ``estimates`` plus those counters is the
number of cycles; ``runtime.verdict`` names the most common.
Everything here is plain arithmetic on the values the cycle carries: no
I/O, no clock.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from drivers.errors import DeviceFaultError
from drivers.geometry import CameraIntrinsics, HeadMount, Pose, camera_pose, relative_pose
from drivers.types import BoardRequest, FeatureFrame, HeadSetpoint, HeadState, Moments, WindowFlags
from runtime.calibration.rig_geometry import ViewGeometry, tracking_geometry
from runtime.config import RigConfig, ViewSettings
from runtime.covariance_work import CovarianceWork, Uncertainty
from runtime.epipolar_masker import EpipolarMasker
from runtime.safety import SetpointLimiter
from runtime.scheduler import Cycle
from runtime.tracking.ellipse import Ellipse, ellipse_from_moments, normalise_ellipse
from runtime.tracking.gate import REJECTIONS, GateLimits, PlausibilityGate
from runtime.tracking.gaze import GazeController, angular_error
from runtime.tracking.perspective import (
    corrected_estimate,
)
from runtime.tracking.shape_filter import FilteredShape, ShapeFilter
from runtime.tracking.spheroid import SpheroidEstimate, estimate_spheroid

_REACQUIRE = BoardRequest(reacquire=True)
_KEEP = BoardRequest()
_LOST = int(WindowFlags.LOST)  # plain ints: IntFlag arithmetic is slow in the hot path
_REACQUIRING = int(WindowFlags.REACQUIRING)

# How many encoder samples and ellipses each view keeps: enough to reach a
# frame's exposure time across a board latency of up to this many periods.
HISTORY = 16

# Why a view has no new sighting this cycle (ViewTracker.missing).  When no pair is new, the
# views' reasons name the cycle's cause, the lower rank winning (a lost target explains more),
# and with a new sighting in both it is UNPAIRED.
LOST_TARGET = "lost_target"
UNPOSED_FRAME = "unposed_frame"
NO_FRAME = "no_frame"
UNPAIRED = "unpaired"
_PAIRLESS_RANK = {LOST_TARGET: 0, UNPOSED_FRAME: 1, NO_FRAME: 2}

NO_ESTIMATE_CAUSES = {
    LOST_TARGET: "a view's newest frame held no target (out of its view?)",
    UNPOSED_FRAME: "a view's frame was exposed before its head's oldest encoder sample kept",
    NO_FRAME: "a view had no new frame from its board",
    UNPAIRED: "the two views' newest frames were exposed further apart than tracking.max_pair_skew_s",
    "no_solution": "the two ellipses gave no 3D solution (heads that do not both look at the target:"
    " see tracking.min_vergence_ratio; rays meeting behind a camera; round images)",
    "rejected_ray_gap": "the two centroid rays missed each other by more than tracking.max_ray_gap_m",
    **REJECTIONS,
}
"""Every cause of a cycle without a 3D estimate: counter name -> what it means."""


class Sighting(NamedTuple):
    """One frame's target ellipse, normalised (f = 1), with its exposure time.

    ``pixel_ellipse`` is the same ellipse in pixels; ``frontier`` the board's frontier
    points of that frame (3D self-windowing), or None.
    """

    exposure_time: float
    frame_id: int
    ellipse: Ellipse
    pixel_ellipse: Ellipse
    frontier: tuple[int, int, int, int] | None
    moments: Moments  # the window's raw moments, for the covariance
    whole_frame: bool  # the window was the whole frame (re-acquiring, or no self-window)


class TargetEstimate(NamedTuple):
    """The 3D estimate of one cycle."""

    time: float  # exposure time the estimate refers to (mean of the two views), s
    position: tuple[float, float, float]  # target centre in the rig frame, m
    spheroid: SpheroidEstimate  # shape, orientation and ray gap of this pair alone, camera-1 frame
    cameras: tuple[Pose, Pose]  # T_rig<-cam of both views at their exposure times
    shape: FilteredShape  # axis and semi-axes low-passed over estimates (tracking.shape_filter_s)
    centroids_px: tuple[tuple[float, float], tuple[float, float]]  # (u, v) of the two views' ellipses
    uncertainty: Uncertainty | None  # the newest first-order covariance (tracking.covariance_every)


def interpolate_head(history: deque[HeadState], time: float) -> tuple[float, float]:
    """(pan, tilt) at ``time``, linear between the two encoder samples around it.

    ``history`` is in time order and not empty.  Before the oldest sample the
    oldest holds; after the newest, the last interval's motion is
    extrapolated, by at most one more interval.
    """
    newest = len(history) - 1
    i = newest
    while i >= 0 and history[i].stamp > time:
        i -= 1
    if i < 0 or newest == 0:  # older than every sample, or only one
        held = history[0] if i < 0 else history[newest]
        return held.pan.position, held.tilt.position
    before, after = (history[i - 1], history[i]) if i == newest else (history[i], history[i + 1])
    span = after.stamp - before.stamp
    if span <= 0.0:
        return after.pan.position, after.tilt.position
    alpha = min((time - before.stamp) / span, 2.0)
    pan = before.pan.position + alpha * (after.pan.position - before.pan.position)
    tilt = before.tilt.position + alpha * (after.tilt.position - before.tilt.position)
    return pan, tilt


class ViewTracker:
    """The per-view state of the tracking task."""

    def __init__(self, view: ViewSettings, rig: RigConfig, period: float, geometry: ViewGeometry) -> None:
        self.name = view.name
        self.intrinsics: CameraIntrinsics = geometry.intrinsics
        self.k_inv = self.intrinsics.inverse_matrix().tolist()  # nested lists: no conversion per frame
        self.mount: HeadMount = geometry.mount
        self.limits = view.limits()
        self.period = period
        self.whole_frame = rig.tracking.self_window == "none"
        self.reacquire_after = rig.tracking.reacquire_after_frames
        self.vision_timeout = rig.tracking.vision_timeout_s
        control = rig.control
        self.controller = GazeController(
            control.kp, control.kd, control.feedforward, derivative_tau=control.derivative_tau_s
        )
        self.pan: SetpointLimiter | None = None
        self.tilt: SetpointLimiter | None = None
        self.heads: deque[HeadState] = deque(maxlen=HISTORY)
        self.sightings: deque[Sighting] = deque(maxlen=HISTORY)
        self.missing: str | None = NO_FRAME  # why no new sighting arrived this cycle, None if one did
        self.last_frame_time = float("-inf")
        self.frames_without_target = 0
        self.command = (0.0, 0.0)  # pan, tilt rad/s
        self.reacquire_requests = 0
        self.lost_frames = 0
        self.unposed_frames = 0  # frames older than the encoder history, not used

    def observe(self, time: float, head: HeadState, frame: FeatureFrame | None) -> BoardRequest:
        """Take in this cycle's head state and frame; return the request for the board.

        Raises ``DeviceFaultError`` when the head reports a fault.
        """
        if head.fault is not None:
            raise DeviceFaultError(f"head {self.name}", head.fault)
        if self.pan is None:
            self.pan = SetpointLimiter(self.limits[0], self.period, head.pan.position)
            self.tilt = SetpointLimiter(self.limits[1], self.period, head.tilt.position)
        self.heads.append(head)
        self.missing = NO_FRAME
        if frame is None:
            if time - self.last_frame_time > self.vision_timeout:
                self.command = (0.0, 0.0)
                self.controller.reset()
            return _KEEP
        if len(self.heads) == HISTORY and frame.exposure_time < self.heads[0].stamp:
            # Exposed before the oldest encoder sample kept (a link that fell behind): the head's
            # pose then is unknown, and the oldest sample held in its place threw 3D estimates off
            # by decimetres.  Not a sighting, and not a sign of life for the vision timeout.
            self.unposed_frames += 1
            self.missing = UNPOSED_FRAME
            return _KEEP
        self.last_frame_time = time
        window = frame.windows[0]
        raw = None if int(window.flags) & _LOST else ellipse_from_moments(window.moments)
        if raw is None:
            self.lost_frames += 1
            self.missing = LOST_TARGET
            self.frames_without_target += 1
            self.command = (0.0, 0.0)
            self.controller.reset()
            if self.frames_without_target >= self.reacquire_after:
                self.frames_without_target = 0
                self.reacquire_requests += 1
                return _REACQUIRE
            return _KEEP
        self.frames_without_target = 0
        self.sightings.append(
            Sighting(
                frame.exposure_time,
                frame.frame_id,
                normalise_ellipse(raw, self.k_inv),
                raw,
                window.frontier,
                window.moments,
                self.whole_frame or bool(int(window.flags) & _REACQUIRING),
            )
        )
        self.missing = None
        error = angular_error(raw.u, raw.v, self.intrinsics)
        velocity = (head.pan.velocity, head.tilt.velocity)
        self.command = self.controller.update(error, frame.exposure_time, velocity)
        return _KEEP

    @property
    def fresh(self) -> bool:
        """A new sighting arrived this cycle."""
        return self.missing is None

    def setpoint(self) -> HeadSetpoint:
        """The limited position setpoint for the next cycle, from the current command."""
        assert self.pan is not None and self.tilt is not None
        pan = self.pan.limit(self.pan.position + self.command[0] * self.period)
        tilt = self.tilt.limit(self.tilt.position + self.command[1] * self.period)
        return HeadSetpoint(pan, tilt)

    def pose_at(self, time: float) -> Pose:
        """``T_rig<-cam`` at ``time`` from the interpolated encoder angles."""
        pan, tilt = interpolate_head(self.heads, time)
        return camera_pose(self.mount, pan, tilt)

    def closest_sighting(self, time: float, tolerance: float) -> Sighting | None:
        """The sighting exposed closest to ``time``, if within ``tolerance`` s."""
        best = None
        for sighting in reversed(self.sightings):
            gap = abs(sighting.exposure_time - time)
            if gap <= tolerance and (best is None or gap < abs(best.exposure_time - time)):
                best = sighting
            elif sighting.exposure_time < time - tolerance:
                break  # older ones are further away still
        return best

    def counters(self) -> dict[str, int]:
        counts = {
            "lost_frames": self.lost_frames,
            "unposed_frames": self.unposed_frames,
            "reacquire_requests": self.reacquire_requests,
        }
        for axis, limiter in (("pan", self.pan), ("tilt", self.tilt)):
            if limiter is not None:
                counts.update({f"{axis}_{k}": v for k, v in limiter.counters().items()})
        return counts


class TrackingTask:
    """The compute phase of the gaze loop; ``step`` is the scheduler's task function."""

    def __init__(self, rig: RigConfig, period: float) -> None:
        # the calibrated geometry where the rig file references calibration files
        geometry = tracking_geometry(rig)
        self.views = tuple(ViewTracker(v, rig, period, g) for v, g in zip(rig.view, geometry, strict=True))
        self.masker = (
            EpipolarMasker(self.views, rig.tracking.mask_dilation_px)  # type: ignore[arg-type]
            if rig.tracking.self_window == "3d"
            else None
        )
        self.period = period
        self.max_ray_gap = rig.tracking.max_ray_gap_m
        self.max_pair_skew = rig.tracking.max_pair_skew_s
        self.perspective_correction = rig.tracking.perspective_correction
        self.covariance = CovarianceWork(rig, self.views)  # type: ignore[arg-type]
        self.shape_filter = ShapeFilter(rig.tracking.shape_filter_s, rig.tracking.vision_timeout_s)
        self.min_vergence_ratio = rig.tracking.min_vergence_ratio
        self.gate = PlausibilityGate(
            GateLimits(*(getattr(rig.tracking, name) for name in GateLimits._fields)),  # same names
            tuple((v.intrinsics.width, v.intrinsics.height) for v in self.views),  # type: ignore[arg-type]
        )
        self.estimates = 0
        self.missed = dict.fromkeys(NO_ESTIMATE_CAUSES, 0)  # cycles without an estimate, by cause
        self._last_pair: tuple[int, int] | None = None
        # (exposure time, T_rig<-cam) of each view in the last pair estimated, for the masker
        self._pair_poses: tuple[tuple[float, Pose], tuple[float, Pose]] = (
            (math.nan, Pose.identity()),
            (math.nan, Pose.identity()),
        )

    def step(self, cycle: Cycle) -> None:
        t = cycle.time
        for view in self.views:
            cycle.requests[view.name] = view.observe(t, cycle.head_states[view.name], cycle.frames[view.name])
            cycle.setpoints[view.name] = view.setpoint()
        cycle.estimate = self._estimate()
        self.covariance.advance()
        first, second = self.views
        if self.masker is not None and (first.fresh or second.fresh) and first.sightings and second.sightings:
            self.masker.update(cycle.requests, *self._newest_poses())

    def _pair(self) -> tuple[Sighting, Sighting] | None:
        """The newest pair of sightings exposed within ``max_pair_skew``, if it is new this cycle."""
        first, second = self.views
        tolerance = self.max_pair_skew
        candidates = []
        if first.fresh and first.sightings:
            own = first.sightings[-1]
            other = second.closest_sighting(own.exposure_time, tolerance)
            if other is not None:
                candidates.append((own, other))
        if second.fresh and second.sightings:
            own = second.sightings[-1]
            other = first.closest_sighting(own.exposure_time, tolerance)
            if other is not None:
                candidates.append((other, own))
        if not candidates:
            return None
        pair = max(candidates, key=lambda p: p[0].exposure_time + p[1].exposure_time)
        ids = (pair[0].frame_id, pair[1].frame_id)
        if ids == self._last_pair:
            return None
        self._last_pair = ids
        return pair

    def _newest_poses(self) -> tuple[Pose, Pose]:
        """Both cameras' poses at their newest sightings' exposure times (the estimate's, if the
        same: they are computed once per cycle)."""
        poses = []
        for view, (exposure, pose) in zip(self.views, self._pair_poses, strict=True):
            newest = view.sightings[-1].exposure_time
            poses.append(pose if newest == exposure else view.pose_at(newest))
        return poses[0], poses[1]

    def _estimate(self) -> TargetEstimate | None:
        """This cycle's estimate, or None with the cause counted in ``self.missed``."""
        pair = self._pair()
        if pair is None:
            return self._miss(self._pairless_cause())
        s1, s2 = pair
        gate = self.gate
        rejection = gate.border(s1, s2)
        if rejection is not None:
            return self._miss(rejection)
        first, second = self.views
        pose1 = first.pose_at(s1.exposure_time)
        pose2 = second.pose_at(s2.exposure_time)
        self._pair_poses = ((s1.exposure_time, pose1), (s2.exposure_time, pose2))
        baseline = relative_pose(pose1, pose2)
        spheroid = estimate_spheroid(
            s1.ellipse,
            s2.ellipse,
            baseline.rotation,
            baseline.translation,
            min_vergence_ratio=self.min_vergence_ratio,
        )
        if spheroid is None:
            return self._miss("no_solution")
        # The correction builds on this first shape: a wild one would move the position by decimetres.
        rejection = gate.implausible(spheroid)
        if rejection is not None:
            return self._miss(rejection)
        if self.perspective_correction:
            # with this pair's own first estimate (perspective.self_corrected_estimate, its first
            # solve not repeated), so that the estimate stays a function of the moments alone,
            # the function whose covariance is propagated (a filtered shape would correct the
            # lateral position better, by an amount no per-pair covariance describes)
            corrected = corrected_estimate(
                s1.ellipse,
                s2.ellipse,
                baseline.rotation,
                baseline.translation,
                spheroid.position_cam1,
                spheroid.axis_cam1,
                spheroid.semi_axes,
            )
            if corrected is not None:
                spheroid = corrected
                rejection = gate.implausible(spheroid)
                if rejection is not None:
                    return self._miss(rejection)
        if spheroid.ray_gap > self.max_ray_gap:
            return self._miss("rejected_ray_gap")
        position = pose1.apply(np.asarray(spheroid.position_cam1))
        time = 0.5 * (s1.exposure_time + s2.exposure_time)  # the mean of the two exposures
        xyz = (float(position[0]), float(position[1]), float(position[2]))
        rejection = gate.follow(time, xyz)
        if rejection is not None:
            return self._miss(rejection)
        self.estimates += 1
        shape = self.shape_filter.update(time, pose1.rotation @ spheroid.axis_cam1, spheroid.semi_axes)
        centroids = ((s1.pixel_ellipse.u, s1.pixel_ellipse.v), (s2.pixel_ellipse.u, s2.pixel_ellipse.v))
        self.covariance.offer(self.estimates, s1, s2, baseline, pose1, time, xyz)
        return TargetEstimate(time, xyz, spheroid, (pose1, pose2), shape, centroids, self.covariance.latest)

    def _miss(self, cause: str) -> None:
        self.missed[cause] += 1

    def _pairless_cause(self) -> str:
        """Why no pair is new: a view without a new sighting says why (the more telling reason of
        the two, ``_PAIRLESS_RANK``); with a new sighting in both, they were not exposed together."""
        first, second = self.views[0].missing, self.views[1].missing
        if first is None:
            return second or UNPAIRED
        if second is None or _PAIRLESS_RANK[first] <= _PAIRLESS_RANK[second]:
            return first
        return second

    def counters(self) -> dict[str, int]:
        """``estimates`` (cycles with one), then each of ``NO_ESTIMATE_CAUSES`` (cycles without one,
        by cause: they add up to the cycles stepped), ``covariance_failures``, the masker's (3D
        self-windowing) and each view's, prefixed ``VIEW.``: ``lost_frames``, ``unposed_frames``,
        ``reacquire_requests`` and the setpoint limiter's clamps per axis."""
        counts = {
            "estimates": self.estimates,
            **self.missed,
            "covariance_failures": self.covariance.failures,
        }
        if self.masker is not None:
            counts.update(self.masker.counters())
        for view in self.views:
            counts.update({f"{view.name}.{k}": v for k, v in view.counters().items()})
        return counts
