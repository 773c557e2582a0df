"""A ROS 2 subscriber without ROS: every topic of a domain, as rmw_zenoh would receive it.

    python examples/ros2_listener.py [--connect tcp/127.0.0.1:7447] [--domain 0]
                                     [--duration S] [--until-gone] [--json] [--msg PKG=DIR ...]

It uses only ``eclipse-zenoh``, ``rosbags`` and ``zenoh_router.py`` beside it (no gazeloop
code), so it checks a publisher from the outside: per topic, the data key
(``DOMAIN/TOPIC/PKG::msg::dds_::NAME_/RIHS01_HEX``) with its type hash against the one
``rosbags`` computes from the type's definition; the 33-byte
attachment (int64 sequence number, int64 source time in ns since the UNIX epoch, the GID's
length 16, the GID); gaps in the sequence numbers; the payload, decoded by ``rosbags``' CDR
deserializer; the latency from the source time and from the header stamp to arrival.  It also
lists the liveliness tokens (``@ros2_lv/DOMAIN/...``) that make nodes and topics visible in
``ros2 node list`` and ``ros2 topic list``, which of them left, and any that rmw_zenoh's graph
would refuse (its chunk count and QoS parsing).

It prints ``listening`` once subscribed, then at the end (after ``--duration`` seconds, when a
node it saw leaves with ``--until-gone``, or on SIGINT/SIGTERM) a report, as one JSON object
with ``--json``.  ``--msg gazeloop_msgs=runtime/recording/msg`` teaches it the ``.msg`` files
of a package of one's own (then it decodes and checks those types too).
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from zenoh_router import open_session, stop_on_signals  # beside this file

ATTACHMENT = struct.Struct("<qqB")
STAMP = struct.Struct("<iI")  # std_msgs/Header's stamp, right after the 4-byte CDR header


@dataclass
class TopicSeen:
    key: str
    typename: str
    type_hash: str
    hash_ok: bool | None  # None: a type rosbags does not know
    messages: int = 0
    bad_attachments: int = 0
    decoded: int = 0
    decode_errors: int = 0
    sequence_gaps: int = 0
    missing: int = 0  # messages the sequence numbers skipped after the first one heard
    last_sequence: dict[bytes, int] = field(default_factory=dict)
    latency_ns: list[int] = field(default_factory=list)
    stamp_latency_ns: list[int] = field(default_factory=list)
    frame_id: str | None = None  # the last header's
    first_sequence: int | None = None
    last: object = None  # the last message decoded

    def report(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "type": self.typename,
            "type_hash": self.type_hash,
            "hash_ok": self.hash_ok,
            "messages": self.messages,
            "bad_attachments": self.bad_attachments,
            "decoded": self.decoded,
            "decode_errors": self.decode_errors,
            "sequence_gaps": self.sequence_gaps,
            "missing": self.missing,
            "publishers": len(self.last_sequence),
            "first_sequence": self.first_sequence,
            "frame_id": self.frame_id,
            "latency_us": _percentiles(self.latency_ns),
            "stamp_latency_us": _percentiles(self.stamp_latency_ns),
            "last": repr(self.last)[:300] if self.last is not None else None,
        }


def _percentiles(values_ns: list[int]) -> dict[str, float] | None:
    if not values_ns:
        return None
    ordered = sorted(values_ns)
    pick = lambda q: round(ordered[min(len(ordered) - 1, int(q * len(ordered)))] / 1e3, 1)  # noqa: E731
    return {"p50": pick(0.5), "p99": pick(0.99), "max": round(ordered[-1] / 1e3, 1), "n": len(ordered)}


def token_problem(key: str) -> str | None:
    """What rmw_zenoh's graph would refuse in a liveliness token, or None: 9 chunks for a node, 13
    for an endpoint, none empty; an endpoint's QoS chunk in six ':' groups of 1, 1, 2, 2, 2, 3
    ','-separated fields (rmw_zenoh's ``keyexpr_to_qos``)."""
    chunks = key.split("/")
    if any(not c for c in chunks):
        return "an empty chunk"
    kinds = {"NN": 9, "MP": 13, "MS": 13, "SS": 13, "SC": 13}
    if len(chunks) < 6 or kinds.get(chunks[5]) != len(chunks):
        return f"{len(chunks)} chunks for entity kind {chunks[5] if len(chunks) > 5 else '?'}"
    if chunks[5] != "NN":
        groups = chunks[12].split(":")
        if [len(g.split(",")) for g in groups] != [1, 1, 2, 2, 2, 3]:
            return f"QoS chunk {chunks[12]!r}"
    return None


def ros_type(dds_name: str) -> str | None:
    """``pkg::msg::dds_::Name_`` as ROS spells it, ``pkg/msg/Name`` (None if not that form)."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


class Listener:
    def __init__(self, domain: int, packages: dict[str, Path]) -> None:
        self.domain = domain
        self.store = get_typestore(Stores.ROS2_JAZZY)
        for package, folder in packages.items():
            for path in sorted(folder.glob("*.msg")):
                self.store.register(get_types_from_msg(path.read_text(), f"{package}/msg/{path.stem}"))
        self.topics: dict[str, TopicSeen] = {}
        self.malformed_keys: list[str] = []
        self.tokens: dict[str, bool] = {}  # key -> still alive
        self.bad_tokens: dict[str, str] = {}  # key -> what rmw_zenoh's graph would refuse
        self.node_left = threading.Event()
        self.lock = threading.Lock()

    def on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self.lock:
            alive = sample.kind == zenoh.SampleKind.PUT
            self.tokens[key] = alive
            problem = token_problem(key)
            if problem is not None:
                self.bad_tokens[key] = problem
            if not alive and "/NN/" in key:
                self.node_left.set()

    def on_sample(self, sample: zenoh.Sample) -> None:
        arrived = time.time_ns()
        key = str(sample.key_expr)
        with self.lock:
            seen = self.topics.get(key) or self._new_topic(key)
            if seen is None:
                return
            seen.messages += 1
            attachment = bytes(sample.attachment.to_bytes()) if sample.attachment is not None else b""
            if len(attachment) != ATTACHMENT.size + 16 or attachment[16] != 16:
                seen.bad_attachments += 1
            else:
                sequence, source_ns, _ = ATTACHMENT.unpack_from(attachment)
                gid = attachment[17:]
                last = seen.last_sequence.get(gid)
                if last is not None and sequence != last + 1:
                    seen.sequence_gaps += 1
                    seen.missing += max(0, sequence - last - 1)
                if seen.first_sequence is None:
                    seen.first_sequence = sequence
                seen.last_sequence[gid] = sequence
                seen.latency_ns.append(arrived - source_ns)
            payload = bytes(sample.payload.to_bytes())
            if seen.hash_ok is None:
                return
            try:
                message = self.store.deserialize_cdr(payload, seen.typename)
            except Exception as err:  # counted: what a ROS subscriber could not read
                seen.decode_errors += 1
                seen.last = f"cannot decode: {err}"
                return
            seen.decoded += 1
            seen.last = message
            header = getattr(message, "header", None)
            seen.frame_id = None if header is None else header.frame_id
            if header is not None and header.stamp.sec > 0:
                sec, nanosec = STAMP.unpack_from(payload, 4)
                seen.stamp_latency_ns.append(arrived - (sec * 1_000_000_000 + nanosec))

    def _new_topic(self, key: str) -> TopicSeen | None:
        chunks = key.split("/")
        typename = ros_type(chunks[-2]) if len(chunks) >= 4 else None
        if typename is None or chunks[0] != str(self.domain) or not chunks[-1].startswith("RIHS01_"):
            self.malformed_keys.append(key)
            return None
        topic = "/" + "/".join(chunks[1:-2])
        known = typename in self.store.types
        hash_ok = self.store.hash_rihs01(typename) == chunks[-1] if known else None
        seen = self.topics[topic] = TopicSeen(key, typename, chunks[-1], hash_ok)
        self.topics[key] = seen  # found again by its key
        return seen

    def report(self) -> dict[str, Any]:
        with self.lock:
            topics = {name: t.report() for name, t in self.topics.items() if name.startswith("/")}
            return {
                "topics": topics,
                "malformed_keys": self.malformed_keys,
                "tokens": sorted(k for k, alive in self.tokens.items() if alive),
                "tokens_gone": sorted(k for k, alive in self.tokens.items() if not alive),
                "bad_tokens": self.bad_tokens,
            }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python examples/ros2_listener.py")
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the router's endpoint")
    parser.add_argument("--domain", type=int, default=0, help="the ROS domain id")
    parser.add_argument("--duration", type=float, default=3600.0, help="listen at most this long (s)")
    parser.add_argument("--until-gone", action="store_true", help="stop when a node seen leaves")
    parser.add_argument("--json", action="store_true", help="the report as one JSON object")
    parser.add_argument("--msg", action="append", default=[], metavar="PKG=DIR", help="PKG's .msg files")
    args = parser.parse_args(argv)
    packages = {}
    for item in args.msg:
        package, _, folder = item.partition("=")
        packages[package] = Path(folder)
    stop = stop_on_signals()
    session = open_session("client", "connect", args.connect, "ros2_listener")
    if session is None:
        return 1
    listener = Listener(args.domain, packages)
    tokens = session.liveliness().declare_subscriber(
        f"@ros2_lv/{args.domain}/**", listener.on_token, history=True
    )
    data = session.declare_subscriber(f"{args.domain}/**", listener.on_sample)
    print("listening", flush=True)
    deadline = time.monotonic() + args.duration
    while not stop.is_set() and time.monotonic() < deadline:
        if args.until_gone and listener.node_left.is_set():
            break
        stop.wait(0.05)
    data.undeclare()
    tokens.undeclare()
    session.close()
    report = listener.report()
    if args.json:
        print(json.dumps(report), flush=True)
    else:
        for name, topic in report["topics"].items():
            latency = topic["latency_us"] or {}
            print(
                f"{name} [{topic['type']}] hash {'ok' if topic['hash_ok'] else topic['hash_ok']}:"
                f" {topic['messages']} messages, {topic['decoded']} decoded, {topic['sequence_gaps']} gaps,"
                f" latency p50 {latency.get('p50')} us p99 {latency.get('p99')} us"
            )
        for token in report["tokens"] + report["tokens_gone"]:
            print(("   " if token in report["tokens"] else "gone ") + token)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
