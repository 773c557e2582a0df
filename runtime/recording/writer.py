"""The recording's writer process: stream records on standard input, an MCAP file, a live view
and ROS 2 topics out (``--mcap``, ``--live``, ``--publish``: any of them).

``python -m runtime.recording.writer --views A,B --mcap FILE.mcap`` reads the stream a
``RecordingTap`` writes (``runtime.recording.stream``) until end of input, writes every record
as ROS 2 messages in CDR (topics in ``docs/recording.md``) with the foxglove SDK's MCAP writer
(its Rust core: ~1 us a message), and prints one JSON line: messages written, write errors,
error, and each other sink's figures.  The file gets a
finished chunk at least every ``FLUSH_S`` of recorded time, so a recording whose processes are
all killed loses at most that much (plus what the loop had not yet sent).

It runs at a lower priority than the loop (nice 10) and polls its input rather than blocking
on it (``_read_when_there``).  It ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C or a service
manager's stop reaches the whole process group, and the run, stopping, still sends its last
cycles and its summary.  End of input (the run closed the pipe, or died) is what ends it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from drivers.types import TargetTruth
from runtime.recording import stream
from runtime.recording.schemas import schema_text, typestore
from runtime.recording.topics import Topics

FLUSH_S = 0.05
"""Recorded time between finished chunks: the most a recording killed with SIGKILL loses here."""
CHUNK_BYTES = 256 * 1024
READ_BYTES = 1 << 20
NICENESS = 10
POLL_S = 0.01
"""How often the writer looks for new bytes: adds at most this to what a crash loses."""


class McapSink:
    """Channels by topic on one foxglove context writing one MCAP file."""

    all_at_once = False  # a channel a run never used is not in its recording

    def __init__(self, path: Path) -> None:
        self.context = foxglove.Context()
        options = MCAPWriteOptions(
            # lz4 on this thread: the default zstd on worker threads stalls ~5 ms a chunk
            compression=MCAPCompression.Lz4,
            chunk_size=CHUNK_BYTES,
            compression_threads=0,
            profile="ros2",
        )
        self.writer = foxglove.open_mcap(
            str(path), allow_overwrite=True, context=self.context, writer_options=options
        )
        self._channels: dict[str, foxglove.Channel] = {}
        self._last_flush = 0.0
        self.messages = 0
        self.write_errors = 0

    def channel(self, topic: str, typename: str) -> Callable[[bytes, int], None]:
        found = self._channels.get(topic)
        if found is None:
            schema = foxglove.Schema(name=typename, encoding="ros2msg", data=schema_text(typename).encode())
            found = self._channels[topic] = foxglove.Channel(
                topic, message_encoding="cdr", schema=schema, context=self.context
            )
        log = found.log

        def write(data: bytes, log_time_ns: int) -> None:
            try:
                log(data, log_time=log_time_ns)
                self.messages += 1
            except Exception:  # counted: a message that cannot be written is never dropped silently
                self.write_errors += 1

        return write

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.write_metadata(name, data)

    def attach(self, name: str, media_type: str, data: bytes, time_ns: int) -> None:
        self.writer.attach(log_time=time_ns, create_time=time_ns, name=name, media_type=media_type, data=data)

    def cycle(self, record: stream.CycleRecord) -> None:
        if record.time - self._last_flush >= FLUSH_S:  # a finished chunk: what a crash keeps
            self._last_flush = record.time
            self.writer.flush()

    def estimate(self, record: stream.CycleRecord, extra: tuple[Any, ...]) -> None:
        pass  # the channels have it

    def truth(self, time: float, truth: TargetTruth) -> None:
        pass  # the channels have it

    def close(self) -> None:
        self.writer.close()

    def start(self) -> None:
        pass  # writing since it was opened

    def report(self) -> dict[str, Any]:
        return {"messages": self.messages, "write_errors": self.write_errors}


class Sink(Protocol):
    """Where the writer's messages go: a recording (``McapSink``), a live view
    (``runtime.recording.live.LiveSink``) or ROS 2 (``runtime.ros2.publisher.ZenohSink``).
    ``channel`` makes a topic's writer; the rest are told what each record held."""

    all_at_once: bool  # make every channel before the first record (``Topics``)

    def channel(self, topic: str, typename: str) -> Callable[[bytes, int], None]: ...
    def metadata(self, name: str, data: dict[str, str]) -> None: ...
    def attach(self, name: str, media_type: str, data: bytes, time_ns: int) -> None: ...
    def cycle(self, record: stream.CycleRecord) -> None: ...
    def estimate(self, record: stream.CycleRecord, extra: tuple[Any, ...]) -> None: ...
    def truth(self, time: float, truth: TargetTruth) -> None: ...
    def close(self) -> None: ...
    def start(self) -> None: ...
    def report(self) -> dict[str, Any]: ...


class CycleWriter:
    """Turns stream records into messages on every sink's channels."""

    def __init__(self, sinks: Sequence[Sink], views: tuple[str, ...]) -> None:
        self.sinks = tuple(sinks)
        self.views = views
        self.topics = [Topics(views, sink.channel, all_at_once=sink.all_at_once) for sink in self.sinks]
        self._cycle: stream.CycleRecord | None = None

    def handle(self, kind: str, payload: bytes) -> None:
        if kind == "H":
            if tuple(json.loads(payload)["views"]) != self.views:
                raise ValueError("the stream's views are not the writer's")
        elif kind == "C":
            self._cycle = cycle = stream.unpack_cycle(payload, len(self.topics[0].views))
            for topics in self.topics:
                topics.write_cycle(cycle)
            for sink in self.sinks:
                sink.cycle(cycle)
        elif kind == "X":
            cycle = self._cycle
            if cycle is not None and cycle.estimate is not None:
                extra = stream.EXTRA.unpack(payload)
                for topics in self.topics:
                    topics.write_estimate(cycle, extra)
                for sink in self.sinks:
                    sink.estimate(cycle, extra)
        elif kind == "T":
            for topics in self.topics:
                topics.write_timing(*stream.TIMING.unpack(payload))
        elif kind == "Q":
            v = stream.TRUTH.unpack(payload)
            truth = TargetTruth(v[1:4], v[4:7], v[7:9])
            for topics in self.topics:
                topics.write_truth(v[0], truth)
            for sink in self.sinks:
                sink.truth(v[0], truth)
        elif kind == "E":
            for topics in self.topics:
                topics.write_event(json.loads(payload))
        elif kind == "D":
            for topics in self.topics:
                topics.write_counters(json.loads(payload))
        elif kind == "M":
            value = json.loads(payload)
            for sink in self.sinks:
                sink.metadata(value["name"], value["data"])
        elif kind == "A":
            name, media, data = stream.parse_attachment(payload)
            for sink in self.sinks:
                sink.attach(name, media, data, 0)
        elif kind == "S":
            summary = json.loads(payload)
            for sink in self.sinks:
                sink.metadata("summary", {"json": json.dumps(summary), "digest": str(summary.get("digest"))})
        else:
            raise ValueError(f"unknown record kind {kind!r}")


def _read_when_there(fd: int) -> bytes:
    """The next bytes on ``fd`` (non-blocking), polling every ``POLL_S``; empty at end of input.

    Polling, not a blocking read: a process blocked on a pipe is woken by each write as a
    "synchronous" wakeup, which Linux tends to run on the writer's CPU, where it preempts the
    loop for milliseconds (missed deadlines: 246-506 in 5 s against 10-53 without recording).
    A sleeping poller is woken by its own timer, on an idle CPU when there is one.
    """
    while True:
        try:
            return os.read(fd, READ_BYTES)
        except BlockingIOError:
            time.sleep(POLL_S)


def _avoid(cpu: int) -> None:
    """Keep this process, and every thread it starts later (Zenoh's, the live server's), off the
    loop's own CPU: sharing it, their wakeups preempt the loop (with publishing, ~20 misses in
    5 s against 0; docs/benchmarks.md)."""
    others = os.sched_getaffinity(0) - {cpu}
    if cpu >= 0 and others:
        os.sched_setaffinity(0, others)


def _sinks(args: argparse.Namespace, views: tuple[str, ...]) -> list[Sink]:
    sinks: list[Sink] = []
    if args.mcap is not None:
        try:
            sinks.append(McapSink(Path(args.mcap)))
        except Exception as err:  # the Rust writer's own message: a path it cannot create
            raise OSError(f"cannot write {args.mcap}: {err}") from None
    if args.live is not None:
        from runtime.recording.live import LiveSink

        host, _, port = args.live.rpartition(":")
        try:
            sinks.append(LiveSink(host, int(port), views))
        except Exception as err:
            raise OSError(f"cannot serve the live view on {args.live}: {err}") from None
    if args.publish is not None:
        from runtime.ros2.publisher import PublishOptions, ZenohSink

        try:
            sinks.append(ZenohSink(PublishOptions.from_json(json.loads(args.publish)), views))
        except Exception as err:  # zenoh's own message: a bad endpoint, config file or TLS setting
            why = str(err).split(" at /", 1)[0]  # without the Rust source line it came from
            raise OSError(f"cannot publish over Zenoh: {why}") from None
    return sinks


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m runtime.recording.writer")
    parser.add_argument("--mcap", help="record to this MCAP file")
    parser.add_argument("--live", metavar="HOST:PORT", help="serve the Foxglove WebSocket protocol here")
    parser.add_argument("--publish", metavar="JSON", help="publish on ROS 2 over Zenoh with these options")
    parser.add_argument("--avoid-cpu", type=int, default=-1, help="never run on this CPU (the loop's)")
    parser.add_argument("--views", required=True, help="the rig's view names, comma-separated")
    args = parser.parse_args(argv)
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    # Below the loop: on a CPU both want, the loop comes first (a backlog only waits in the pipe).
    os.nice(NICENESS)
    _avoid(args.avoid_cpu)
    report: dict[str, Any] = {"messages": 0, "write_errors": 0, "error": None}
    try:
        typestore()  # load the types before the first record
        views = tuple(args.views.split(","))
        sinks = _sinks(args, views)
    except Exception as err:
        report["error"] = str(err)
        print(json.dumps(report), flush=True)
        return 1
    try:
        writer = CycleWriter(sinks, views)  # every sink's channels, before a live server starts
        for sink in sinks:
            sink.start()
    except Exception as err:
        report["error"] = f"cannot serve: {err}"
        print(json.dumps(report), flush=True)
        return 1
    # the run starts its loop after this line: the imports above take ~1 s of CPU
    ready: dict[str, Any] = {}
    for sink in sinks:
        ready.update(sink.report())
    print(stream.READY, json.dumps(ready), flush=True)
    records = stream.Records()
    fd = sys.stdin.fileno()
    os.set_blocking(fd, False)
    try:
        while data := _read_when_there(fd):
            for kind, payload in records.feed(data):
                writer.handle(kind, payload)
        if records.pending:
            report["error"] = f"the stream ended inside a record ({records.pending} bytes lost)"
    except Exception as err:  # one line for the run's summary, never a traceback
        report["error"] = f"recording failed: {type(err).__name__}: {err}"
    finally:
        for sink in sinks:
            try:
                sink.close()
            except Exception as err:
                report["error"] = report["error"] or f"closing failed: {err}"
    for sink in sinks:
        report.update(sink.report())
    print(json.dumps(report), flush=True)
    return 0 if report["error"] is None else 1


if __name__ == "__main__":
    status = main(sys.argv[1:])
    sys.stdout.flush()
    # Every sink is closed and the report printed: exit now.  The foxglove SDK's exit hook would
    # wait on a live client that stopped reading (~10 s), and the run's shutdown waits for us.
    os._exit(status)
