"""The recording's writer process: stream records on standard input, one MCAP file out.

``python -m runtime.recording.writer FILE.mcap`` reads the stream a ``RecordingTap`` writes
(``runtime.recording.stream``) until end of input, writes every record as ROS 2 messages in CDR
(topics in ``docs/recording.md``) with the foxglove SDK's MCAP writer (its Rust core: ~1 us a
message), and prints one JSON line: messages written, write errors, error.  The file gets a
finished chunk at least every ``FLUSH_S`` of recorded time, so a recording whose processes are
all killed loses at most that much (plus what the loop had not yet sent).

It runs at a lower priority than the loop (nice 10) and polls its input rather than blocking
on it (``_read_when_there``).  It ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C or a service
manager's stop reaches the whole process group, and the run, stopping, still sends its last
cycles and its summary.  End of input (the run closed the pipe, or died) is what ends it.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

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

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class CycleWriter:
    """Turns stream records into messages on a sink's channels."""

    def __init__(self, sink: McapSink) -> None:
        self.sink = sink
        self.topics: Topics | None = None
        self.last_time = 0.0
        self._last_flush = 0.0
        self._cycle: stream.CycleRecord | None = None

    def handle(self, kind: str, payload: bytes) -> None:
        if kind == "H":
            header = json.loads(payload)
            self.topics = Topics(tuple(header["views"]), self.sink.channel)
        elif self.topics is None:
            raise ValueError("the stream did not start with its header")
        elif kind == "C":
            self._cycle = stream.unpack_cycle(payload, len(self.topics.views))
            self.topics.write_cycle(self._cycle)
            self.last_time = self._cycle.time
            if self.last_time - self._last_flush >= FLUSH_S:
                self._last_flush = self.last_time
                self.sink.flush()
        elif kind == "X":
            if self._cycle is not None and self._cycle.estimate is not None:
                self.topics.write_estimate(self._cycle, stream.EXTRA.unpack(payload))
        elif kind == "T":
            self.topics.write_timing(*stream.TIMING.unpack(payload))
        elif kind == "Q":
            v = stream.TRUTH.unpack(payload)
            self.topics.write_truth(v[0], TargetTruth(v[1:4], v[4:7], v[7:9]))
        elif kind == "E":
            self.topics.write_event(json.loads(payload))
        elif kind == "D":
            self.topics.write_counters(json.loads(payload))
        elif kind == "M":
            value = json.loads(payload)
            self.sink.metadata(value["name"], value["data"])
        elif kind == "A":
            name, media, data = stream.parse_attachment(payload)
            self.sink.attach(name, media, data, 0)
        elif kind == "S":
            summary = json.loads(payload)
            self.sink.metadata("summary", {"json": json.dumps(summary), "digest": str(summary.get("digest"))})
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


def main(argv: list[str]) -> int:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    # Below the loop: on a CPU both want, the loop comes first (a backlog only waits in the pipe).
    os.nice(NICENESS)
    report: dict[str, Any] = {"messages": 0, "write_errors": 0, "error": None}
    try:
        typestore()  # load the types before the first record
        sink = McapSink(Path(argv[0]))
    except Exception as err:
        report["error"] = f"cannot write {argv[0]}: {err}"
        print(json.dumps(report), flush=True)
        return 1
    print(stream.READY, flush=True)  # the run starts its loop after this: the imports above take ~1 s of CPU
    writer = CycleWriter(sink)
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
        try:
            sink.close()
        except Exception as err:
            report["error"] = report["error"] or f"closing {argv[0]} failed: {err}"
    report["messages"], report["write_errors"] = sink.messages, sink.write_errors
    print(json.dumps(report), flush=True)
    return 0 if report["error"] is None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
