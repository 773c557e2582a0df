"""What a live viewer costs a real-time run: misses with a slowly reading client against none.

    python -m benchmarks.live [--duration S] [--pairs N]

The mock rig on the real-time clock, alternated in one script: without ``--live``, and with
``--live`` and a WebSocket client subscribed to every channel that takes one message every
10 ms (far slower than the ~1300 a second served). Not a test: nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parent.parent


def _slow_client(port: int, stop: threading.Event) -> None:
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


def run_once(duration_s: float, live: bool) -> dict[str, object]:
    argv = [sys.executable, "-m", "runtime.cli", "run", "--mock", "--clock", "realtime",
            "--duration", str(duration_s), "--json"]  # fmt: skip
    if live:
        argv += ["--live", "127.0.0.1:0"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    client = None
    if live:
        port = int(re.search(r"ws://127\.0\.0\.1:(\d+)", proc.stderr.readline()).group(1))
        client = threading.Thread(target=_slow_client, args=(port, stop), daemon=True)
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


def run(duration_s: float = 10.0, pairs: int = 3) -> list[dict[str, object]]:
    return [run_once(duration_s, live) for _ in range(pairs) for live in (True, False)]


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per run (10)")
    parser.add_argument("--pairs", type=int, default=3, help="alternated pairs (3)")
    args = parser.parse_args()
    print(table(run(args.duration, args.pairs)))


if __name__ == "__main__":
    main()
