"""What a live viewer costs a real-time run: misses with a slowly reading client against none.

    python -m benchmarks.live [--duration S] [--pairs N] [--pinned]

The mock rig on the real-time clock, alternated in one script: without ``--live``, and with
``--live`` and a WebSocket client subscribed to every channel that takes one message every
10 ms (far slower than the ~1300 a second served). ``--pinned`` gives the loop a CPU of its
own (``realtime.cpu``, the last CPU; the writer process keeps off it by itself) and runs the
client on the others. Not a test: nothing is asserted.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from websockets.sync.client import connect

from benchmarks import realtime_pairs

ROOT = Path(__file__).resolve().parent.parent


def _slow_client(port: int, stop: threading.Event, cpus: set[int] | None) -> None:
    if cpus is not None:
        os.sched_setaffinity(0, cpus)  # this thread only
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=30) as ws:
        channels: list[int] = []
        end = time.monotonic() + 5
        while time.monotonic() < end and len(channels) < 20:
            message = ws.recv(timeout=5)
            if isinstance(message, str) and json.loads(message)["op"] == "advertise":
                channels += [c["id"] for c in json.loads(message)["channels"]]
        subscribe = [{"id": i, "channelId": c} for i, c in enumerate(channels, start=1)]
        ws.send(json.dumps({"op": "subscribe", "subscriptions": subscribe}))
        while not stop.is_set():
            try:
                ws.recv(timeout=1)
            except (TimeoutError, OSError):
                break
            time.sleep(0.01)


def run_once(duration_s: float, live: bool, rig: Path, others: set[int] | None) -> dict[str, object]:
    argv = [sys.executable, "-m", "runtime.cli", "run", str(rig), "--duration", str(duration_s), "--json"]
    if live:
        argv += ["--live", "127.0.0.1:0"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    client = None
    if live:
        port = int(re.search(r"ws://127\.0\.0\.1:(\d+)", proc.stderr.readline()).group(1))
        client = threading.Thread(target=_slow_client, args=(port, stop, others), daemon=True)
        client.start()
    out, _ = proc.communicate()
    stop.set()
    summary = json.loads(out)
    return {
        "live": live,
        "missed": summary["missed_deadlines"],
        "lateness_max_us": summary["lateness_us"]["max"],
        "full_outboxes": summary.get("live", {}).get("full_outboxes"),
    }


def run(duration_s: float = 10.0, pairs: int = 3, pinned: bool = False) -> list[dict[str, object]]:
    loop_cpu, others = realtime_pairs.split_cpus(pinned)
    with tempfile.TemporaryDirectory() as folder:
        rig = realtime_pairs.realtime_rig_file(Path(folder), loop_cpu)
        return [run_once(duration_s, live, rig, others) for _ in range(pairs) for live in (True, False)]


def table(rows: list[dict[str, object]]) -> str:
    lines = ["live view, mock rig, real time (with a slow client / without): missed, lateness max us"]
    for row in rows:
        kind = "with   " if row["live"] else "without"
        extra = f"  full outboxes {row['full_outboxes']}" if row["live"] else ""
        lines.append(f"  {kind}  {row['missed']:>4}  {row['lateness_max_us']:>9}{extra}")
    with_live = sum(int(r["missed"]) for r in rows if r["live"])  # type: ignore[call-overload]
    without = sum(int(r["missed"]) for r in rows if not r["live"])  # type: ignore[call-overload]
    lines.append(f"  total missed with / without: {with_live} / {without}")
    return "\n".join(lines)


if __name__ == "__main__":
    realtime_pairs.main(__doc__.split("\n\n")[0], run, table)
