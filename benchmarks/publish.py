"""What publishing on ROS 2 over Zenoh costs a real-time run, and how late its messages arrive.

    python -m benchmarks.publish [--duration S] [--pairs N] [--pinned]

A Zenoh router (``examples/zenoh_router.py``) and a subscriber (``examples/ros2_listener.py``)
on this machine; the mock rig on the real-time clock, alternated in one script: with
``--publish zenoh`` and without.  Per run with publishing: the loop's misses and worst
lateness against the run without; the writer process's cost per ``put`` (mean); messages
sent and dropped; and at the subscriber, per topic, the latency from each sample's source
time (taken just before ``put``) and from its header stamp (the cycle it was made in) to its
arrival, p50 and p99.  Last, for comparison, a bare Zenoh publisher (no gazeloop) putting
2000 samples a second through the same router while nothing else runs.

``--pinned`` gives the loop a CPU of its own (``realtime.cpu``, the last CPU; the writer process
then keeps off it by itself) and starts the router and the subscriber on the other CPUs, as a
lab machine would be set up.

Not a test: nothing is asserted.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import zenoh

from benchmarks import realtime_pairs
from runtime.config import PublishSettings
from runtime.ros2 import names

ROOT = Path(__file__).resolve().parent.parent
BARE_RATE_HZ = 2000.0  # what the run publishes: joint states and the estimate every cycle at 1 kHz


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _started(argv: list[str], word: str, cpus: set[int] | None = None) -> subprocess.Popen[str]:
    pin = None if cpus is None else (lambda: os.sched_setaffinity(0, cpus))
    proc = subprocess.Popen(
        argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=pin
    )
    line = proc.stdout.readline()  # type: ignore[union-attr]
    if not line.startswith(word):
        proc.kill()
        raise RuntimeError(f"{argv[1]} did not start: {line!r} {proc.communicate()[1]}")
    return proc


def _listener(endpoint: str, cpus: set[int] | None) -> subprocess.Popen[str]:
    argv = [sys.executable, "examples/ros2_listener.py", "--connect", endpoint, "--until-gone", "--json"]
    return _started(argv, "listening", cpus)


def _heard(listener: subprocess.Popen[str]) -> dict[str, Any]:
    out, _ = listener.communicate(timeout=120)
    return json.loads(out.splitlines()[-1])["topics"]


def run_once(
    duration_s: float, endpoint: str, rig_path: Path, publish: bool, others: set[int] | None
) -> dict[str, Any]:
    """One real-time run of the rig at ``rig_path``; with ``publish``, a subscriber on ``others``."""
    argv = [
        sys.executable,
        "-m",
        "runtime.cli",
        "run",
        str(rig_path),
        "--duration",
        str(duration_s),
        "--json",
    ]
    listener = _listener(endpoint, others) if publish else None
    if publish:
        argv += ["--publish", "zenoh"]
    summary = json.loads(subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, check=True).stdout)
    row: dict[str, Any] = {
        "publish": publish,
        "missed": summary["missed_deadlines"],
        "lateness_max_us": summary["lateness_us"]["max"],
    }
    if listener is not None:
        figures = summary["publish"]
        row.update(sent=figures["sent"], dropped=figures["dropped"], put_us=figures["put_us_mean"])
        row["topics"] = {
            topic: {"latency_us": t["latency_us"], "stamp_latency_us": t["stamp_latency_us"]}
            for topic, t in _heard(listener).items()
        }
    return row


def bare_publisher(duration_s: float, endpoint: str) -> dict[str, Any]:
    """A Zenoh publisher and nothing else, ``BARE_RATE_HZ`` samples of a JointState's size a second."""
    listener = _listener(endpoint, None)
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", f'["{endpoint}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    node = names.Node(0, str(session.zid()), 0, "/", "bare")
    token = session.liveliness().declare_token(node.token())
    typename = "std_msgs/msg/String"
    type_hash = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    publisher = session.declare_publisher(names.data_key(0, "/bare", typename, type_hash))
    gid = names.gid("bare")
    payload = b"\x00\x01\x00\x00" + (120).to_bytes(4, "little") + b"x" * 119 + b"\x00"
    period = 1.0 / BARE_RATE_HZ
    start = time.monotonic()
    for sequence in range(1, round(duration_s * BARE_RATE_HZ) + 1):
        time.sleep(max(0.0, start + sequence * period - time.monotonic()))
        publisher.put(payload, attachment=names.attachment(sequence, time.time_ns(), gid))
    publisher.undeclare()
    token.undeclare()
    session.close()
    return _heard(listener)["/bare"]["latency_us"]


def run(duration_s: float = 10.0, pairs: int = 3, pinned: bool = False) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    loop_cpu, others = realtime_pairs.split_cpus(pinned)
    router = _started([sys.executable, "examples/zenoh_router.py", "--listen", endpoint], "router", others)
    try:
        with tempfile.TemporaryDirectory() as folder:
            settings = PublishSettings(connect=(endpoint,), rate_hz=1000.0)  # every cycle at 1 kHz
            rig_path = realtime_pairs.realtime_rig_file(Path(folder), loop_cpu, publish=settings)
            rows = [
                run_once(duration_s, endpoint, rig_path, p, others)
                for _ in range(pairs)
                for p in (True, False)
            ]
        bare = bare_publisher(duration_s, endpoint)
    finally:
        router.terminate()
        router.communicate(timeout=30)
    return {"rows": rows, "bare": bare, "loop_cpu": loop_cpu}


def _latency(value: dict[str, float] | None) -> str:
    return "-" if value is None else f"p50 {value['p50']:>8.1f}  p99 {value['p99']:>9.1f}"


def table(result: dict[str, Any]) -> str:
    rows = result["rows"]
    where = (
        f"loop on CPU {result['loop_cpu']}, the rest on the others" if result["loop_cpu"] >= 0 else "unpinned"
    )
    lines = [
        f"ROS 2 over Zenoh, every cycle, mock rig, real time, {where}"
        " (with --publish zenoh / without): missed, lateness max us"
    ]
    for row in rows:
        kind = "with   " if row["publish"] else "without"
        extra = ""
        if row["publish"]:
            extra = f"  sent {row['sent']}  dropped {row['dropped']}  put {row['put_us']} us"
        lines.append(f"  {kind}  {row['missed']:>4}  {row['lateness_max_us']:>9}{extra}")
    with_publish = sum(int(r["missed"]) for r in rows if r["publish"])
    without = sum(int(r["missed"]) for r in rows if not r["publish"])
    lines.append(f"  total missed with / without: {with_publish} / {without}")
    lines.append("latency at the subscriber, us (from put | from the cycle's header stamp):")
    for i, row in enumerate(r for r in rows if r["publish"]):
        for topic, t in sorted(row["topics"].items()):
            lines.append(
                f"  run {i + 1} {topic:<24} {_latency(t['latency_us'])} | {_latency(t['stamp_latency_us'])}"
            )
    lines.append(f"  bare Zenoh publisher, {BARE_RATE_HZ:.0f}/s, no loop running: {_latency(result['bare'])}")
    return "\n".join(lines)


if __name__ == "__main__":
    realtime_pairs.main(__doc__.split("\n\n")[0], run, table)
