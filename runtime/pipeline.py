"""The tracking task: one cycle's host-side compute, from features to setpoints.

Per view (camera + head), every cycle:

    newest frame -> ellipse (tracking.ellipse) -> gaze error (tracking.gaze)
                 -> PD velocity command -> safety.SetpointLimiter -> setpoint
    no target for N frames -> BoardRequest(reacquire=True)   (2D self-window, section 8)
    no frame for vision_timeout -> hold position

and, when both views hold an ellipse exposed within half a period of each
other, the two-view spheroid estimate (tracking.spheroid) with the camera
poses taken from the head encoders interpolated to the exposure time
(section 6).  Everything here is plain arithmetic on the values the cycle
carries: no I/O, no clock.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from drivers.geometry import CameraIntrinsics, HeadMount, Pose, camera_pose, relative_pose
from drivers.types import BoardRequest, FeatureFrame, HeadSetpoint, HeadState, WindowFlags
from runtime.config import RigConfig, ViewSettings
from runtime.safety import SetpointLimiter
from runtime.scheduler import Cycle
from runtime.tracking.ellipse import Ellipse, ellipse_from_moments, normalise_ellipse
from runtime.tracking.gaze import GazeController, angular_error
from runtime.tracking.spheroid import SpheroidEstimate, estimate_spheroid

_REACQUIRE = BoardRequest(reacquire=True)
_LOST = int(WindowFlags.LOST)  # plain int: IntFlag arithmetic is slow in the hot path
_KEEP = BoardRequest()


class TargetEstimate(NamedTuple):
    """The 3D estimate of one cycle."""

    time: float  # exposure time the estimate refers to (mean of the two views), s
    position: tuple[float, float, float]  # target centre in the rig frame, m
    spheroid: SpheroidEstimate  # shape, orientation and ray gap, camera-1 frame
    cameras: tuple[Pose, Pose]  # T_rig<-cam of both views at their exposure times


def interpolate_head(previous: HeadState | None, current: HeadState, time: float) -> tuple[float, float]:
    """(pan, tilt) at ``time``, linear between two encoder samples.

    Extrapolates at most one sample interval either way: beyond that the
    nearer sample's value plus one interval's motion is the best guess.
    """
    if previous is None or current.stamp <= previous.stamp:
        return current.pan.position, current.tilt.position
    alpha = (time - previous.stamp) / (current.stamp - previous.stamp)
    alpha = min(max(alpha, -1.0), 2.0)
    pan = previous.pan.position + alpha * (current.pan.position - previous.pan.position)
    tilt = previous.tilt.position + alpha * (current.tilt.position - previous.tilt.position)
    return pan, tilt


class ViewTracker:
    """The per-view state of the tracking task."""

    def __init__(self, view: ViewSettings, rig: RigConfig, period: float) -> None:
        self.name = view.name
        self.intrinsics: CameraIntrinsics = view.camera.intrinsics()
        self.k_inv = self.intrinsics.inverse_matrix().tolist()  # nested lists: no conversion per frame
        self.mount: HeadMount = view.mount.mount()
        self.limits = view.limits()
        self.period = period
        self.reacquire_after = rig.tracking.reacquire_after_frames
        self.vision_timeout = rig.tracking.vision_timeout_s
        control = rig.control
        self.controller = GazeController(
            control.kp, control.kd, control.feedforward, derivative_tau=control.derivative_tau_s
        )
        self.pan: SetpointLimiter | None = None
        self.tilt: SetpointLimiter | None = None
        self.previous_head: HeadState | None = None
        self.head: HeadState | None = None
        self.ellipse: Ellipse | None = None  # normalised, of the newest frame with a target
        self.exposure_time = float("-inf")
        self.fresh = False  # a new ellipse arrived this cycle
        self.last_frame_time = float("-inf")
        self.frames_without_target = 0
        self.command = (0.0, 0.0)  # pan, tilt rad/s
        self.reacquire_requests = 0
        self.lost_frames = 0

    def observe(self, time: float, head: HeadState, frame: FeatureFrame | None) -> BoardRequest:
        """Take in this cycle's head state and frame; return the request for the board."""
        if self.pan is None:
            self.pan = SetpointLimiter(self.limits[0], self.period, head.pan.position)
            self.tilt = SetpointLimiter(self.limits[1], self.period, head.tilt.position)
        self.previous_head, self.head = self.head, head
        self.fresh = False
        if frame is None:
            if time - self.last_frame_time > self.vision_timeout:
                self.command = (0.0, 0.0)
                self.controller.reset()
            return _KEEP
        self.last_frame_time = time
        window = frame.windows[0]
        raw = None if int(window.flags) & _LOST else ellipse_from_moments(window.moments)
        if raw is None:
            self.lost_frames += 1
            self.frames_without_target += 1
            self.command = (0.0, 0.0)
            self.controller.reset()
            if self.frames_without_target >= self.reacquire_after:
                self.frames_without_target = 0
                self.reacquire_requests += 1
                return _REACQUIRE
            return _KEEP
        self.frames_without_target = 0
        self.ellipse = normalise_ellipse(raw, self.k_inv)
        self.exposure_time = frame.exposure_time
        self.fresh = True
        error = angular_error(raw.u, raw.v, self.intrinsics)
        velocity = (head.pan.velocity, head.tilt.velocity)
        self.command = self.controller.update(error, frame.exposure_time, velocity)
        return _KEEP

    def setpoint(self) -> HeadSetpoint:
        """The limited position setpoint for the next cycle, from the current command."""
        assert self.pan is not None and self.tilt is not None
        pan = self.pan.limit(self.pan.position + self.command[0] * self.period)
        tilt = self.tilt.limit(self.tilt.position + self.command[1] * self.period)
        return HeadSetpoint(pan, tilt)

    def pose_at(self, time: float) -> Pose:
        """``T_rig<-cam`` at ``time`` from the interpolated encoder angles."""
        assert self.head is not None
        pan, tilt = interpolate_head(self.previous_head, self.head, time)
        return camera_pose(self.mount, pan, tilt)

    def counters(self) -> dict[str, int]:
        counts = {"lost_frames": self.lost_frames, "reacquire_requests": self.reacquire_requests}
        for axis, limiter in (("pan", self.pan), ("tilt", self.tilt)):
            if limiter is not None:
                counts.update({f"{axis}_{k}": v for k, v in limiter.counters().items()})
        return counts


class TrackingTask:
    """The compute phase of the gaze loop; ``step`` is the scheduler's task function."""

    def __init__(self, rig: RigConfig, period: float) -> None:
        self.views = tuple(ViewTracker(v, rig, period) for v in rig.view)
        self.period = period
        self.max_ray_gap = rig.tracking.max_ray_gap_m
        self.estimates = 0
        self.rejected_ray_gap = 0
        self.no_solution = 0

    def step(self, cycle: Cycle) -> None:
        t = cycle.time
        for view in self.views:
            cycle.requests[view.name] = view.observe(t, cycle.head_states[view.name], cycle.frames[view.name])
            cycle.setpoints[view.name] = view.setpoint()
        cycle.estimate = self._estimate()

    def _estimate(self) -> TargetEstimate | None:
        first, second = self.views
        if not (first.fresh or second.fresh) or first.ellipse is None or second.ellipse is None:
            return None
        if abs(first.exposure_time - second.exposure_time) > 0.5 * self.period:
            return None
        pose1 = first.pose_at(first.exposure_time)
        pose2 = second.pose_at(second.exposure_time)
        baseline = relative_pose(pose1, pose2)
        spheroid = estimate_spheroid(first.ellipse, second.ellipse, baseline.rotation, baseline.translation)
        if spheroid is None:
            self.no_solution += 1
            return None
        if spheroid.ray_gap > self.max_ray_gap:
            self.rejected_ray_gap += 1
            return None
        self.estimates += 1
        position = pose1.apply(np.asarray(spheroid.position_cam1))
        time = 0.5 * (first.exposure_time + second.exposure_time)
        xyz = (float(position[0]), float(position[1]), float(position[2]))
        return TargetEstimate(time, xyz, spheroid, (pose1, pose2))

    def counters(self) -> dict[str, int]:
        counts = {
            "estimates": self.estimates,
            "rejected_ray_gap": self.rejected_ray_gap,
            "no_solution": self.no_solution,
        }
        for view in self.views:
            counts.update({f"{view.name}.{k}": v for k, v in view.counters().items()})
        return counts
