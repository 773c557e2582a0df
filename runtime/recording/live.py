"""The live view: the Foxglove WebSocket protocol served from the writer process.

``LiveSink`` serves, with ``foxglove-sdk``'s server, the recording's channels thinned to
``LIVE_HZ`` per topic (events and diagnostics whole), and what a person watching wants:

* ``/gazeloop/scene`` (``foxglove.SceneUpdate``, frame ``rig``): each head's base, its camera's
  frustum at the measured angles and its viewing ray through the target's centroid; the
  estimated spheroid, its 3-sigma position ellipsoid, and the simulator's true target;
* ``/gazeloop/tf`` (``foxglove.FrameTransforms``): ``rig`` to each ``V_camera``;
* per view ``/gazeloop/V/image`` (``foxglove.RawImage``, a blank canvas the size of the sensor:
  the chip sends no image) and ``/gazeloop/V/annotations`` (``foxglove.ImageAnnotations``): the
  tracked window's ellipse, its frontier points, the 3D self-window's two lines, and its state;
* ``/gazeloop/live/errors`` (JSON): each estimate's position error against the truth, and per
  view the gaze error (px from the image centre to the true target at the measured angles),
  when a simulator knows it, for plots.

It runs in the writer process, which the loop feeds through a pipe and never waits for; a
client that reads slowly loses its oldest messages in the server (``BACKLOG`` per client).
"""

from __future__ import annotations

import json
import logging
import math
import re
import threading
from collections.abc import Callable
from typing import Any

import foxglove
import numpy as np
from foxglove import messages as fm
from foxglove.channels import (
    FrameTransformsChannel,
    ImageAnnotationsChannel,
    RawImageChannel,
    SceneUpdateChannel,
)

from drivers.geometry import camera_pose, gaze_offset_px
from drivers.types import FeatureFrame, TargetTruth, WindowFlags
from runtime.config import RigConfig, parse_rig
from runtime.recording.cdr import x_onto
from runtime.recording.metadata import RIG_ATTACHMENT
from runtime.recording.stream import CycleRecord
from runtime.tracking.ellipse import ellipse_from_moments

LIVE_HZ = 30.0
"""The most a live topic carries per second (the recording keeps every cycle)."""
IMAGE_HZ = 5.0
"""The blank canvas under the image annotations, per view."""
BACKLOG = 256
"""Messages held per client before the oldest are dropped (a slow client never slows the loop)."""
STOP_S = 2.0
"""The longest the writer waits for the server to stop before it exits anyway (closing its sockets)."""
_LOSSY_LOGGER = "foxglove.websocket.connected_client.send_lossy"
"""Where foxglove-sdk reports a client's full outbox (it drops, and does not count, what follows)."""
_UNTHINNED = ("/gazeloop/events", "/diagnostics")
_FRUSTUM_M = 0.08
_RAY_M = 1.2


class LiveSink:
    """The live view's server; a writer-process sink (``runtime.recording.writer.Sink``)."""

    all_at_once = True  # every channel before the server starts: a subscription is never refused

    def __init__(self, host: str, port: int, views: tuple[str, ...]) -> None:
        self.host, self.wanted_port = host, port
        self.context = foxglove.Context()
        self.server: Any = None
        self.port: int | None = None
        self._channels: dict[str, foxglove.Channel] = {}
        self._last: dict[str, int] = {}
        self._gap_ns = round(1e9 / LIVE_HZ)
        self._image_gap_ns = round(1e9 / IMAGE_HZ)
        self.rig: RigConfig | None = None
        self.scene = SceneUpdateChannel("/gazeloop/scene", context=self.context)
        self.tf = FrameTransformsChannel("/gazeloop/tf", context=self.context)
        self.errors = foxglove.Channel(
            "/gazeloop/live/errors", schema={"type": "object"}, context=self.context
        )
        self._images = {
            view: (
                RawImageChannel(f"/gazeloop/{view}/image", context=self.context),
                ImageAnnotationsChannel(f"/gazeloop/{view}/annotations", context=self.context),
            )
            for view in views
        }
        self._lag = _LagCounter()
        self._estimate: tuple[CycleRecord, tuple[Any, ...]] | None = None
        self._truth: TargetTruth | None = None
        self.messages = 0

    # ---- the recording's channels, thinned

    def channel(self, topic: str, typename: str) -> Callable[[bytes, int], None]:
        schema = foxglove.Schema(name=typename, encoding="ros2msg", data=_schema(typename))
        channel = self._channels[topic] = foxglove.Channel(
            topic, message_encoding="cdr", schema=schema, context=self.context
        )
        every = 0 if topic in _UNTHINNED else self._gap_ns

        def write(data: bytes, log_time_ns: int) -> None:
            if log_time_ns - self._last.get(topic, -every) >= every:
                self._last[topic] = log_time_ns
                channel.log(data, log_time=log_time_ns)
                self.messages += 1

        return write

    def metadata(self, name: str, data: dict[str, str]) -> None:
        pass  # a recording's; a viewer has the channels

    def attach(self, name: str, media_type: str, data: bytes, time_ns: int) -> None:
        if name == RIG_ATTACHMENT:
            self.rig = parse_rig(data.decode(), RIG_ATTACHMENT)

    # ---- what the scene is drawn from

    def estimate(self, record: CycleRecord, extra: tuple[Any, ...]) -> None:
        self._estimate = (record, extra)

    def truth(self, time: float, truth: TargetTruth) -> None:
        self._truth = truth
        if self._estimate is not None and self._estimate[0].estimate is not None:
            estimated = self._estimate[0].estimate
            ns = round(self._estimate[0].time * 1e9)
            due = ns - self._last.get("/gazeloop/live/errors", -self._gap_ns) >= self._gap_ns
            if estimated[0] == time and due:  # the metrics asked for the estimate's own time
                self._last["/gazeloop/live/errors"] = ns
                errors = {"time": time, "position_error_m": math.dist(estimated[1:4], truth.position)}
                errors.update(self._gaze_errors(self._estimate[0], truth))
                self.errors.log(json.dumps(errors), log_time=ns)

    def _gaze_errors(self, record: CycleRecord, truth: TargetTruth) -> dict[str, float | None]:
        """Per view, how far from the image centre the true target is at the measured angles (px)."""
        if self.rig is None:
            return {}
        errors: dict[str, float | None] = {}
        for view, c in zip(self.rig.view, record.views, strict=True):
            pose = camera_pose(view.mount.mount(), c.head.pan.position, c.head.tilt.position)
            offset = gaze_offset_px(pose, view.camera.intrinsics(), tuple(truth.position))
            errors[f"gaze_error_{view.name}_px"] = None if offset is None else math.hypot(*offset)
        return errors

    def cycle(self, record: CycleRecord) -> None:
        ns = round(record.time * 1e9)
        if self.rig is None or ns - self._last.get("/gazeloop/scene", -self._gap_ns) < self._gap_ns:
            return
        self._last["/gazeloop/scene"] = ns
        stamp = _stamp(record.time)
        poses = [
            camera_pose(view.mount.mount(), c.head.pan.position, c.head.tilt.position)
            for view, c in zip(self.rig.view, record.views, strict=True)
        ]
        self.tf.log(
            fm.FrameTransforms(
                transforms=[
                    fm.FrameTransform(
                        timestamp=stamp,
                        parent_frame_id="rig",
                        child_frame_id=f"{view.name}_camera",
                        translation=_vector(pose.translation),
                        rotation=_quaternion(pose.rotation),
                    )
                    for view, pose in zip(self.rig.view, poses, strict=True)
                ]
            ),
            log_time=ns,
        )
        self.scene.log(fm.SceneUpdate(entities=self._entities(record, poses, stamp)), log_time=ns)
        if ns - self._last.get("image", -self._image_gap_ns) >= self._image_gap_ns:
            self._last["image"] = ns
            for view in self.rig.view:
                k = view.camera.intrinsics()
                self._images[view.name][0].log(
                    fm.RawImage(
                        timestamp=stamp,
                        frame_id=f"{view.name}_camera",
                        width=k.width,
                        height=k.height,
                        encoding="mono8",
                        step=k.width,
                        data=bytes([24]) * (k.width * k.height),
                    ),
                    log_time=ns,
                )
        for view, c in zip(self.rig.view, record.views, strict=True):
            self._images[view.name][1].log(_annotations(c.frame, c.request.mask, stamp, view), log_time=ns)
        self.messages += 3 + 2 * len(self.rig.view)

    def _entities(self, record: CycleRecord, poses: list[Any], stamp: Any) -> list[fm.SceneEntity]:
        assert self.rig is not None
        entities = []
        for view, pose, c in zip(self.rig.view, poses, record.views, strict=True):
            k = view.camera.intrinsics()
            origin = pose.translation
            lines = []
            corners = [(0, 0), (k.width, 0), (k.width, k.height), (0, k.height)]
            far = [origin + pose.rotation @ _ray(k, u, v) * _FRUSTUM_M for u, v in corners]
            for i, point in enumerate(far):
                lines += [origin, point, point, far[(i + 1) % 4]]
            centroid = _centroid(c.frame)
            if centroid is not None:
                lines += [origin, origin + pose.rotation @ _ray(k, *centroid) * _RAY_M]
            base = view.mount.mount().base.translation
            entities.append(
                fm.SceneEntity(
                    timestamp=stamp,
                    frame_id="rig",
                    id=f"head_{view.name}",
                    cubes=[
                        fm.CubePrimitive(
                            pose=fm.Pose(position=_vector(base), orientation=_quaternion(np.eye(3))),
                            size=fm.Vector3(x=0.03, y=0.03, z=0.03),
                            color=_color(0.6, 0.6, 0.6, 1),
                        )
                    ],
                    lines=[
                        fm.LinePrimitive(
                            type=fm.LinePrimitiveLineType.LineList,
                            thickness=2,
                            scale_invariant=True,
                            points=[_point(p) for p in lines],
                            color=_color(0.2, 0.7, 1.0, 1),
                        )
                    ],
                )
            )
        if self._estimate is not None and self._estimate[0].estimate is not None:
            estimate, extra = self._estimate[0].estimate, self._estimate[1]
            position, axis, semi = estimate[1:4], extra[0:3], extra[3:5]
            spheres = [
                fm.SpherePrimitive(
                    pose=fm.Pose(position=_vector(position), orientation=_quat(x_onto(axis))),
                    size=fm.Vector3(x=2 * semi[0], y=2 * semi[1], z=2 * semi[1]),
                    color=_color(0.1, 0.4, 1.0, 0.8),
                )
            ]
            if extra[10]:
                covariance = np.asarray(extra[15:24]).reshape(3, 3)
                values, vectors = np.linalg.eigh(covariance)
                if np.linalg.det(vectors) < 0:
                    vectors[:, 0] = -vectors[:, 0]
                size = 6.0 * np.sqrt(np.maximum(values, 0.0))  # 3 sigma either side
                spheres.append(
                    fm.SpherePrimitive(
                        pose=fm.Pose(position=_vector(position), orientation=_quaternion(vectors)),
                        size=fm.Vector3(x=float(size[0]), y=float(size[1]), z=float(size[2])),
                        color=_color(1.0, 0.6, 0.1, 0.35),
                    )
                )
            entities.append(fm.SceneEntity(timestamp=stamp, frame_id="rig", id="estimate", spheres=spheres))
        if self._truth is not None:
            truth = self._truth
            entities.append(
                fm.SceneEntity(
                    timestamp=stamp,
                    frame_id="rig",
                    id="truth",
                    spheres=[
                        fm.SpherePrimitive(
                            pose=fm.Pose(
                                position=_vector(truth.position), orientation=_quat(x_onto(truth.axis))
                            ),
                            size=fm.Vector3(
                                x=2 * truth.semi_axes[0], y=2 * truth.semi_axes[1], z=2 * truth.semi_axes[1]
                            ),
                            color=_color(0.2, 0.9, 0.3, 0.3),
                        )
                    ],
                )
            )
        return entities

    def start(self) -> None:
        """Serve, once every channel is made (``Topics`` has made the recording's)."""
        lossy = logging.getLogger(_LOSSY_LOGGER)
        lossy.addHandler(self._lag)
        lossy.setLevel(logging.INFO)
        root = logging.getLogger()
        if not root.handlers:  # else the SDK's basicConfig would print its INFO lines on the run's stderr
            root.addHandler(logging.NullHandler())
        foxglove.set_log_level("INFO")  # the SDK's records, into Python logging, where _lag counts them
        self.server = foxglove.start_server(
            name="gazeloop", host=self.host, port=self.wanted_port, context=self.context,
            message_backlog_size=BACKLOG,
        )  # fmt: skip
        self.port = self.server.port

    def close(self) -> None:
        """Stop serving, waiting at most ``STOP_S``: the server's stop waits on a client that
        stopped reading (tens of seconds), and the run's shutdown must not."""
        if self.server is not None:
            stopping = threading.Thread(target=self.server.stop, daemon=True)
            stopping.start()
            stopping.join(STOP_S)
        logging.getLogger(_LOSSY_LOGGER).removeHandler(self._lag)

    def report(self) -> dict[str, Any]:
        return {
            "live_port": self.port,
            "live_messages": self.messages,
            "live_lagging_clients": sorted(self._lag.clients),
            "live_full_outboxes": self._lag.reports,
        }


class _LagCounter(logging.Handler):
    """Counts foxglove-sdk's reports of a full outbox, and the clients they name."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.reports = 0
        self.clients: set[str] = set()

    def emit(self, record: logging.LogRecord) -> None:
        found = re.search(r"client (\S+) full", record.getMessage())
        if found:
            self.reports += 1
            self.clients.add(found.group(1))


def _schema(typename: str) -> bytes:
    from runtime.recording.schemas import schema_text

    return schema_text(typename).encode()


def _vector(v: Any) -> fm.Vector3:
    return fm.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _point(v: Any) -> fm.Point3:
    return fm.Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _color(r: float, g: float, b: float, a: float) -> fm.Color:
    return fm.Color(r=r, g=g, b=b, a=a)


def _quat(q: tuple[float, float, float, float]) -> fm.Quaternion:
    return fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])


def _stamp(seconds: float) -> fm.Timestamp:
    sec, nsec = divmod(round(seconds * 1e9), 1_000_000_000)
    return fm.Timestamp(sec, nsec)


def _quaternion(rotation: Any) -> fm.Quaternion:
    """The unit quaternion of a proper rotation matrix."""
    m = np.asarray(rotation, dtype=float)
    w = math.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    return fm.Quaternion(x=x, y=y, z=z, w=w)


def _ray(k: Any, u: float, v: float) -> np.ndarray:
    """The camera-frame direction (z = 1) of pixel (u, v)."""
    return k.inverse_matrix() @ np.array([u, v, 1.0])


def _centroid(frame: FeatureFrame | None) -> tuple[float, float] | None:
    ellipse = None if frame is None or not frame.windows else ellipse_from_moments(frame.windows[0].moments)
    return None if ellipse is None else (ellipse.u, ellipse.v)


_WHITE, _RED, _ORANGE, _CYAN = (
    (1.0, 1.0, 1.0, 1.0),
    (1.0, 0.25, 0.25, 1.0),
    (1.0, 0.6, 0.1, 1.0),
    (0.2, 0.8, 1.0, 1.0),
)


def _annotations(
    frame: FeatureFrame | None, mask: Any, stamp: fm.Timestamp, view: Any
) -> fm.ImageAnnotations:
    """The tracked window's ellipse (2 sigma of its pixels) and frontier points, the 3D mask's two
    lines, and a word for its state, in the board's pixels."""
    k = view.camera.intrinsics()
    points, circles, texts = [], [], []
    state = "no frame"
    if frame is not None and frame.windows:
        window = frame.windows[0]
        flags = WindowFlags(window.flags)
        state = (
            "lost"
            if flags & WindowFlags.LOST
            else "re-acquiring"
            if flags & WindowFlags.REACQUIRING
            else "tracking"
        )
        outline = _ellipse_outline(window.moments)
        if outline:
            points.append(fm.PointsAnnotation(
                timestamp=stamp, type=fm.PointsAnnotationType.LineLoop, points=outline,
                outline_color=_color(*_WHITE), thickness=1.5,
            ))  # fmt: skip
        if window.frontier is not None:
            for u, v in (window.frontier[0:2], window.frontier[2:4]):
                circles.append(fm.CircleAnnotation(
                    timestamp=stamp, position=fm.Point2(x=u + 0.5, y=v + 0.5), diameter=4, thickness=1,
                    outline_color=_color(*_ORANGE),
                ))  # fmt: skip
    if mask is not None:
        ends = [p for line in (mask.line1, mask.line2) for p in _clipped(line, k.width, k.height)]
        if ends:
            points.append(fm.PointsAnnotation(
                timestamp=stamp, type=fm.PointsAnnotationType.LineList, points=ends,
                outline_color=_color(*_CYAN), thickness=1,
            ))  # fmt: skip
    color = _RED if state in ("lost", "no frame") else _WHITE
    texts.append(fm.TextAnnotation(
        timestamp=stamp, position=fm.Point2(x=2, y=10), text=state, font_size=10, text_color=_color(*color),
    ))  # fmt: skip
    return fm.ImageAnnotations(circles=circles, points=points, texts=texts)


def _ellipse_outline(m: Any, n: int = 32) -> list[fm.Point2]:
    """``n`` points on the ellipse of a window's moments (``ellipse_from_moments``: the filled
    ellipse with the same moments, i.e. 2 sigma of its pixels), in image coordinates."""
    e = ellipse_from_moments(m)
    if e is None:
        return []
    c, s = math.cos(e.theta), math.sin(e.theta)
    points = []
    for i in range(n):
        t = 2 * math.pi * i / n
        x, y = e.a * math.cos(t), e.b * math.sin(t)
        points.append(fm.Point2(x=e.u + c * x - s * y + 0.5, y=e.v + s * x + c * y + 0.5))
    return points


def _clipped(line: tuple[float, float, float], width: int, height: int) -> list[fm.Point2]:
    """The two ends of ``a u + b v + c = 0`` inside the image, or none."""
    a, b, c = line
    found = []
    if abs(b) > 1e-12:
        found += [(u, -(a * u + c) / b) for u in (0.0, float(width))]
    if abs(a) > 1e-12:
        found += [(-(b * v + c) / a, v) for v in (0.0, float(height))]
    inside = [(u, v) for u, v in found if -1e-6 <= u <= width + 1e-6 and -1e-6 <= v <= height + 1e-6]
    if len(inside) < 2:
        return []
    inside.sort()
    return [fm.Point2(x=inside[0][0], y=inside[0][1]), fm.Point2(x=inside[-1][0], y=inside[-1][1])]
