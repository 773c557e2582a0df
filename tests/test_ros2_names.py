"""rmw_zenoh's names and bytes, against the examples of its design document and rosidl's hashes."""

from __future__ import annotations

import re
import struct

import pytest
import zenoh.ext

from drivers.errors import ConfigurationError
from runtime.config import PublishSettings
from runtime.recording.schemas import typestore
from runtime.ros2 import names
from runtime.ros2.publisher import PublishOptions, ZenohSink, _restamped

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def test_data_keys_are_the_design_documents() -> None:
    # rmw_zenoh docs/design.md, "Topic and Service name mapping to Zenoh key expressions"
    assert names.data_key(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == (
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    )
    topic = names.qualified_topic("/robot1", "/chatter")
    assert names.data_key(0, topic, "std_msgs/msg/String", STRING_HASH) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    )


def test_liveliness_tokens_are_the_design_documents() -> None:
    # rmw_zenoh docs/design.md, "Graph Cache": a listener node and a talker's publisher of depth 7
    listener = names.Node(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener")
    assert listener.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    talker = names.Node(2, "8b20917502ee955ac4476e0266340d5c", 0, "/", "talker")
    assert talker.publisher_token(10, "/chatter", "std_msgs/msg/String", STRING_HASH, names.QoS(depth=7)) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        + STRING_HASH
        + "/::,7:,:,:,,"
    )


def test_a_namespaced_node_writes_every_slash_of_its_names_as_percent() -> None:
    node = names.Node(5, "ab", 3, "/lab/rig1", "gazeloop")
    token = node.publisher_token(
        4, "/lab/rig1/gazeloop/joint_states", "sensor_msgs/msg/JointState", "H", names.QoS()
    )
    assert token == (
        "@ros2_lv/5/ab/3/4/MP/%/%lab%rig1/gazeloop/%lab%rig1%gazeloop%joint_states/"
        "sensor_msgs::msg::dds_::JointState_/H/::,10:,:,:,,"
    )
    assert "//" not in token


@pytest.mark.parametrize(
    ("qos", "chunk"),
    [
        (names.QoS(depth=42), "::,:,:,:,,"),  # every field rmw_zenoh's default: all empty
        (names.QoS(reliable=False, transient_local=True, depth=1), "2:1:,1:,:,:,,"),
        (names.QoS(keep_all=True, depth=10), "::2,10:,:,:,,"),
    ],
)
def test_qos_chunks_leave_rmw_zenohs_defaults_empty(qos: names.QoS, chunk: str) -> None:
    assert qos.token_chunk() == chunk


def test_the_attachment_is_what_zenoh_ext_serialises() -> None:
    # rmw_zenoh serialises (int64, int64, std::array<uint8_t, 16>) with zenoh-ext's serializer:
    # zenoh-python's own implementation of it gives the same 33 bytes
    gid = bytes(range(16))
    expected = zenoh.ext.z_serialize((zenoh.ext.Int64(1), zenoh.ext.Int64(1_700_000_000_123_456_789), gid))
    made = names.attachment(1, 1_700_000_000_123_456_789, gid)
    assert made == bytes(expected.to_bytes())
    assert made.hex() == "010000000000000015cd853dfe9c9717" + "10" + gid.hex()


def test_the_gid_is_the_tokens_xxh3_low_half_first() -> None:
    # XXH3-128 of no bytes is 99aa06d3014798d8 6001c324468d497f (high, low)
    assert names.gid("").hex() == "7f498d4624c30160" + "d8984701d306aa99"
    assert len(names.gid("@ros2_lv/0/x/0/1/MP")) == 16


@pytest.mark.parametrize(
    ("typename", "rihs01"),
    [
        # the type_hashes of rosidl's generated JSON (share/PKG/msg/TYPE.json) in ROS 2 Jazzy's
        # message packages (ros-geometry-msgs, ros-sensor-msgs, ros-diagnostic-msgs 5.3.6 on PyPI)
        ("geometry_msgs/msg/PoseWithCovarianceStamped",
         "26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e"),
        ("sensor_msgs/msg/JointState", "a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"),
        ("diagnostic_msgs/msg/DiagnosticArray",
         "5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e"),
        ("std_msgs/msg/String", STRING_HASH.removeprefix("RIHS01_")),
        ("builtin_interfaces/msg/Time", "b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197"),
    ],
)  # fmt: skip
def test_type_hashes_are_rosidls(typename: str, rihs01: str) -> None:
    assert typestore().hash_rihs01(typename) == "RIHS01_" + rihs01


@pytest.mark.parametrize(
    ("namespace", "topic"), [("robot", "/a"), ("/a/", "/a"), ("/1a", "/a"), ("/", "a"), ("/", "/a//b")]
)
def test_names_ros_refuses_are_refused(namespace: str, topic: str) -> None:
    with pytest.raises(names.RosNameError):
        names.qualified_topic(namespace, topic)


@pytest.mark.parametrize(
    ("fields", "key"),
    [
        ({"namespace": "robot"}, "namespace"),
        ({"node": "gaze-loop"}, "node"),
        ({"connect": ("127.0.0.1:7447",)}, "connect[0]"),
        ({"mode": "client", "connect": ()}, "connect"),
        ({"zenoh_config": "/no/such/zenoh.json5"}, "zenoh_config"),
    ],
)
def test_publish_settings_refuse_what_a_session_could_not_use(fields: dict, key: str) -> None:
    with pytest.raises(ConfigurationError, match="^" + re.escape(key)):
        PublishSettings(**fields)


def test_a_header_stamp_moves_onto_unix_time() -> None:
    data = b"\x00\x01\x00\x00" + struct.pack("<iI", 2, 999_999_999) + b"rest"
    moved = _restamped(data, 1_700_000_000_000_000_002)
    assert struct.unpack_from("<iI", moved, 4) == (1_700_000_003, 1)
    assert moved[:4] == data[:4] and moved[12:] == b"rest"
    assert _restamped(data, 0) == data  # a virtual run's time is its own


def test_a_network_slower_than_the_run_drops_the_oldest_and_counts_them() -> None:
    # a session with nowhere to connect; the sender is not started, as if the network took nothing
    options = PublishOptions(connect=(), listen=("tcp/127.0.0.1:0",), queue=10)
    sink = ZenohSink(options, ("left", "right"))
    try:
        publish = sink.channel("/gazeloop/joint_states", "sensor_msgs/msg/JointState")
        assert sink.channel("/gazeloop/timing", "gazeloop_msgs/msg/CycleTiming") is not publish
        message = b"\x00\x01\x00\x00" + bytes(8)
        for i in range(25):
            publish(message, i * 10_000_000)  # 10 ms apart: the default rate_hz (100) keeps them all
        sink.start()
    finally:
        sink.close()
    figures = sink.report()["publish"]
    topic = figures["topics"]["/gazeloop/joint_states"]
    assert (topic["sent"], topic["dropped"]) == (10, 15)
    assert (figures["sent"], figures["dropped"], figures["errors"]) == (10, 15, 0)
    assert list(figures["topics"]) == ["/gazeloop/joint_states"]  # the timing is not published


def test_a_topic_is_thinned_to_rate_hz_and_thinning_is_not_loss() -> None:
    sink = ZenohSink(PublishOptions(connect=(), rate_hz=100.0), ("left", "right"))
    try:
        pose = sink.channel("/gazeloop/target_pose", "geometry_msgs/msg/PoseWithCovarianceStamped")
        diagnostics = sink.channel("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
        sink.start()
        message = b"\x00\x01\x00\x00" + bytes(8)
        for cycle in range(100):  # 0.1 s at 1 kHz
            pose(message, cycle * 1_000_000)
        for second in (0, 0):  # the last one at the end of a run may come right after a periodic one
            diagnostics(message, second)
    finally:
        sink.close()
    topics = sink.report()["publish"]["topics"]
    assert topics["/gazeloop/target_pose"] == {**topics["/gazeloop/target_pose"], "sent": 10, "dropped": 0}
    assert topics["/diagnostics"]["sent"] == 2
