"""A recording's topics: names, frame ids, types, and how each record becomes messages.

Every message's log time is the cycle it was produced in (nanoseconds on the run's clock);
headers carry the time the data refers to.  Per view ``V`` (rig-file order):

====================================  ===================================  ==============
topic                                 type                                 when
====================================  ===================================  ==============
``/gazeloop/V/frame``                 gazeloop_msgs/msg/FeatureFrame       every cycle
``/gazeloop/V/head``                  gazeloop_msgs/msg/HeadState          every cycle
``/gazeloop/V/request``               gazeloop_msgs/msg/BoardRequest       every cycle
``/gazeloop/joint_states``            sensor_msgs/msg/JointState           every cycle
``/gazeloop/joint_setpoints``         sensor_msgs/msg/JointState           every cycle
``/gazeloop/estimate``                gazeloop_msgs/msg/TargetEstimate     with an estimate
``/gazeloop/target_pose``             geometry_msgs/msg/PoseWithCovarianceStamped  with one
``/gazeloop/truth``                   gazeloop_msgs/msg/TargetTruth        each truth asked
``/gazeloop/truth_pose``              geometry_msgs/msg/PoseStamped        each truth asked
``/gazeloop/timing``                  gazeloop_msgs/msg/CycleTiming        every cycle
``/gazeloop/events``                  rcl_interfaces/msg/Log               each event
``/diagnostics``                      diagnostic_msgs/msg/DiagnosticArray  1 s, end
====================================  ===================================  ==============
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from drivers.types import TargetTruth
from runtime.recording import cdr
from runtime.recording.schemas import typestore
from runtime.recording.stream import CycleRecord

RIG_FRAME = "rig"
FRAME = "gazeloop_msgs/msg/FeatureFrame"
HEAD = "gazeloop_msgs/msg/HeadState"
REQUEST = "gazeloop_msgs/msg/BoardRequest"
ESTIMATE = "gazeloop_msgs/msg/TargetEstimate"
TRUTH = "gazeloop_msgs/msg/TargetTruth"
TIMING = "gazeloop_msgs/msg/CycleTiming"
JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE = "geometry_msgs/msg/PoseStamped"
LOG = "rcl_interfaces/msg/Log"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"

Write = Callable[[bytes, int], None]
"""Writes one message's CDR bytes at a log time in ns."""


def view_topic(view: str, what: str) -> str:
    return f"/gazeloop/{view}/{what}"


def joint_names(views: tuple[str, ...]) -> list[str]:
    return [f"{v}_{axis}" for v in views for axis in ("pan", "tilt")]


class Topics:
    """The channels of one recording; ``channel(topic, typename)`` makes a writer for a topic."""

    OPTIONAL = (
        ("/gazeloop/estimate", ESTIMATE),
        ("/gazeloop/target_pose", POSE_COV),
        ("/gazeloop/truth", TRUTH),
        ("/gazeloop/truth_pose", POSE),
        ("/gazeloop/events", LOG),
        ("/diagnostics", DIAGNOSTICS),
    )
    """Channels a run may never use (no estimate, no simulator): a recording makes them on first
    use; a live view at once (a client subscribing to a channel the server is still adding is
    refused)."""

    def __init__(
        self, views: tuple[str, ...], channel: Callable[[str, str], Write], *, all_at_once: bool = False
    ) -> None:
        self.views = views
        self._channel = channel
        self._per_view = [
            (
                cdr.FeatureFrameEncoder(f"{v}_camera"),
                channel(view_topic(v, "frame"), FRAME),
                cdr.HeadStateEncoder(f"{v}_head"),
                channel(view_topic(v, "head"), HEAD),
                cdr.BoardRequestEncoder(f"{v}_camera"),
                channel(view_topic(v, "request"), REQUEST),
            )
            for v in views
        ]
        names = joint_names(views)
        self._joints = cdr.JointStateEncoder("", names)
        self._joint_states = channel("/gazeloop/joint_states", JOINT_STATE)
        self._joint_setpoints = channel("/gazeloop/joint_setpoints", JOINT_STATE)
        self._timing_encoder = cdr.CycleTimingEncoder("")
        self._timing = channel("/gazeloop/timing", TIMING)
        self._estimate_encoder = cdr.TargetEstimateEncoder(RIG_FRAME)
        self._pose_cov_encoder = cdr.PoseEncoder(RIG_FRAME, covariance=True)
        self._pose_encoder = cdr.PoseEncoder(RIG_FRAME, covariance=False)
        self._truth_encoder = cdr.TargetTruthEncoder(RIG_FRAME)
        self._lazy: dict[str, Write] = {}
        if all_at_once:
            for topic, typename in self.OPTIONAL:
                self._lazily(topic, typename)
        self.time = 0.0
        self._time_ns = 0

    def _lazily(self, topic: str, typename: str) -> Write:
        """Channels of what a run may never have (no estimate, no truth): made on first use."""
        found = self._lazy.get(topic)
        if found is None:
            found = self._lazy[topic] = self._channel(topic, typename)
        return found

    def write_cycle(self, c: CycleRecord) -> None:
        t, index = c.time, c.index
        self.time, self._time_ns = t, round(t * 1e9)
        ns = self._time_ns
        positions, velocities, setpoints = [], [], []
        for (frame_enc, frame, head_enc, head, req_enc, request), view in zip(
            self._per_view, c.views, strict=True
        ):
            frame(frame_enc.encode(t, index, view.frame), ns)
            head(head_enc.encode(t, index, view.head), ns)
            request(req_enc.encode(t, index, view.request), ns)
            s = view.head
            positions += (s.pan.position, s.tilt.position)
            velocities += (s.pan.velocity, s.tilt.velocity)
            setpoints += (view.setpoint.pan, view.setpoint.tilt)
        self._joint_states(self._joints.encode(t, positions, velocities), ns)
        self._joint_setpoints(self._joints.encode(t, setpoints), ns)

    def write_estimate(self, c: CycleRecord, extra: tuple[Any, ...]) -> None:
        assert c.estimate is not None
        filtered, samples, centroids = extra[0:5], extra[5], extra[6:10]
        covariance = extra[11:24] if extra[10] else None
        ns = self._time_ns
        self._lazily("/gazeloop/estimate", ESTIMATE)(
            self._estimate_encoder.encode(c.index, c.estimate, filtered, samples, centroids, covariance), ns
        )
        time, position = c.estimate[0], c.estimate[1:4]
        cov = covariance[4:13] if covariance is not None else None
        self._lazily("/gazeloop/target_pose", POSE_COV)(
            self._pose_cov_encoder.encode(time, position, filtered[0:3], cov), ns
        )

    def write_timing(self, index: int, lateness: int, compute: int, total: int, missed: bool) -> None:
        self._timing(
            self._timing_encoder.encode(self.time, index, lateness, compute, total, missed), self._time_ns
        )

    def write_truth(self, time: float, truth: TargetTruth) -> None:
        ns = self._time_ns
        self._lazily("/gazeloop/truth", TRUTH)(self._truth_encoder.encode(time, truth), ns)
        self._lazily("/gazeloop/truth_pose", POSE)(
            self._pose_encoder.encode(time, truth.position, truth.axis), ns
        )

    def write_event(self, event: Mapping[str, Any]) -> None:
        store = typestore()
        sec, nanosec = cdr.stamp(float(event["time"]))
        msg = store.types[LOG](
            stamp=store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
            level=_ros_level(int(event["level"])),
            name=str(event["name"]),
            msg=str(event["msg"]),
            file="",
            function="",
            line=0,
        )
        self._lazily("/gazeloop/events", LOG)(bytes(store.serialize_cdr(msg, LOG)), self._time_ns)

    def write_counters(self, value: Mapping[str, Any]) -> None:
        store = typestore()
        types = store.types
        sec, nanosec = cdr.stamp(float(value["time"]))
        statuses = [
            types["diagnostic_msgs/msg/DiagnosticStatus"](
                level=0,  # OK: counters, not a health judgement
                name=f"gazeloop/{device}",
                message="",
                hardware_id=device,
                values=[
                    types["diagnostic_msgs/msg/KeyValue"](key=k, value=str(v)) for k, v in counts.items()
                ],
            )
            for device, counts in value["counters"].items()
        ]
        header = types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=""
        )
        msg = types[DIAGNOSTICS](header=header, status=statuses)
        self._lazily("/diagnostics", DIAGNOSTICS)(bytes(store.serialize_cdr(msg, DIAGNOSTICS)), self._time_ns)


def _ros_level(python_level: int) -> int:
    """rcl_interfaces/Log's level (10 debug .. 50 fatal) of a Python logging level: the same numbers."""
    return min(50, max(10, python_level - python_level % 10))
