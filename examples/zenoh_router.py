"""A Zenoh router on this machine, standing in for rmw_zenoh's ``rmw_zenohd`` where ROS is not installed.

    python examples/zenoh_router.py [--listen tcp/127.0.0.1:7447]

It uses only ``eclipse-zenoh`` (no gazeloop code) and routes what ``gazeloop run --publish
zenoh`` puts and what ``examples/ros2_listener.py`` (or a ROS 2 node under rmw_zenoh) subscribes
to.  Like ``rmw_zenohd`` it does not scout by multicast; unlike it, it listens on localhost only
unless told otherwise.  It prints ``router ZID on ENDPOINT`` once listening; SIGINT or SIGTERM
stops it.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

import zenoh


def open_session(mode: str, endpoints: str, endpoint: str, who: str) -> zenoh.Session | None:
    """A Zenoh session in ``mode`` with ``endpoints`` (``listen`` or ``connect``) ``[endpoint]`` and
    no multicast scouting, as rmw_zenoh configures its own; None (and one line on standard error)
    if it cannot open."""
    config = zenoh.Config()
    config.insert_json5("mode", f'"{mode}"')
    config.insert_json5(f"{endpoints}/endpoints", f'["{endpoint}"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        print(f"{who}: cannot {endpoints} {endpoint}: {err}", file=sys.stderr)
        return None


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python examples/zenoh_router.py")
    parser.add_argument("--listen", default="tcp/127.0.0.1:7447", help="the endpoint to listen on")
    args = parser.parse_args(argv)
    stop = stop_on_signals()
    session = open_session("router", "listen", args.listen, "zenoh_router")
    if session is None:
        return 1
    print(f"router {session.zid()} on {args.listen}", flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
