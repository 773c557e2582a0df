"""A run's topics on ROS 2, over Zenoh in rmw_zenoh's wire format: a writer-process sink.

``ZenohSink`` takes the recording's messages (``runtime.recording.topics``) for the topics in
``PUBLISHED`` (and each view's feature frames when asked), and puts them on Zenoh as an
rmw_zenoh publisher would (``runtime.ros2.names``): one Zenoh session, one ROS node, one
publisher per topic with its liveliness token.

It runs in the recording's writer process, which the loop feeds through a pipe and never waits
for.  Inside it, a bounded queue stands between the messages and a sending thread: when the
network is slower than the loop (Zenoh's queue full, a router stopped), the queue's oldest
messages are dropped and counted, and the sequence numbers keep counting, so a ROS subscriber
sees the gap too.

Headers: the recording stamps messages with the run's clock (time since the run started).  On
ROS they carry UNIX time, as every node expects: each published message's ``std_msgs/Header``
stamp is moved by the UNIX time of the run's time zero (the ``clock`` metadata the loop sends;
zero for a virtual-clock run, whose time is simulated).
"""

from __future__ import annotations

import json
import queue
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from drivers.types import TargetTruth
from runtime.recording import topics as t
from runtime.recording.schemas import typestore
from runtime.recording.stream import CycleRecord
from runtime.ros2 import names

PUBLISHED = ("/gazeloop/target_pose", "/gazeloop/joint_states", "/diagnostics")
"""The topics every publishing run offers: the estimate's pose with its covariance, the heads'
joints, the run's diagnostics (``docs/ros2.md``)."""
UNTHINNED = ("/diagnostics",)  # once a second and at the end: each one matters
GLOBAL = ("/diagnostics",)
"""Topics that keep their absolute name whatever the namespace, as ROS's diagnostic tools expect;
the others are the node's, under its namespace."""
QOS = names.QoS(reliable=True, depth=10)  # rclcpp's default publisher QoS: every subscriber matches
STOP_S = 2.0
"""The longest ``close`` waits for the sending thread (a network that takes nothing)."""
_STAMP = struct.Struct("<iI")
_HEADER_AT = 4  # a message whose first field is a std_msgs/Header: its stamp follows the CDR header


@dataclass(frozen=True)
class PublishOptions:
    """What ``[publish]`` says, as the writer process gets it (``runtime.config.PublishSettings``)."""

    mode: str = "peer"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    domain_id: int = 0
    namespace: str = "/"
    node: str = "gazeloop"
    zenoh_config: str = ""
    frames: bool = False
    rate_hz: float = 100.0
    queue: int = 1000

    @classmethod
    def from_json(cls, value: Mapping[str, Any]) -> PublishOptions:
        fields = dict(value)
        for key in ("connect", "listen"):
            fields[key] = tuple(fields.get(key, ()))
        return cls(**fields)


def zenoh_config(options: PublishOptions) -> zenoh.Config:
    """The session's configuration: the ``zenoh_config`` file's (TLS, access control), then the
    mode and endpoints from ``[publish]`` over it, and never multicast scouting (a session
    announces itself only where it is told to)."""
    config = zenoh.Config.from_file(options.zenoh_config) if options.zenoh_config else zenoh.Config()
    config.insert_json5("mode", f'"{options.mode}"')
    config.insert_json5("connect/endpoints", _json_list(options.connect))
    config.insert_json5("listen/endpoints", _json_list(options.listen if options.mode == "peer" else ()))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def _json_list(items: tuple[str, ...]) -> str:
    return json.dumps(list(items))


class _Publication:
    """One topic's Zenoh publisher, liveliness token, GID and sequence numbers."""

    def __init__(self, session: zenoh.Session, node: names.Node, entity_id: int, topic: str, typename: str):
        type_hash = typestore().hash_rihs01(typename)
        self.topic = topic
        self.key = names.data_key(node.domain_id, topic, typename, type_hash)
        self.token_key = node.publisher_token(entity_id, topic, typename, type_hash, QOS)
        self.gid = names.gid(self.token_key)
        self.publisher = session.declare_publisher(
            self.key,
            # BLOCK, not rmw_zenoh's DROP for keep-last: a full Zenoh queue then holds the sending
            # thread, and the messages are dropped from the queue in front of it, where they are
            # counted (Zenoh counts none of its drops)
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=False,  # batched by Zenoh: an express put cost ~300 us of the writer's CPU here
        )
        self.token = session.liveliness().declare_token(self.token_key)
        self.next_sequence = 1
        self.sent = 0
        self.dropped = 0


class ZenohSink:
    """The writer-process sink (``runtime.recording.writer.Sink``) that publishes on ROS 2."""

    all_at_once = True  # every topic announced before the loop starts

    def __init__(self, options: PublishOptions, views: tuple[str, ...]) -> None:
        self.options = options
        self.session = zenoh.open(zenoh_config(options))
        self.node = names.Node(options.domain_id, str(self.session.zid()), 0, options.namespace, options.node)
        self._node_token = self.session.liveliness().declare_token(self.node.token())
        self._wanted = set(PUBLISHED)
        if options.frames:
            self._wanted |= {t.view_topic(v, "frame") for v in views}
        self._publications: list[_Publication] = []
        self._queue: queue.Queue[tuple[_Publication, int, bytes] | None] = queue.Queue(options.queue)
        self._epoch_ns = 0
        self.errors = 0
        self.last_error: str | None = None
        self._put_ns = 0
        self._routers: list[str] = []
        self._sender = threading.Thread(target=self._send, name="gazeloop-zenoh", daemon=True)

    # ---- the Sink protocol

    def channel(self, topic: str, typename: str) -> Callable[[bytes, int], None]:
        if topic not in self._wanted:
            return _ignore
        if typestore().fielddefs[typename][1][0][1][1] != "std_msgs/msg/Header":
            raise TypeError(f"{topic}: {typename} does not start with a std_msgs/Header")  # a table bug
        ros_topic = topic if topic in GLOBAL else names.qualified_topic(self.options.namespace, topic)
        publication = _Publication(self.session, self.node, len(self._publications) + 1, ros_topic, typename)
        self._publications.append(publication)
        offer = self._queue.put_nowait
        gap_ns = 0 if topic in UNTHINNED else round(1e9 / self.options.rate_hz)
        last_ns = -gap_ns

        def publish(data: bytes, log_time_ns: int) -> None:
            nonlocal last_ns
            if log_time_ns - last_ns < gap_ns:
                return  # thinned to rate_hz: not a loss, so no sequence number
            last_ns = log_time_ns
            sequence = publication.next_sequence
            publication.next_sequence = sequence + 1
            item = (publication, sequence, data)
            try:
                offer(item)
            except queue.Full:  # the network is slower than the loop: the oldest message goes
                self._drop_oldest()
                offer(item)

        return publish

    def metadata(self, name: str, data: dict[str, str]) -> None:
        if name == "clock":
            self._epoch_ns = int(data["unix_time_ns_at_zero"])

    def attach(self, name: str, media_type: str, data: bytes, time_ns: int) -> None:
        pass  # files of the run: the recording's, not the network's

    def cycle(self, record: CycleRecord) -> None:
        pass  # the channels have it

    def estimate(self, record: CycleRecord, extra: tuple[Any, ...]) -> None:
        pass  # the channels have it

    def truth(self, time: float, truth: TargetTruth) -> None:
        pass  # the simulator's truth stays in the recording

    def start(self) -> None:
        self._routers = self._connected_routers()
        self._sender.start()

    def close(self) -> None:
        """Stop sending (what the network has not taken in ``STOP_S`` is lost), withdraw the
        topics and the node from the graph, close the session."""
        self._queue.put(None)
        self._sender.join(STOP_S)
        while True:  # what the network did not take in time is dropped, counted
            try:
                left = self._queue.get_nowait()
            except queue.Empty:
                break
            if left is not None:
                left[0].dropped += 1
        self._routers = self._connected_routers()
        for publication in self._publications:
            publication.token.undeclare()
            publication.publisher.undeclare()
        self._node_token.undeclare()
        self.session.close()

    def report(self) -> dict[str, Any]:
        sent = sum(p.sent for p in self._publications)
        return {
            "publish": {
                "middleware": "zenoh",
                "zid": self.node.zid,
                "routers": self._routers,
                "topics": {
                    p.topic: {"key": p.key, "sent": p.sent, "dropped": p.dropped} for p in self._publications
                },
                "sent": sent,
                "dropped": sum(p.dropped for p in self._publications),
                "errors": self.errors,
                "error": self.last_error,
                "put_us_mean": round(self._put_ns / sent / 1e3, 2) if sent else None,
            }
        }

    def _connected_routers(self) -> list[str]:
        return [str(zid) for zid in self.session.info.routers_zid()]

    # ---- the sending thread

    def _drop_oldest(self) -> None:
        try:
            oldest = self._queue.get_nowait()
        except queue.Empty:  # the sender took one meanwhile: there is room again
            return
        if oldest is not None:  # (the stop is queued only by close, after the last message)
            oldest[0].dropped += 1

    def _send(self) -> None:
        take = self._queue.get
        perf = time.perf_counter_ns
        while (item := take()) is not None:
            publication, sequence, data = item
            body = _restamped(data, self._epoch_ns)
            start = perf()
            try:
                publication.publisher.put(
                    body, attachment=names.attachment(sequence, time.time_ns(), publication.gid)
                )
                publication.sent += 1
            except zenoh.ZError as err:  # counted: the session is closing or the link broke
                self.errors += 1
                self.last_error = str(err)
            self._put_ns += perf() - start


def _restamped(data: bytes, epoch_ns: int) -> bytes:
    """``data`` (a message starting with a std_msgs/Header) with its stamp moved by ``epoch_ns``."""
    if not epoch_ns:
        return data
    sec, nanosec = _STAMP.unpack_from(data, _HEADER_AT)
    moved = bytearray(data)
    _STAMP.pack_into(moved, _HEADER_AT, *divmod(sec * 1_000_000_000 + nanosec + epoch_ns, 1_000_000_000))
    return bytes(moved)


def _ignore(data: bytes, log_time_ns: int) -> None:
    pass  # a topic the network does not get
