"""The live view: a WebSocket client of the Foxglove protocol against a running `gazeloop run --live`."""

from __future__ import annotations

import json
import re
import socket
import struct
import subprocess
import sys
import time

import pytest
from websockets.sync.client import connect

from runtime.recording.schemas import typestore
from tests.rig_processes import ROOT, STARTUP_DEADLINE_S

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # the protocol's binary opcode for a subscribed channel's message
RECEIVE_DEADLINE_S = 60.0  # a loaded machine may take long; the loop runs at 1 kHz on its own


@pytest.fixture
def live_run():
    """`gazeloop run --mock --clock realtime --live 127.0.0.1:0` and the port it says it serves on."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "run", "--mock", "--clock", "realtime", "--duration", "60",
         "--live", "127.0.0.1:0", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + STARTUP_DEADLINE_S
        port = None
        while port is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            found = re.search(r"live view on ws://127\.0\.0\.1:(\d+)", line)
            port = int(found.group(1)) if found else None
        assert port is not None, "the run never said where its live view is"
        yield proc, port
    finally:
        proc.terminate()
        proc.communicate(timeout=60)


def test_a_client_sees_every_live_channel_and_decodes_them(live_run) -> None:
    proc, port = live_run
    store = typestore()
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=30) as ws:
        channels: dict[int, dict] = {}
        wanted = {
            "/gazeloop/left/frame", "/gazeloop/right/head", "/gazeloop/joint_states", "/gazeloop/estimate",
            "/gazeloop/timing", "/gazeloop/scene", "/gazeloop/tf", "/gazeloop/left/annotations",
            "/gazeloop/right/image", "/gazeloop/live/errors",
        }  # fmt: skip
        deadline = time.monotonic() + RECEIVE_DEADLINE_S
        while not wanted <= {c["topic"] for c in channels.values()} and time.monotonic() < deadline:
            message = ws.recv(timeout=RECEIVE_DEADLINE_S)
            if isinstance(message, str) and json.loads(message)["op"] == "advertise":
                channels.update({c["id"]: c for c in json.loads(message)["channels"]})
        by_topic = {c["topic"]: c for c in channels.values()}
        assert wanted <= set(by_topic), sorted(by_topic)
        assert _layout_topics() <= set(by_topic)  # the shipped layout shows what is served
        assert by_topic["/gazeloop/left/frame"]["schemaEncoding"] == "ros2msg"
        assert "MSG: gazeloop_msgs/Window" in by_topic["/gazeloop/left/frame"]["schema"]
        assert by_topic["/gazeloop/scene"]["schemaName"] == "foxglove.SceneUpdate"
        subscriptions = {i: by_topic[t] for i, t in enumerate(sorted(wanted), start=1)}
        subscribe = [{"id": i, "channelId": c["id"]} for i, c in subscriptions.items()]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": subscribe}))
        received: dict[str, list[bytes]] = {}
        while len(received) < len(wanted) and time.monotonic() < deadline:
            message = ws.recv(timeout=RECEIVE_DEADLINE_S)
            if isinstance(message, bytes) and message[0] == MESSAGE_DATA:
                subscription, _log_time = struct.unpack_from("<IQ", message, 1)
                received.setdefault(subscriptions[subscription]["topic"], []).append(message[13:])
    assert set(received) == wanted, {t: len(p) for t, p in received.items()}
    for topic, payloads in received.items():
        channel = by_topic[topic]
        if channel["encoding"] == "cdr":  # decoded by rosbags from the standard and shipped definitions
            message = store.deserialize_cdr(payloads[0], channel["schemaName"])
            assert message.header.stamp.sec >= 0, topic
        elif channel["encoding"] == "json":
            errors = json.loads(payloads[0])
            assert errors["position_error_m"] < 0.05
            assert 0 <= errors["gaze_error_left_px"] < 64 and 0 <= errors["gaze_error_right_px"] < 64
        else:  # protobuf: foxglove's well-known schemas; not decoded here, only present
            assert channel["encoding"] == "protobuf" and payloads[0], topic
    joints = store.deserialize_cdr(received["/gazeloop/joint_states"][0], "sensor_msgs/msg/JointState")
    assert list(joints.name) == ["left_pan", "left_tilt", "right_pan", "right_tilt"]
    assert proc.poll() is None  # the run goes on, whatever the client does


def _layout_topics() -> set[str]:
    """The topics docs/foxglove-layout.json names (a message path's topic: before its first dot)."""
    text = (ROOT / "docs" / "foxglove-layout.json").read_text()
    return {found.split(".")[0] for found in re.findall(r'"(/(?:gazeloop|diagnostics)[^"]*)"', text)}


def test_the_shipped_layout_is_the_generated_one() -> None:
    from runtime.recording.layout import layout

    shipped = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    assert shipped == json.loads(layout().to_json())
    assert {"/gazeloop/scene", "/gazeloop/left/image", "/gazeloop/right/annotations"} <= _layout_topics()


def test_a_client_that_stops_reading_is_reported_and_the_run_goes_on() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "run", "--mock", "--clock", "realtime", "--duration", "20",
         "--live", "127.0.0.1:0", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    port = int(re.search(r"live view on ws://127\.0\.0\.1:(\d+)", proc.stderr.readline()).group(1))
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a small window: the server's queue fills
    sock.connect(("127.0.0.1", port))
    with connect(
        f"ws://127.0.0.1:{port}",
        sock=sock,
        subprotocols=[SUBPROTOCOL],
        open_timeout=30,
        max_queue=1,
        close_timeout=1,  # the server has gone by then: no close handshake to wait for
    ) as ws:
        channels: list[int] = []
        deadline = time.monotonic() + RECEIVE_DEADLINE_S
        while len(channels) < 20 and time.monotonic() < deadline:
            message = ws.recv(timeout=RECEIVE_DEADLINE_S)
            if isinstance(message, str) and json.loads(message)["op"] == "advertise":
                channels += [c["id"] for c in json.loads(message)["channels"]]
        subscribe = [{"id": i, "channelId": c} for i, c in enumerate(channels, start=1)]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": subscribe}))
        out, _ = proc.communicate(timeout=STARTUP_DEADLINE_S)  # reading nothing until the run is over
    summary = json.loads(out)
    assert summary["cycles"] > 0 and summary["live"]["error"] is None
    assert summary["live"]["full_outboxes"] >= 1 and len(summary["live"]["lagging_clients"]) == 1
