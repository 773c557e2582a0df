"""ROS 2 over Zenoh across processes: a router, `gazeloop run` publishing, a ROS-less subscriber.

The router (``examples/zenoh_router.py``, standing in for rmw_zenoh's ``rmw_zenohd``) and the
subscriber (``examples/ros2_listener.py``) use only eclipse-zenoh and rosbags, no gazeloop code:
the subscriber checks the keys' type hashes with rosbags, reads the attachments, decodes every
payload with rosbags' CDR deserializer, and lists the liveliness tokens.  What it must have seen
is spelled out here, from rmw_zenoh's design document, not from gazeloop's name functions.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace

import pytest

from runtime.config import PublishSettings, dump_rig, mock_rig
from tests.rig_processes import ROOT, STARTUP_DEADLINE_S

DOMAIN = 7
HASHES = {
    "sensor_msgs::msg::dds_::JointState_":
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_":
        "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    "diagnostic_msgs::msg::dds_::DiagnosticArray_":
        "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
}  # fmt: skip
STANDARD = {
    "/lab/gazeloop/joint_states": "sensor_msgs::msg::dds_::JointState_",
    "/lab/gazeloop/target_pose": "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_",
    "/diagnostics": "diagnostic_msgs::msg::dds_::DiagnosticArray_",  # absolute: not under the namespace
}
FRAMES = ("/lab/gazeloop/left/frame", "/lab/gazeloop/right/frame")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _started(argv: list[str], word: str) -> subprocess.Popen[str]:
    """``argv`` started, once it has printed a line starting with ``word``."""
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()  # type: ignore[union-attr]
    if not line.startswith(word):
        proc.kill()
        raise AssertionError(f"{argv[1]} did not start: {line!r} {proc.communicate()[1]}")
    return proc


def _run(rig_path, *args: str) -> subprocess.CompletedProcess[str]:
    """``gazeloop run RIG ARGS`` to its end."""
    return subprocess.run(
        [sys.executable, "-m", "runtime.cli", "run", str(rig_path), *args],
        cwd=ROOT, capture_output=True, text=True, timeout=STARTUP_DEADLINE_S,
    )  # fmt: skip


@pytest.fixture
def router_process():
    """``examples/zenoh_router.py`` on a free port: (its process, its endpoint)."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    proc = _started([sys.executable, "examples/zenoh_router.py", "--listen", endpoint], "router")
    yield proc, endpoint
    proc.terminate()
    proc.communicate(timeout=30)


@pytest.fixture
def router(router_process):
    return router_process[1]


def test_a_ros2_subscriber_sees_the_topics_their_tokens_and_decodes_every_message(tmp_path, router) -> None:
    listener = _started(
        [sys.executable, "examples/ros2_listener.py", "--connect", router, "--domain", str(DOMAIN),
         "--until-gone", "--duration", str(STARTUP_DEADLINE_S), "--json",
         "--msg", "gazeloop_msgs=runtime/recording/msg"],
        "listening",
    )  # fmt: skip
    rig = mock_rig()
    rig = replace(
        rig,
        loop=replace(rig.loop, clock="realtime"),
        publish=PublishSettings(
            middleware="zenoh", connect=(router,), domain_id=DOMAIN, namespace="/lab", frames=True
        ),
    )
    (tmp_path / "rig.toml").write_text(dump_rig(rig))
    try:
        run = _run(tmp_path / "rig.toml", "--duration", "2", "--json")
        out, _ = listener.communicate(timeout=60)
    finally:
        listener.kill()
    assert run.returncode == 0, run.stderr
    published = json.loads(run.stdout)["publish"]
    assert published["error"] is None and published["errors"] == 0
    assert published["routers"], "the run never reached the router"
    seen = json.loads(out.splitlines()[-1])
    assert seen["malformed_keys"] == [] and seen["bad_tokens"] == {}
    assert set(seen["topics"]) == set(STANDARD) | set(FRAMES)

    for topic, dds_type in STANDARD.items():
        got = seen["topics"][topic]
        assert got["key"] == f"{DOMAIN}{topic}/{dds_type}/{HASHES[dds_type]}"
        assert got["hash_ok"] is True
    for topic in FRAMES:
        assert seen["topics"][topic]["hash_ok"] is True  # rosbags' hash of gazeloop_msgs' own definition

    for topic, got in seen["topics"].items():
        sent = published["topics"][topic]
        assert got["messages"] > 0, topic
        assert got["bad_attachments"] == 0 and got["publishers"] == 1
        assert got["decoded"] == got["messages"] and got["decode_errors"] == 0
        # each gap in the sequence numbers is a message dropped in the run (none without drops)
        assert (got["sequence_gaps"] == 0) if sent["dropped"] == 0 else (got["sequence_gaps"] > 0)
        assert got["messages"] <= sent["sent"]
        assert got["latency_us"]["p50"] > 0
        # the header stamps are UNIX time: within a minute of their arrival
        assert 0 < got["stamp_latency_us"]["p50"] < 60e6, topic
    assert seen["topics"]["/lab/gazeloop/target_pose"]["frame_id"] == "rig"
    assert (
        "'left_pan', 'left_tilt', 'right_pan', 'right_tilt'"
        in seen["topics"]["/lab/gazeloop/joint_states"]["last"]
    )

    # liveliness: the node (entity id = node id 0), and a publisher per topic (ids 1..5), every '/'
    # in a name written '%'; each withdrawn when the run ended, so nothing of it is left
    node = f"@ros2_lv/{DOMAIN}/{published['zid']}/0"
    gone = seen["tokens_gone"]
    assert f"{node}/0/NN/%/%lab/gazeloop" in gone
    for topic, got in seen["topics"].items():
        dds_type = STANDARD.get(topic, "gazeloop_msgs::msg::dds_::FeatureFrame_")
        chunks = f"MP/%/%lab/gazeloop/{topic.replace('/', '%')}/{dds_type}/{got['type_hash']}/::,10:,:,:,,"
        assert [t for t in gone if t.startswith(f"{node}/") and t.endswith(f"/{chunks}")], chunks
    assert len(gone) == 1 + len(seen["topics"])
    assert seen["tokens"] == []


def test_a_run_with_no_router_still_runs_and_says_so(tmp_path) -> None:
    rig = replace(mock_rig(), publish=PublishSettings(connect=(f"tcp/127.0.0.1:{_free_port()}",)))
    (tmp_path / "rig.toml").write_text(dump_rig(rig))
    run = _run(tmp_path / "rig.toml", "--duration", "1", "--json", "--publish", "zenoh")
    assert run.returncode == 0, run.stderr
    published = json.loads(run.stdout)["publish"]
    assert published["routers"] == [] and published["error"] is None
    assert published["sent"] > 0  # put with no one to hear it
    assert "0 router(s) connected" in run.stderr


def test_a_client_session_with_no_router_is_refused_in_one_line(tmp_path) -> None:
    nowhere = f"tcp/127.0.0.1:{_free_port()}"
    rig = replace(mock_rig(), publish=PublishSettings(mode="client", connect=(nowhere,)))
    (tmp_path / "rig.toml").write_text(dump_rig(rig))
    run = _run(tmp_path / "rig.toml", "--duration", "1", "--publish", "zenoh")
    assert run.returncode == 2
    assert run.stderr.splitlines() == [
        f"gazeloop: error: the ROS 2 publisher: could not start: cannot publish over Zenoh:"
        f" Unable to connect to any of [Single({nowhere})]!"
    ]


def test_a_zenoh_config_file_is_read_and_the_rig_files_settings_go_over_it(tmp_path) -> None:
    (tmp_path / "zenoh.json5").write_text(
        '{ id: "a1b2c3d4e5f60718", mode: "client", scouting: { multicast: { enabled: true } } }'
    )
    rig = replace(mock_rig(), publish=PublishSettings(connect=(f"tcp/127.0.0.1:{_free_port()}",)))
    text = dump_rig(rig).replace('zenoh_config = ""', 'zenoh_config = "zenoh.json5"')  # beside the rig file
    (tmp_path / "rig.toml").write_text(text)
    run = _run(tmp_path / "rig.toml", "--duration", "0.5", "--json", "--publish", "zenoh")
    # the file's id is the session's; its client mode is overridden by the rig's peer (a client
    # with no router could not have started)
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["publish"]["zid"] == "a1b2c3d4e5f60718"


def test_a_stopped_router_costs_messages_counted_and_the_run_goes_on(tmp_path, router_process) -> None:
    """SIGSTOP the router for 6 s of a 9 s run that sends every cycle through it: the network takes
    nothing, the writer's queue overflows (dropped, counted), and after SIGCONT the subscriber
    gets every message that was sent, with gaps in the sequence numbers where the drops were."""
    proc, endpoint = router_process
    listener = _started(
        [sys.executable, "examples/ros2_listener.py", "--connect", endpoint, "--until-gone",
         "--duration", str(STARTUP_DEADLINE_S), "--json"],
        "listening",
    )  # fmt: skip
    settings = PublishSettings(
        middleware="zenoh", mode="client", connect=(endpoint,), rate_hz=1000.0, frames=True, queue=50
    )
    rig = mock_rig()
    rig = replace(rig, loop=replace(rig.loop, clock="realtime"), publish=settings)
    (tmp_path / "rig.toml").write_text(dump_rig(rig))
    run = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "run", str(tmp_path / "rig.toml"), "--duration", "9", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert "publishing on ROS 2" in run.stderr.readline()  # the loop starts after this line
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(6)  # the outage itself: what the test is about, not a wait for an event
        os.kill(proc.pid, signal.SIGCONT)
        out, err = run.communicate(timeout=STARTUP_DEADLINE_S)
        heard, _ = listener.communicate(timeout=60)
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        run.kill()
        listener.kill()
    assert run.returncode == 0, err
    published = json.loads(out)["publish"]
    assert published["dropped"] > 0 and published["errors"] == 0
    seen = json.loads(heard.splitlines()[-1])["topics"]
    missing = sum(t["missing"] for t in seen.values())
    assert 0 < missing <= published["dropped"]  # the subscriber sees the loss in the sequence numbers
    for topic, figures in published["topics"].items():
        assert seen[topic]["messages"] <= figures["sent"], topic
