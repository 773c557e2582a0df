"""Reading a recording back: its files, its metadata, and its cycles' inputs in order.

``Recording`` opens a finished file (an unfinished one, from a run killed before it closed
its file, is refused with the command that repairs it: ``gazeloop record recover``).
``CycleInputs`` walks the recorded device inputs cycle by cycle for a replay, reading the
file once, front to back.
"""

from __future__ import annotations

import bisect
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import McapReader, make_reader
from mcap.summary import Summary

from drivers.errors import ConfigurationError
from drivers.types import FeatureFrame, HeadState, TargetTruth
from runtime.recording import cdr
from runtime.recording.topics import view_topic

MCAP_MAGIC = b"\x89MCAP0\r\n"


class Recording:
    """A finished recording, open for reading.  ``ConfigurationError`` (one line) when the file
    is not one, or is unfinished."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._file: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 - closed by close()
        except OSError as err:
            raise ConfigurationError(f"{path}: cannot read the recording: {err.strerror}") from None
        if self._file.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            self.close()
            raise ConfigurationError(f"{path}: not an MCAP recording")
        self._file.seek(0)
        try:
            self._reader: McapReader = make_reader(self._file)
            summary = self._reader.get_summary()
        except (McapError, ValueError, EOFError, OSError):  # OSError: too short to seek in
            summary = None
        if summary is None or summary.statistics is None:
            self.close()
            raise ConfigurationError(
                f"{path}: the recording was not finished (its run was killed?);"
                f" `gazeloop record recover {path} -o FIXED.mcap` makes a finished copy"
            )
        self.summary: Summary = summary
        self.metadata = {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        if "run" not in self.metadata:
            self.close()
            raise ConfigurationError(f"{path}: an MCAP file, but not a gazeloop recording (no run metadata)")
        self.views = tuple(self.metadata["run"]["views"].split(","))
        self.rate_hz = float(self.metadata["run"]["rate_hz"])

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)

    def recorded_summary(self) -> dict[str, Any] | None:
        """The run's summary as it printed it, or None (a run that never finished its file)."""
        found = self.metadata.get("summary")
        return None if found is None else json.loads(found["json"])

    def attachments(self) -> dict[str, bytes]:
        return {a.name: a.data for a in self._reader.iter_attachments()}

    def message_counts(self) -> dict[str, int]:
        """Messages per topic."""
        stats = self.summary.statistics
        assert stats is not None
        counts: dict[str, int] = {}
        for channel_id, channel in self.summary.channels.items():
            counts[channel.topic] = counts.get(channel.topic, 0) + stats.channel_message_counts.get(
                channel_id, 0
            )
        return counts

    def last_cycle(self) -> int:
        """Index of the last cycle recorded (every message is logged at its cycle's time)."""
        stats = self.summary.statistics
        assert stats is not None
        return round(stats.message_end_time / self.period_ns)

    def messages(self, topics: Sequence[str]) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time ns, CDR bytes) of ``topics``, in the order written: log-time order, as
        one writer wrote them cycle by cycle (and ~40 % faster to read than a merge by log time)."""
        found = self._reader.iter_messages(topics=list(topics), log_time_order=False)
        for _schema, channel, message in found:
            yield channel.topic, message.log_time, message.data


class CycleInputs:
    """What the loop read in each recorded cycle, for the replay devices of one recording.

    ``load(index)`` makes ``frames``, ``heads`` and ``estimate`` those of cycle ``index`` (called
    with increasing indices, by whichever replay device reads first in a cycle); ``truth`` holds
    every ground-truth answer recorded so far in the last ``TRUTH_KEPT_S``, by the time asked.
    """

    TRUTH_KEPT_S = 2.0

    def __init__(self, recording: Recording) -> None:
        self.recording = recording
        self._frame_topics = {view_topic(v, "frame"): v for v in recording.views}
        self._head_topics = {view_topic(v, "head"): v for v in recording.views}
        topics = [*self._frame_topics, *self._head_topics, "/gazeloop/estimate", "/gazeloop/truth"]
        self._messages = recording.messages(topics)
        self._ahead = next(self._messages, None)
        self.index = -1
        self.frames: dict[str, FeatureFrame | None] = {}
        self.heads: dict[str, HeadState] = {}
        self.estimate: tuple[float, ...] | None = None
        self.truth: dict[float, TargetTruth] = {}
        self._truth_times: list[float] = []

    def next_index(self) -> int | None:
        """The next cycle the recording holds after the one loaded (None after the last)."""
        if self._ahead is None:
            return None
        return round(self._ahead[1] / self.recording.period_ns)

    def load(self, index: int) -> None:
        if index == self.index:
            return
        self.index = index
        self.frames, self.heads, self.estimate = {}, {}, None
        period_ns = self.recording.period_ns
        while self._ahead is not None:
            topic, log_time, data = self._ahead
            cycle = round(log_time / period_ns)
            if cycle > index:
                break
            if cycle == index:
                self._take(topic, data)
            self._ahead = next(self._messages, None)
        self._forget_old_truth(index * period_ns * 1e-9)

    def _take(self, topic: str, data: bytes) -> None:
        view = self._frame_topics.get(topic)
        if view is not None:
            self.frames[view] = cdr.decode_feature_frame(data)[1]
            return
        view = self._head_topics.get(topic)
        if view is not None:
            self.heads[view] = cdr.decode_head_state(data)[1]
        elif topic == "/gazeloop/estimate":
            self.estimate = cdr.decode_target_estimate(data)[1]
        else:
            time, truth = cdr.decode_target_truth(data)
            if time not in self.truth:
                bisect.insort(self._truth_times, time)
            self.truth[time] = truth

    def truth_at(self, time: float) -> TargetTruth:
        """The recorded answer for ``time``; a time not asked in the recorded run: the position
        interpolated between the nearest answers kept, the shape of the nearer one."""
        found = self.truth.get(time)
        if found is not None:
            return found
        times = self._truth_times
        if not times:
            raise ConfigurationError(f"{self.recording.path}: no ground truth recorded near {time:.3f} s")
        i = bisect.bisect_left(times, time)
        if i == 0 or i == len(times):
            return self.truth[times[min(i, len(times) - 1)]]
        t0, t1 = times[i - 1], times[i]
        a, b = self.truth[t0], self.truth[t1]
        w = (time - t0) / (t1 - t0)
        x, y, z = (p + w * (q - p) for p, q in zip(a.position, b.position, strict=True))
        nearer = a if w < 0.5 else b
        return TargetTruth((x, y, z), nearer.axis, nearer.semi_axes)

    def _forget_old_truth(self, now: float) -> None:
        times = self._truth_times
        if len(times) > 4096:
            cut = bisect.bisect_left(times, now - self.TRUTH_KEPT_S)
            for t in times[:cut]:
                del self.truth[t]
            del times[:cut]
