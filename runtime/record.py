"""Recorders: what the record phase does with each finished cycle.

``DigestRecorder`` hashes every cycle's inputs and outputs into one sha256,
the run's fingerprint: two virtual-clock runs of the same rig and seed give
the same digest, on any machine with IEEE-754 doubles.  Canonical form, per
cycle, little-endian, views in rig-file order::

    cycle      int64 index, float64 nominal time
    per view   uint8 has_frame; if 1: int64 frame_id, float64 exposure_time,
                   uint16 window count, per window 6 x int64 moments (m00 m10
                   m01 m20 m11 m02) + uint32 flags + 4 x int32 frontier points
                   (f_max_u f_max_v f_min_u f_min_v; -1 each when none)
               5 x float64 head state (stamp, pan pos, pan vel, tilt pos, tilt vel)
               2 x float64 setpoint (pan, tilt)
               uint8 reacquire request
               uint8 has_mask; if 1: 8 x float64 (epipole u v, line1 a b c,
                   line2 a b c) + uint8 dilation_px
    estimate   uint8 has_estimate; if 1: 10 x float64: time, x, y, z (rig frame),
               ray gap, a_s, b_s, axis (3, camera-1 frame)

The same bytes are what a recording's writer receives of each cycle (``runtime.recording``).

``TruthMetrics`` compares against a simulator's ground truth, when there is one.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Callable, Sequence

import numpy as np

from drivers.geometry import gaze_offset_px
from drivers.interfaces import GroundTruthSource
from runtime.pipeline import TrackingTask
from runtime.scheduler import Cycle

_CYCLE = struct.Struct("<qd")
_FRAME = struct.Struct("<BqdH")
_WINDOW = struct.Struct("<6qI4i")
NO_FRONTIER = (-1, -1, -1, -1)  # a window without frontier points
_VIEW_OUT = struct.Struct("<5d2dB")
_NO_FRAME = b"\x00"
_MASK = struct.Struct("<B8dB")
_NO_MASK = b"\x00"
_ESTIMATE = struct.Struct("<B10d")
_NO_ESTIMATE = b"\x00"


def pack_cycle(cycle: Cycle, view_names: tuple[str, ...]) -> bytes:
    """``cycle`` in the canonical form of the module docstring (``runtime.recording.stream``
    unpacks it)."""
    parts = [_CYCLE.pack(cycle.index, cycle.time)]
    add = parts.append
    for name in view_names:
        frame = cycle.frames[name]
        if frame is None:
            add(_NO_FRAME)
        else:
            add(_FRAME.pack(1, frame.frame_id, frame.exposure_time, len(frame.windows)))
            for window in frame.windows:
                add(_WINDOW.pack(*window.moments, int(window.flags), *(window.frontier or NO_FRONTIER)))
        s = cycle.head_states[name]
        sp = cycle.setpoints[name]
        request = cycle.requests[name]
        add(
            _VIEW_OUT.pack(
                s.stamp, s.pan.position, s.pan.velocity, s.tilt.position, s.tilt.velocity, sp.pan, sp.tilt,
                request.reacquire,
            )
        )  # fmt: skip
        mask = request.mask
        add(
            _NO_MASK
            if mask is None
            else _MASK.pack(1, *mask.epipole, *mask.line1, *mask.line2, mask.dilation_px)
        )
    estimate = cycle.estimate
    if estimate is None:
        add(_NO_ESTIMATE)
    else:
        shape = estimate.spheroid
        add(
            _ESTIMATE.pack(
                1, estimate.time, *estimate.position, shape.ray_gap, *shape.semi_axes, *shape.axis_cam1
            )
        )
    return b"".join(parts)


class DigestRecorder:
    """sha256 over every cycle in the canonical form of the module docstring.

    ``sinks`` get each cycle's canonical bytes too (a recording takes them from here rather than
    packing the cycle twice).
    """

    def __init__(
        self, view_names: tuple[str, ...], sinks: Sequence[Callable[[Cycle, bytes], None]] = ()
    ) -> None:
        self.view_names = view_names
        self.sinks = tuple(sinks)
        self._hash = hashlib.sha256()

    def record(self, cycle: Cycle) -> None:
        packed = pack_cycle(cycle, self.view_names)
        self._hash.update(packed)
        for sink in self.sinks:
            sink(cycle, packed)

    def hexdigest(self) -> str:
        return self._hash.hexdigest()


class TruthMetrics:
    """Position and gaze errors against the simulator's ground truth, at every 3D estimate.

    * position error: ``|estimate - truth|`` at the estimate's exposure time;
      as a percentage of the target's range, measured from the midpoint of
      the head bases.
    * gaze error: distance in pixels from the principal point to the true
      target centre projected through each camera, at the pose the estimate
      used (the heads' encoders at the frames' exposure time).  Cycles
      without an estimate add no sample; ``estimates_compared`` says how many.
    """

    def __init__(self, truth: GroundTruthSource, task: TrackingTask) -> None:
        self.truth = truth
        self.intrinsics = tuple(v.intrinsics for v in task.views)
        self.origin = np.mean([v.mount.base.translation for v in task.views], axis=0).tolist()
        self.position_sq = 0.0
        self.position_pct_sq = 0.0
        self.gaze_sq = 0.0
        self.gaze_samples = 0
        self.compared = 0
        self.target_behind_camera = 0
        self.worst = (0.0, math.nan)  # (largest position error m, its estimate's time s)

    def record(self, cycle: Cycle) -> None:
        estimate = cycle.estimate
        if estimate is None:
            return
        # Plain floats: a dozen numpy calls on 3-vectors would cost more than the rest of this.
        cx, cy, cz = self.truth.target_truth(estimate.time).position
        ex, ey, ez = estimate.position[0] - cx, estimate.position[1] - cy, estimate.position[2] - cz
        rx, ry, rz = cx - self.origin[0], cy - self.origin[1], cz - self.origin[2]
        error_sq = ex * ex + ey * ey + ez * ez
        if error_sq > self.worst[0] ** 2:
            self.worst = (math.sqrt(error_sq), estimate.time)
        self.position_sq += error_sq
        self.position_pct_sq += error_sq / (rx * rx + ry * ry + rz * rz)
        self.compared += 1
        for pose, k in zip(estimate.cameras, self.intrinsics, strict=True):
            offset = gaze_offset_px(pose, k, (cx, cy, cz))
            if offset is None:
                self.target_behind_camera += 1
                continue
            du, dv = offset
            self.gaze_sq += du * du + dv * dv
            self.gaze_samples += 1

    ERRORS = (
        "position_rms_error_m",
        "position_rms_error_pct",
        "position_max_error_m",
        "position_max_error_at_s",
        "gaze_rms_error_px",
    )
    """The error figures of ``summary``: a run without ground truth reports each as None."""

    def summary(self) -> dict[str, float | int | None]:
        n = self.compared
        return {
            "position_rms_error_m": math.sqrt(self.position_sq / n) if n else None,
            "position_rms_error_pct": 100.0 * math.sqrt(self.position_pct_sq / n) if n else None,
            # the RMS is only as good as its worst estimate: say which and when
            "position_max_error_m": self.worst[0] if n else None,
            "position_max_error_at_s": self.worst[1] if n else None,
            "gaze_rms_error_px": math.sqrt(self.gaze_sq / self.gaze_samples) if self.gaze_samples else None,
            "estimates_compared": n,
            "target_behind_camera": self.target_behind_camera,
        }
