"""The loop's side of a recording: every cycle into a pipe to the writer process, never waiting.

``RecordingTap`` gets each cycle's canonical bytes from the digest (``DigestRecorder`` sinks),
each cycle's timing from the scheduler (``timed``), the simulator's ground truth through
``watch_truth``, the gazeloop loggers' warnings and the devices' counters, and appends them to a
buffer as stream records (``runtime.recording.stream``).  Every ``FLUSH_CYCLES`` cycles the
buffer goes to the writer's pipe with one non-blocking write: when the writer falls behind, the
pipe fills and the bytes wait in the buffer; past ``MAX_PENDING_BYTES`` whole cycles are
dropped, counted, and reported in the summary (``dropped_cycles``).  Nothing here blocks the
loop: the writer does the encoding and the disk.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import select
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from drivers.errors import ConfigurationError
from drivers.interfaces import GroundTruthSource
from drivers.types import TargetTruth
from runtime.clock import Clock
from runtime.recording import stream
from runtime.scheduler import Cycle

FLUSH_CYCLES = 10
"""Cycles per pipe write: ~10 ms of data at 1 kHz, the most a killed run loses on the loop's side."""
MAX_PENDING_BYTES = 16 << 20
"""Bytes held for a writer that fell behind (~10 s of a 1 kHz rig) before cycles are dropped."""
COUNTERS_EVERY_S = 1.0
"""How often the devices' and the tracker's counters are recorded (``/diagnostics``): ~0.15 ms each time."""
TRUTH_EVERY_S = 0.01
"""How often the simulator's truth is recorded at the cycle's time (besides every time it is asked)."""
WRITER_READY_S = 60.0
"""How long the start waits for the writer process (a loaded machine imports slowly)."""
WRITER_EXIT_S = 30.0
"""How long closing waits for the writer to take the last bytes and finish the file."""
_PIPE_BYTES = 1 << 20
_F_SETPIPE_SZ = 1031  # fcntl.F_SETPIPE_SZ, named only from Python 3.10 on some platforms

log = logging.getLogger("gazeloop.recording")


class RecordingTap:
    """One recording: starts the writer process on ``path`` and feeds it.

    Contract: ``start`` once, then per cycle ``cycle`` (a digest sink) and ``timed``, then
    ``close`` once with the run's summary; ``close`` returns the recording's own summary.
    """

    def __init__(
        self,
        path: Path | None,
        view_names: tuple[str, ...],
        rate_hz: float,
        live: str | None = None,
        publish: Mapping[str, Any] | None = None,
        loop_cpu: int = -1,
    ) -> None:
        self.path = path
        self.live = live
        self.publish = publish
        self.live_port: int | None = None  # the port the live view serves on, once ready
        self.ready: dict[str, Any] = {}  # what the writer said when it was ready
        self._name = _what(path, live)
        self.clock: Clock | None = None  # the run's: its UNIX time at zero goes to the writer
        self.view_names = view_names
        self.counters: Callable[[], Mapping[str, Mapping[str, Any]]] | None = None
        self._buffer = bytearray()
        self._pending = bytearray()
        self._counters_every = max(1, round(COUNTERS_EVERY_S * rate_hz))
        self._truth_every = max(1, round(TRUTH_EVERY_S * rate_hz))
        self._truth: GroundTruthSource | None = None
        self._last_uncertainty: object = None
        self._time = 0.0
        self.cycles = 0
        self.dropped_cycles = 0
        self._unflushed = 0
        self._broken: str | None = None
        self._events: deque[bytes] = deque()  # from any thread; moved into the buffer by the loop's
        self._handler = _EventHandler(self)
        self._logger = logging.getLogger("gazeloop")
        self._logger_level = self._logger.level
        self._process = _start_writer(path, live, publish, view_names, loop_cpu)
        self._fd = self._process.stdin.fileno()  # type: ignore[union-attr]
        os.set_blocking(self._fd, False)
        with contextlib.suppress(OSError):  # a bigger pipe rides out longer writer stalls
            fcntl.fcntl(self._fd, _F_SETPIPE_SZ, _PIPE_BYTES)
        self._buffer += stream.json_record(b"H", {"views": list(view_names), "rate_hz": rate_hz})
        # INFO too (a drive's EMCY is logged at INFO): the CLI's own handler still prints WARNING up
        self._logger.addHandler(self._handler)
        if self._logger.getEffectiveLevel() > logging.INFO:
            self._logger.setLevel(logging.INFO)

    # ---- before the loop

    def wait_ready(self, timeout_s: float = WRITER_READY_S) -> None:
        """Wait until the writer has started (its imports cost ~1 s of CPU, which a loop already
        running would share); ``ConfigurationError`` if it failed to, with its reason.  Its
        ``ready`` line may carry JSON: ``live_port``, the live view's port."""
        stdout = self._process.stdout
        assert stdout is not None
        ready, _, _ = select.select([stdout], [], [], timeout_s)
        line = stdout.readline().decode().strip() if ready else ""
        word, _, started = line.partition(" ")
        if word == stream.READY:
            self.ready = json.loads(started or "{}")
            self.live_port = self.ready.get("live_port")
            return
        self._process.kill()
        out, _ = self._process.communicate()
        text = (line + "\n" + out.decode()).strip().splitlines()
        try:
            why = json.loads(text[-1]).get("error") if text else None
        except ValueError:
            why = None
        raise ConfigurationError(f"{self._name}: could not start: {why or 'the writer did not start'}")

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._buffer += stream.json_record(b"M", {"name": name, "data": dict(data)})

    def attach(self, name: str, media_type: str, data: bytes) -> None:
        self._buffer += stream.attachment_record(name, media_type, data)

    def watch_truth(self, source: GroundTruthSource) -> GroundTruthSource:
        """``source`` with every answer recorded (the metrics' queries, replayed exactly)."""
        self._truth = _RecordedTruth(source, self)
        return self._truth

    # ---- every cycle (loop thread)

    def cycle(self, cycle: Cycle, packed: bytes) -> None:
        """A ``DigestRecorder`` sink: the cycle's canonical bytes and its estimate's extras."""
        if self._pending_bytes() > MAX_PENDING_BYTES:
            self.dropped_cycles += 1
            return
        self._time = cycle.time
        if not self.cycles and self.clock is not None:  # started by now: its zero is known
            self.metadata("clock", {"unix_time_ns_at_zero": str(self.clock.unix_time_ns_at_zero)})
        add = self._buffer.extend
        add(stream.record(b"C", packed))
        estimate = cycle.estimate
        if estimate is not None:
            shape = estimate.shape
            (u1, v1), (u2, v2) = estimate.centroids_px
            u = estimate.uncertainty
            if u is None:
                cov: tuple[float, ...] = (0.0,) * 13
            else:
                cov = (u.time, *u.position, *u.covariance.position.ravel().tolist())
            add(
                stream.record(
                    b"X",
                    stream.EXTRA.pack(
                        *shape.axis_rig, *shape.semi_axes, shape.samples, u1, v1, u2, v2, u is not None, *cov
                    ),
                )
            )
        if self._truth is not None and cycle.index % self._truth_every == 0:
            self._truth.target_truth(cycle.time)
        if self.counters is not None and cycle.index % self._counters_every == 0:
            self._buffer += stream.json_record(b"D", {"time": cycle.time, "counters": self.counters()})
        self.cycles += 1

    def timed(self, index: int, lateness_ns: int, compute_ns: int, cycle_ns: int, missed: bool) -> None:
        """A scheduler observer: the cycle's timing, once its work is done."""
        self._buffer += stream.record(
            b"T", stream.TIMING.pack(index, lateness_ns, compute_ns, cycle_ns, missed)
        )
        if missed:
            self.event(logging.WARNING, "gazeloop.scheduler", f"cycle {index} missed its deadline")
        self._unflushed += 1
        if self._unflushed >= FLUSH_CYCLES:  # counted, not by index: a real-time run skips indices
            self._unflushed = 0
            self._flush()

    def event(self, level: int, name: str, message: str) -> None:
        self._buffer += stream.json_record(
            b"E", {"time": self._time, "level": level, "name": name, "msg": message}
        )

    def truth(self, time: float, value: TargetTruth) -> None:
        self._buffer += stream.record(
            b"Q", stream.TRUTH.pack(time, *value.position, *value.axis, *value.semi_axes)
        )

    # ---- after the loop

    def close(self, summary: Mapping[str, Any]) -> dict[str, Any]:
        """Send the summary, let the writer finish the file; the recording's figures."""
        self._logger.removeHandler(self._handler)
        self._logger.setLevel(self._logger_level)
        if summary.get("error"):
            self.event(logging.ERROR, "gazeloop.session", f"the run failed: {summary['error']}")
        if self.counters is not None:  # the final counts, as the summary has them
            self._buffer += stream.json_record(b"D", {"time": self._time, "counters": self.counters()})
        own = {"cycles": self.cycles, "dropped_cycles": self.dropped_cycles}
        self._buffer += stream.json_record(b"S", {**summary, "recording": own})
        self._flush()
        result: dict[str, Any] = {}
        deadline = time.monotonic() + WRITER_EXIT_S
        self._drain(deadline)
        try:
            # closes the pipe (end of input), then waits for the writer to finish the file
            out, _ = self._process.communicate(timeout=max(0.1, deadline - time.monotonic()))
            result = json.loads(out.decode().strip().splitlines()[-1]) if out.strip() else {}
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.communicate()
            result = {"error": f"the writer did not finish within {WRITER_EXIT_S:.0f} s"}
        except ValueError:
            result = {"error": "the writer's report was not JSON"}
        error = result.get("error") or self._broken
        if error is None and self._process.returncode != 0:
            error = f"the writer exited with status {self._process.returncode}"
        return {
            "path": None if self.path is None else str(self.path),
            "cycles": self.cycles,
            "dropped_cycles": self.dropped_cycles,
            "messages": result.get("messages", 0),
            "write_errors": result.get("write_errors", 0),
            "live_port": result.get("live_port"),
            "live_messages": result.get("live_messages", 0),
            "live_lagging_clients": result.get("live_lagging_clients", []),
            "live_full_outboxes": result.get("live_full_outboxes", 0),
            "publish": result.get("publish"),
            "error": error,
        }

    # ---- the pipe

    def _pending_bytes(self) -> int:
        return len(self._pending) + len(self._buffer)

    def _flush(self) -> None:
        while self._events:
            self._buffer += self._events.popleft()
        if self._broken is not None:
            self._buffer.clear()
            return
        self._pending += self._buffer
        self._buffer.clear()
        try:
            written = os.write(self._fd, self._pending)
        except BlockingIOError:
            return  # the pipe is full: the bytes wait for the next flush
        except OSError as err:
            self._broken = f"the writer stopped reading: {err.strerror}"
            self._pending.clear()
            return
        del self._pending[:written]

    def _drain(self, deadline: float) -> None:
        """Everything still held, to the writer, until ``deadline`` (monotonic s): after the
        loop, so waiting is allowed, but never for a writer that stopped reading."""
        while self._events:
            self._buffer += self._events.popleft()
        self._pending += self._buffer
        self._buffer.clear()
        while self._pending and self._broken is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._broken = f"the writer did not take the last {len(self._pending)} bytes in time"
                break
            select.select([], [self._fd], [], remaining)
            try:
                del self._pending[: os.write(self._fd, self._pending)]
            except BlockingIOError:
                continue
            except OSError as err:
                self._broken = f"the writer stopped reading: {err.strerror}"
        self._pending.clear()


class _RecordedTruth:
    """A ground-truth source whose every answer is also recorded."""

    def __init__(self, source: GroundTruthSource, tap: RecordingTap) -> None:
        self.source = source
        self.tap = tap

    def target_truth(self, time: float) -> TargetTruth:
        value = self.source.target_truth(time)
        self.tap.truth(time, value)
        return value


class _EventHandler(logging.Handler):
    """gazeloop's log records from INFO up (reconnects, EMCY, faults, warnings), recorded as events."""

    def __init__(self, tap: RecordingTap) -> None:
        super().__init__(logging.INFO)
        self.tap = tap

    def emit(self, record: logging.LogRecord) -> None:
        self.tap.event(record.levelno, record.name, record.getMessage())


def _what(path: Path | None, live: str | None) -> str:
    """What a writer that fails to start was for, in its error."""
    if path is not None:
        return str(path)
    return f"the live view on {live}" if live is not None else "the ROS 2 publisher"


def _start_writer(
    path: Path | None,
    live: str | None,
    publish: Mapping[str, Any] | None,
    views: tuple[str, ...],
    loop_cpu: int,
) -> subprocess.Popen[bytes]:
    argv = [sys.executable, "-m", "runtime.recording.writer", "--views", ",".join(views)]
    argv += ["--avoid-cpu", str(loop_cpu)]
    if path is not None:
        folder = path.parent
        if path.is_dir() or not folder.is_dir() or not os.access(folder, os.W_OK):
            raise ConfigurationError(f"{path}: cannot record there (not a writable file path)")
        argv += ["--mcap", str(path)]
    if live is not None:
        argv += ["--live", live]
    if publish is not None:
        argv += ["--publish", json.dumps(dict(publish))]
    return subprocess.Popen(
        argv,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        cwd=os.getcwd(),
    )
