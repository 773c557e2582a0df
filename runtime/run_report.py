"""``gazeloop report run FILE.mcap -o REPORT.html``: a recorded run on one self-contained page.

``write_run_report`` reads a recording (``runtime.recording.reader.Recording``) once, front to
back, and writes one HTML file whose plots are PNG images inside it (matplotlib, Agg): no
external file, no script.  Its sections:

* trajectory: the estimated target centre, x, y and z over time and seen from above and from
  the front, with the simulator's truth (``/gazeloop/truth``) when the run recorded it;
* errors: each estimate's position error against the truth at the estimate's time (the answer
  recorded for that time, else interpolated between the recorded answers around it), and each
  view's measured image offset of the target from the principal point of the tracker's
  intrinsics: the error the gaze loop drives to zero, as the cameras saw it.  The gaze error
  against the truth needs the camera poses each estimate used, which are not recorded: the
  run's own figure (summary) is quoted beside it;
* heads: each axis' encoder angle (``/gazeloop/joint_states``) against the setpoint sent in
  the same cycle (``/gazeloop/joint_setpoints``);
* frames: each view's windows per frame, its lost frames (first window, the one tracked,
  flagged lost) and its cycles without a new frame;
* timing: histograms of lateness, compute and cycle time (``/gazeloop/timing``);
* deadlines: missed deadlines, skipped cycles and the run's events (``/gazeloop/events``) on
  one timeline, and the first events listed;
* counters: the final counters of the run's summary, else the last ``/diagnostics``;
* run: the summary's figures, the cycles the recording lost, the versions and the rig file.

Long recordings are thinned, never plotted point by point: a time series keeps the cycles that
are a multiple of ``ceil(cycles / MAX_SAMPLES)``, and counts and errors are summed in at most
``MAX_BINS`` bins of equal length.  Only the sampled cycles' joint states and estimates are
decoded with the generic (slow) deserialiser; every frame, timing, estimate and truth message
is read with the hand decoders.  Memory does not grow with the recording's length beyond the
bins and samples (the truth kept for matching covers ``TRUTH_KEPT_S``).
"""

from __future__ import annotations

import argparse
import base64
import bisect
import html
import io
import math
import tempfile
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, TextIO

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from numpy.typing import NDArray

from drivers.errors import ConfigurationError
from drivers.types import WindowFlags
from runtime.calibration.rig_geometry import tracking_geometry
from runtime.cli_types import output_file
from runtime.recording import cdr
from runtime.recording.metadata import RIG_ATTACHMENT
from runtime.recording.reader import Recording
from runtime.recording.schemas import typestore
from runtime.recording.topics import DIAGNOSTICS, ESTIMATE, JOINT_STATE, LOG, view_topic
from runtime.replay import recorded_rig

MAX_SAMPLES = 2000
"""Most samples of a plotted time series."""
MAX_BINS = 400
"""Most bins counts and errors are summed in over the run."""
TRUTH_KEPT_S = 2.0
"""How far back (log time) truth answers are kept for matching estimates."""
TRUTH_WAIT_S = 0.1
"""How long (log time) an estimate waits for the truth answer recorded for its own time: that
answer is logged in the estimate's cycle, but not necessarily after it."""
EVENTS_LISTED = 200
"""Events listed in the page, folded (every event is on the timeline and in the counts per logger)."""
PROGRESS_EVERY = 4096
"""Messages between redraws of the progress line."""
_LOST = int(WindowFlags.LOST)
_HIST_EDGES_US = np.concatenate(([0.0], np.logspace(-1, 7, 161)))
"""Histogram bins of durations, us: everything under 0.1 us (zeros) in the first, then 20 a decade
up to 10 s."""
_TRUTH = "/gazeloop/truth"
_ESTIMATE = "/gazeloop/estimate"
_TIMING = "/gazeloop/timing"
_EVENTS = "/gazeloop/events"
_JOINT_STATES = "/gazeloop/joint_states"
_JOINT_SETPOINTS = "/gazeloop/joint_setpoints"
_DIAGNOSTICS = "/diagnostics"
_DPI = 100


# ---- the recording's cycles, thinned


class Grid:
    """Cycles ``0 .. cycles - 1`` at ``period_s``: which are sampled (``sample_every``), and the
    bin of ``bin_cycles`` each falls in (1, 2 or 5 times a power of ten: the fewest that make at
    most ``MAX_BINS`` bins)."""

    def __init__(self, cycles: int, period_s: float) -> None:
        self.cycles = max(1, cycles)
        self.period_s = period_s
        self.sample_every = math.ceil(self.cycles / MAX_SAMPLES)
        least = math.ceil(self.cycles / MAX_BINS)
        power = 10 ** (len(str(least)) - 1)
        self.bin_cycles = next(m * power for m in (1, 2, 5, 10) if m * power >= least)
        self.bins = math.ceil(self.cycles / self.bin_cycles)
        self.bin_s = self.bin_cycles * period_s

    def sampled(self, cycle: int) -> bool:
        return cycle % self.sample_every == 0

    def bin(self, cycle: int) -> int:
        return min(self.bins - 1, max(0, cycle // self.bin_cycles))

    def bin_starts_s(self) -> NDArray[np.float64]:
        return np.arange(self.bins) * self.bin_s


class Samples:
    """A thinned time series: rows of ``columns`` numbers at times (s)."""

    def __init__(self, columns: int) -> None:
        self.columns = columns
        self.times: list[float] = []
        self.rows: list[Sequence[float]] = []

    def add(self, time: float, row: Sequence[float]) -> None:
        self.times.append(time)
        self.rows.append(row)

    def __len__(self) -> int:
        return len(self.times)

    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(times, values as rows x columns), in time order."""
        t = np.asarray(self.times, dtype=float)
        order = np.argsort(t, kind="stable")
        return t[order], np.asarray(self.rows, dtype=float).reshape(len(t), self.columns)[order]


# ---- what is collected from the messages


class PositionErrors:
    """Each estimate's position error against the recorded truth at the estimate's time.

    ``truth`` and ``estimate`` in log-time order, ``advance(now)`` after each message (log
    time, s): an estimate is matched once ``TRUTH_WAIT_S`` of log time has passed since its
    cycle, against the answer recorded for its time or, between two answers, the linear
    interpolation (as ``CycleInputs.truth_at`` does); one outside the answers kept is not
    matched (``unmatched``).
    """

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self._times: list[float] = []
        self._positions: dict[float, tuple[float, float, float]] = {}
        self._pending: deque[tuple[int, float, tuple[float, float, float]]] = deque()
        self.max_m = np.zeros(grid.bins)
        self.sum_sq = np.zeros(grid.bins)
        self.count = np.zeros(grid.bins)
        self.worst = (0.0, math.nan)  # (m, estimate time s)
        self.unmatched = 0

    def truth(self, time: float, position: tuple[float, float, float]) -> None:
        if time not in self._positions:
            bisect.insort(self._times, time)
        self._positions[time] = position

    def estimate(self, cycle: int, time: float, position: tuple[float, float, float]) -> None:
        self._pending.append((cycle, time, position))

    def advance(self, now_s: float) -> None:
        wait_cycles = TRUTH_WAIT_S / self.grid.period_s
        while self._pending and self._pending[0][0] + wait_cycles < now_s / self.grid.period_s:
            self._match(*self._pending.popleft())
        times = self._times
        if len(times) > 4096:
            cut = bisect.bisect_left(times, now_s - TRUTH_KEPT_S)
            for t in times[:cut]:
                del self._positions[t]
            del times[:cut]

    def finish(self) -> None:
        while self._pending:
            self._match(*self._pending.popleft())

    def _truth_at(self, time: float) -> tuple[float, float, float] | None:
        found = self._positions.get(time)
        if found is not None:
            return found
        times = self._times
        i = bisect.bisect_left(times, time)
        if i == 0 or i == len(times):
            return None
        t0, t1 = times[i - 1], times[i]
        w = (time - t0) / (t1 - t0)
        a, b = self._positions[t0], self._positions[t1]
        return (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))

    def _match(self, cycle: int, time: float, position: tuple[float, float, float]) -> None:
        truth = self._truth_at(time)
        if truth is None:
            self.unmatched += 1
            return
        error = math.dist(position, truth)
        b = self.grid.bin(cycle)
        self.max_m[b] = max(self.max_m[b], error)
        self.sum_sq[b] += error * error
        self.count[b] += 1
        if error > self.worst[0]:
            self.worst = (error, time)

    @property
    def compared(self) -> int:
        return int(self.count.sum())

    def rms_m(self) -> float | None:
        n = self.compared
        return math.sqrt(self.sum_sq.sum() / n) if n else None


class FrameCounts:
    """One view's frames per bin: cycles recorded, frames present, windows, lost frames."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self.cycles = np.zeros(grid.bins)
        self.present = np.zeros(grid.bins)
        self.windows = np.zeros(grid.bins)
        self.most_windows = np.zeros(grid.bins)
        self.lost = np.zeros(grid.bins)

    def add(self, cycle: int, data: bytes) -> None:
        _, frame = cdr.decode_feature_frame(data)
        b = self.grid.bin(cycle)
        self.cycles[b] += 1
        if frame is None:
            return
        n = len(frame.windows)
        self.present[b] += 1
        self.windows[b] += n
        self.most_windows[b] = max(self.most_windows[b], n)
        # the tracker follows the first window: its lost flag is the view's lost frame
        if n == 0 or int(frame.windows[0].flags) & _LOST:
            self.lost[b] += 1


class DurationHistogram:
    """Counts of durations (ns) in ``_HIST_EDGES_US`` bins, and their largest."""

    def __init__(self) -> None:
        self.counts = np.zeros(len(_HIST_EDGES_US) - 1, dtype=np.int64)
        self._edges_ns = (_HIST_EDGES_US * 1e3).tolist()
        self.max_ns = 0
        self.n = 0

    def add(self, ns: int) -> None:
        i = bisect.bisect_right(self._edges_ns, ns) - 1
        self.counts[min(len(self.counts) - 1, max(0, i))] += 1
        self.max_ns = max(self.max_ns, ns)
        self.n += 1


class Timing:
    """``/gazeloop/timing``: duration histograms, missed deadlines and skipped cycles per bin."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self.lateness = DurationHistogram()
        self.compute = DurationHistogram()
        self.cycle = DurationHistogram()
        self.missed = np.zeros(grid.bins)
        self.skipped = np.zeros(grid.bins)
        self._previous: int | None = None

    def add(self, data: bytes) -> None:
        index, lateness, compute, total, missed = cdr.decode_cycle_timing(data)
        self.lateness.add(lateness)
        self.compute.add(compute)
        self.cycle.add(total)
        if missed:
            self.missed[self.grid.bin(index)] += 1
        if self._previous is not None and index > self._previous + 1:
            self.skipped[self.grid.bin(self._previous + 1)] += index - self._previous - 1
        self._previous = index

    @property
    def recorded(self) -> int:
        return self.cycle.n


class Event(NamedTuple):
    time: float  # s, the run's clock
    level: int  # rcl_interfaces/Log: 10 debug .. 50 fatal
    name: str  # the logger
    text: str

    @property
    def level_name(self) -> str:
        return {10: "DEBUG", 20: "INFO", 30: "WARNING", 40: "ERROR", 50: "FATAL"}.get(
            self.level, str(self.level)
        )


class Events:
    """``/gazeloop/events``: warnings and errors per bin, and the first ``EVENTS_LISTED``."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self.warnings = np.zeros(grid.bins)
        self.errors = np.zeros(grid.bins)
        self.listed: list[Event] = []
        self.by_source: dict[tuple[str, str], list[float]] = {}  # (level, logger) -> count, first, last s
        self.total = 0

    def add(self, cycle: int, data: bytes) -> None:
        msg = typestore().deserialize_cdr(data, LOG)
        event = Event(msg.stamp.sec + msg.stamp.nanosec * 1e-9, msg.level, msg.name, msg.msg)
        b = self.grid.bin(cycle)
        (self.errors if msg.level >= 40 else self.warnings)[b] += 1
        self.total += 1
        if len(self.listed) < EVENTS_LISTED:
            self.listed.append(event)
        found = self.by_source.setdefault((event.level_name, event.name), [0, event.time, event.time])
        found[0] += 1
        found[2] = event.time


class Heads:
    """Sampled encoder angles and setpoints of every joint (``VIEW_pan``, ``VIEW_tilt``)."""

    def __init__(self, joints: Sequence[str]) -> None:
        self.joints = list(joints)
        self.states: dict[int, tuple[float, list[float]]] = {}
        self.setpoints: dict[int, list[float]] = {}

    def add(self, topic: str, cycle: int, time: float, data: bytes) -> None:
        msg = typestore().deserialize_cdr(data, JOINT_STATE)
        by_name = dict(zip(msg.name, msg.position.tolist(), strict=True))
        values = [by_name.get(j, math.nan) for j in self.joints]
        if topic == _JOINT_STATES:
            self.states[cycle] = (time, values)
        else:
            self.setpoints[cycle] = values

    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(times, encoder angles, setpoints) of the cycles with both, joints as columns, rad."""
        both = sorted(set(self.states) & set(self.setpoints))
        n = len(self.joints)
        t = np.array([self.states[c][0] for c in both])
        angles = np.array([self.states[c][1] for c in both]).reshape(len(both), n)
        setpoints = np.array([self.setpoints[c] for c in both]).reshape(len(both), n)
        return t, angles, setpoints


class Collected:
    """Everything the page shows of a recording's messages."""

    def __init__(self, grid: Grid, views: tuple[str, ...]) -> None:
        self.grid = grid
        self.views = views
        self.estimates = Samples(3)  # x, y, z (m) at the estimates' times
        self.truth = Samples(3)  # x, y, z (m) at the answers' times
        self.centroids = Samples(4)  # u1, v1, u2, v2 (px) at the estimates' times
        self.n_estimates = 0
        self.n_truth = 0
        self.errors = PositionErrors(grid)
        self.frames = {v: FrameCounts(grid) for v in views}
        self.timing = Timing(grid)
        self.events = Events(grid)
        self.heads = Heads([f"{v}_{axis}" for v in views for axis in ("pan", "tilt")])
        self.last_diagnostics: bytes | None = None
        self.last_truth_cycle = -1


class Progress:
    """``\\r[gazeloop] report  45 %`` on a terminal stream, by log time over the last cycle."""

    def __init__(self, stream: TextIO | None, last_cycle: int) -> None:
        self.stream = stream
        self.last_cycle = max(1, last_cycle)
        self._shown = -1

    def show(self, cycle: int) -> None:
        if self.stream is None:
            return
        pct = min(100, 100 * cycle // self.last_cycle)
        if pct != self._shown:
            self._shown = pct
            self.stream.write(f"\r[gazeloop] report {pct:3d} %")
            self.stream.flush()

    def done(self) -> None:
        if self.stream is not None:
            self.show(self.last_cycle)
            self.stream.write("\n")
            self.stream.flush()


def collect(recording: Recording, progress: Progress) -> Collected:
    """Read the recording's messages once, in log-time order, into bins and samples."""
    grid = Grid(recording.last_cycle() + 1, recording.period_ns * 1e-9)
    c = Collected(grid, recording.views)
    frame_topics = {view_topic(v, "frame"): v for v in recording.views}
    topics = [
        *frame_topics,
        _JOINT_STATES,
        _JOINT_SETPOINTS,
        _ESTIMATE,
        _TRUTH,
        _TIMING,
        _EVENTS,
        _DIAGNOSTICS,
    ]
    period_ns = recording.period_ns
    for n, (topic, log_time, data) in enumerate(recording.messages(topics)):
        cycle = round(log_time / period_ns)
        view = frame_topics.get(topic)
        if view is not None:
            c.frames[view].add(cycle, data)
        elif topic == _TIMING:
            c.timing.add(data)
        elif topic == _ESTIMATE:
            _take_estimate(c, cycle, data)
        elif topic == _TRUTH:
            _take_truth(c, cycle, data)
        elif topic in (_JOINT_STATES, _JOINT_SETPOINTS):
            if grid.sampled(cycle):
                c.heads.add(topic, cycle, log_time * 1e-9, data)
        elif topic == _EVENTS:
            c.events.add(cycle, data)
        else:
            c.last_diagnostics = data
        c.errors.advance(log_time * 1e-9)
        if n % PROGRESS_EVERY == 0:
            progress.show(cycle)
    c.errors.finish()
    progress.done()
    return c


def _take_estimate(c: Collected, cycle: int, data: bytes) -> None:
    _, values = cdr.decode_target_estimate(data)
    time, position = values[0], (values[1], values[2], values[3])
    c.n_estimates += 1
    c.errors.estimate(cycle, time, position)
    if c.grid.sampled(cycle):
        c.estimates.add(time, position)
        # the centroids only in the generic message: decoded for the sampled cycles alone
        c.centroids.add(time, typestore().deserialize_cdr(data, ESTIMATE).centroids_px.tolist())


def _take_truth(c: Collected, cycle: int, data: bytes) -> None:
    time, truth = cdr.decode_target_truth(data)
    c.n_truth += 1
    c.errors.truth(time, truth.position)
    # one answer per sampled cycle: several answers of a cycle are for nearby times
    if c.grid.sampled(cycle) and cycle != c.last_truth_cycle:
        c.last_truth_cycle = cycle
        c.truth.add(time, truth.position)


# ---- plots


def _png(fig: Figure) -> str:
    """The figure as a base64 PNG."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=_DPI)
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _figure(width_in: float, height_in: float) -> Figure:
    return Figure(figsize=(width_in, height_in), layout="constrained")


def _style(ax: Axes, title: str, xlabel: str = "", ylabel: str = "") -> None:
    ax.set_title(title, fontsize=10, loc="left")
    ax.set_xlabel(xlabel, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.tick_params(labelsize=8)
    ax.grid(True, alpha=0.3)


def _nothing(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=10, color="0.4")


def _per(total: NDArray[np.float64], count: NDArray[np.float64]) -> NDArray[np.float64]:
    """``total / count`` per bin, NaN (a gap in the line) where ``count`` is 0."""
    return np.divide(total, count, out=np.full(len(total), np.nan), where=count > 0)


def trajectory_figure(c: Collected) -> Figure:
    """x, y, z over time on the left, the top (x, z) and front (x, y) views on the right."""
    fig = _figure(12, 6.5)
    grid = fig.add_gridspec(3, 2, width_ratios=(2.2, 1))
    t, est = c.estimates.arrays()
    tt, truth = c.truth.arrays()
    for i, axis in enumerate("xyz"):
        ax = fig.add_subplot(grid[i, 0])
        if len(tt):
            ax.plot(tt, truth[:, i], color="0.55", lw=1.2, ls="--", label="truth")
        ax.plot(t, est[:, i], ".", ms=1.5, color="C0", label="estimate")
        _style(ax, f"{axis} (m)", "time (s)" if i == 2 else "")
        if i == 0:
            ax.legend(fontsize=8, loc="upper right", markerscale=6)
    right = grid[:, 1].subgridspec(2, 1)
    for k, (a, b, name) in enumerate(((0, 2, "top view: z against x"), (0, 1, "front view: y against x"))):
        ax = fig.add_subplot(right[k])
        if len(tt):
            ax.plot(truth[:, a], truth[:, b], color="0.55", lw=1.0, ls="--")
        ax.plot(est[:, a], est[:, b], ".", ms=1.5, color="C0")
        ax.set_aspect("equal", adjustable="datalim")
        ax.xaxis.set_major_locator(MaxNLocator(5))
        _style(ax, name, "x (m)", "zy"[k] + " (m)")
    return fig


def errors_figure(c: Collected, principal_points: list[tuple[float, float]] | None) -> Figure:
    """Position error per bin (RMS and largest), and each view's measured offset from the
    principal point at the sampled estimates."""
    fig = _figure(12, 3.6)
    left, right = fig.subplots(1, 2)
    e = c.errors
    if e.compared:
        mid = c.grid.bin_starts_s() + c.grid.bin_s / 2
        has = e.count > 0
        rms = np.sqrt(_per(e.sum_sq, e.count)) * 1e3
        left.fill_between(
            mid, 0, e.max_m * 1e3, where=has, color="C0", alpha=0.2, step="mid", lw=0, label="largest"
        )
        # markers too: a bin between two without estimates is no line at all
        left.step(mid, rms, where="mid", color="C0", lw=1.2, marker=".", ms=3, label="RMS")
        left.legend(fontsize=8, loc="upper right")
        left.set_ylim(bottom=0)
    else:
        _nothing(left, "no truth recorded" if not c.n_truth else "no estimate within the recorded truth")
    _style(left, f"position error, per {c.grid.bin_s * 1e3:.4g} ms", "time (s)", "mm")
    if principal_points is None or not len(c.centroids):
        _nothing(right, "no measured centroid (no estimate, or no rig in the recording)")
    else:
        t, uv = c.centroids.arrays()
        for k, (view, (cx, cy)) in enumerate(zip(c.views, principal_points, strict=True)):
            offset = np.hypot(uv[:, 2 * k] - cx, uv[:, 2 * k + 1] - cy)
            right.plot(t, offset, ".", ms=1.5, color=f"C{k}", label=view)
        right.legend(fontsize=8, loc="upper right", markerscale=6)
        right.set_ylim(bottom=0)
    _style(right, "measured image offset of the target from the principal point", "time (s)", "px")
    return fig


def heads_figure(c: Collected) -> Figure:
    """Per view: pan and tilt against their setpoints, and setpoint minus encoder."""
    t, angles, setpoints = c.heads.arrays()
    n = len(c.views)
    fig = _figure(12, 3.4 * n)
    grid = fig.add_gridspec(2 * n, 2, height_ratios=[2, 1] * n)
    for k, view in enumerate(c.views):
        for a, axis in enumerate(("pan", "tilt")):
            j = 2 * k + a
            top = fig.add_subplot(grid[2 * k, a])
            top.plot(t, np.degrees(setpoints[:, j]), color="C1", lw=1.0, ls="--", label="setpoint")
            top.plot(t, np.degrees(angles[:, j]), color="C0", lw=1.0, label="encoder")
            _style(top, f"{view} {axis} (deg)")
            top.legend(fontsize=8, loc="best")
            bottom = fig.add_subplot(grid[2 * k + 1, a], sharex=top)
            bottom.plot(t, np.degrees(setpoints[:, j] - angles[:, j]), color="C3", lw=0.8)
            _style(bottom, f"{view} {axis}: setpoint - encoder (deg)", "time (s)")
    return fig


def frames_figure(c: Collected) -> Figure:
    """Per view: windows per frame (mean and most per bin), and lost frames and cycles without a
    frame as a share of the bin's recorded cycles."""
    n = len(c.views)
    fig = _figure(12, 2.3 * n)
    axes = fig.subplots(n, 2, squeeze=False)
    starts = c.grid.bin_starts_s()
    mid = starts + c.grid.bin_s / 2
    for k, view in enumerate(c.views):
        f = c.frames[view]
        left, right = axes[k]
        most = np.where(f.present > 0, f.most_windows, np.nan)
        left.step(mid, _per(f.windows, f.present), where="mid", color="C0", lw=1.2, label="mean")
        left.step(mid, most, where="mid", color="C0", lw=0.8, ls=":", label="most")
        left.set_ylim(bottom=0, top=max(1.0, float(f.most_windows.max())) + 0.5)
        left.legend(fontsize=8, loc="upper right")
        _style(left, f"{view}: windows per frame, per {c.grid.bin_s * 1e3:.4g} ms", "time (s)")
        recorded = np.maximum(f.cycles, 1)
        absent = 100 * (f.cycles - f.present) / recorded
        right.step(mid, 100 * f.lost / recorded, where="mid", color="C3", lw=1.2, label="lost frames")
        right.step(mid, absent, where="mid", color="C7", lw=1.0, label="cycles without a frame")
        right.set_ylim(-2, 102)
        right.legend(fontsize=8, loc="upper right")
        _style(
            right,
            f"{view}: {_count(f.lost.sum(), 'lost frame')},"
            f" {_count((f.cycles - f.present).sum(), 'cycle')} without a frame",
            "time (s)",
            "% of cycles",
        )
    return fig


def timing_figure(c: Collected, period_us: float) -> Figure:
    """Lateness, compute and cycle-time histograms on a log axis, the period marked."""
    fig = _figure(12, 3.2)
    axes = fig.subplots(1, 3)
    timing = c.timing
    for ax, (name, h) in zip(
        axes,
        (
            ("lateness", timing.lateness),
            ("compute", timing.compute),
            ("cycle (read to record)", timing.cycle),
        ),
        strict=True,
    ):
        ax.set_xscale("log")
        if h.max_ns == 0:  # the virtual clock: nothing to draw but the fact
            ax.set_xlim(1, period_us * 10)
            ax.set_yticks([])
            _nothing(ax, f"all {h.n} cycles: 0 us")
        else:
            edges = _HIST_EDGES_US.copy()
            edges[0] = edges[1] / 2  # the bin of everything under 0.1 us, zeros included, on the log axis
            ax.stairs(h.counts, edges, fill=True, color="C0", alpha=0.7)
            ax.set_yscale("log")  # the rare long cycles are what matters: a linear axis hides them
            ax.set_ylim(bottom=0.7)
            used = np.nonzero(h.counts)[0]
            ax.set_xlim(edges[used[0]] / 2, max(edges[used[-1] + 1], period_us) * 2)
        ax.axvline(period_us, color="C3", lw=1, ls="--", label=f"period {period_us:g} us")
        ax.legend(fontsize=8, loc="upper right")
        _style(ax, f"{name}: max {h.max_ns / 1e3:.4g} us", "us (log)", "cycles")
    return fig


def deadlines_figure(c: Collected) -> Figure:
    """Missed deadlines, skipped cycles, warnings and errors per bin, on one timeline."""
    fig = _figure(12, 2.6)
    ax = fig.subplots()
    rows = (
        ("missed deadlines", c.timing.missed, "C3"),
        ("skipped cycles", c.timing.skipped, "C1"),
        ("warning events", c.events.warnings, "C8"),
        ("error events", c.events.errors, "C4"),
    )
    starts = c.grid.bin_starts_s()
    for y, (_, counts, color) in enumerate(rows):
        hit = counts > 0
        if not hit.any():
            continue
        spans = [(s, c.grid.bin_s) for s in starts[hit]]
        # the darker, the more in the bin: a bar in every bin still tells a few from many
        shades = [to_rgba(color, 0.25 + 0.75 * n / counts.max()) for n in counts[hit]]
        ax.broken_barh(spans, (y - 0.35, 0.7), facecolors=shades)
    ax.set_yticks(range(len(rows)), [f"{name} ({int(counts.sum())})" for name, counts, _ in rows], fontsize=9)
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.set_xlim(0, c.grid.cycles * c.grid.period_s)
    if not any(counts.any() for _, counts, _ in rows):
        _nothing(ax, "no missed deadline, no skipped cycle, no event")
    _style(ax, f"per {c.grid.bin_s * 1e3:.4g} ms: a bar where the bin holds any, darker for more", "time (s)")
    return fig


# ---- the page


def _fmt(value: Any, unit: str = "") -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.4g}{unit}"
    return f"{value}{unit}"


def _count(n: float, thing: str) -> str:
    return f"{int(n)} {thing}{'' if int(n) == 1 else 's'}"


def _mm(metres: float | None) -> str:
    return "n/a" if metres is None else f"{metres * 1e3:.3g} mm"


def _table(rows: Sequence[tuple[str, Any]]) -> str:
    body = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(_fmt(v))}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _img(png: str, alt: str) -> str:
    return f'<img src="data:image/png;base64,{png}" alt="{html.escape(alt)}">'


def _section(anchor: str, intro: str, body: str) -> str:
    """A section of ``_SECTIONS``; ``intro`` and ``body`` are HTML."""
    title = html.escape(dict(_SECTIONS)[anchor])
    return f'<section id="{anchor}"><h2>{title}</h2><p class="intro">{intro}</p>{body}</section>'


@dataclass(frozen=True)
class RunInfo:
    """What the page says of the run besides the messages: metadata, summary, rig."""

    path: Path
    summary: dict[str, Any] | None
    run: dict[str, str]
    versions: dict[str, str]
    rig_text: str | None
    principal_points: list[tuple[float, float]] | None
    principal_points_note: str
    cycles_recorded: int


def run_info(recording: Recording) -> RunInfo:
    attachments = recording.attachments()
    rig = attachments.get(RIG_ATTACHMENT)
    points, note = _principal_points(recording)
    first_frames = view_topic(recording.views[0], "frame")
    return RunInfo(
        path=recording.path,
        summary=recording.recorded_summary(),
        run=recording.metadata.get("run", {}),
        versions=recording.metadata.get("versions", {}),
        rig_text=None if rig is None else rig.decode("utf-8", errors="replace"),
        principal_points=points,
        principal_points_note=note,
        cycles_recorded=recording.message_counts().get(first_frames, 0),
    )


def _principal_points(recording: Recording) -> tuple[list[tuple[float, float]] | None, str]:
    """Each view's principal point as the tracker used it (its calibration files included), or
    None and why not."""
    try:
        with tempfile.TemporaryDirectory(prefix="gazeloop-report-") as folder:
            geometry = tracking_geometry(recorded_rig(recording, Path(folder)))
    except ConfigurationError as err:
        return None, str(err)
    return [(g.intrinsics.cx, g.intrinsics.cy) for g in geometry], ", ".join(
        f"{v} ({g.intrinsics.cx:g}, {g.intrinsics.cy:g}) px"
        for v, g in zip(recording.views, geometry, strict=True)
    )


def _header(info: RunInfo, c: Collected) -> str:
    s = info.summary
    if s is None:
        verdict = '<span class="bad">no summary recorded (the run never finished its file)</span>'
    elif s.get("ok"):
        verdict = '<span class="good">ok</span>'
    else:
        verdict = f'<span class="bad">failed: {html.escape(str(s.get("error")))}</span>'
    cards = [
        ("cycles", _fmt(s.get("cycles")) if s else f"{info.cycles_recorded} recorded"),
        ("rate", f"{info.run.get('rate_hz', '?')} Hz, {info.run.get('clock', '?')} clock"),
        ("seed", info.run.get("seed", "?")),
        ("estimates", str(c.n_estimates)),
        ("position error", _mm(s.get("position_rms_error_m") if s else None) + " RMS"),
        ("gaze error", _fmt(s.get("gaze_rms_error_px") if s else None, " px RMS")),
        ("missed deadlines", _fmt(s.get("missed_deadlines")) if s else str(int(c.timing.missed.sum()))),
    ]
    strip = "".join(
        f'<div class="card"><div class="k">{html.escape(k)}</div><div class="v">{html.escape(v)}</div></div>'
        for k, v in cards
    )
    nav = " · ".join(f'<a href="#{a}">{t}</a>' for a, t in _SECTIONS)
    return (
        f'<header><h1>gazeloop run report</h1><p class="file">{html.escape(str(info.path))}'
        f" · started {html.escape(info.run.get('started_utc', '?'))} · {verdict}</p>"
        f'<div class="cards">{strip}</div><nav>{nav}</nav></header>'
    )


_SECTIONS = (
    ("trajectory", "Trajectory"),
    ("errors", "Errors"),
    ("heads", "Heads"),
    ("frames", "Frames"),
    ("timing", "Timing"),
    ("deadlines", "Deadlines and events"),
    ("counters", "Counters"),
    ("run", "Run"),
)


def _trajectory_section(c: Collected) -> str:
    if not c.n_estimates:
        return _section("trajectory", "The run made no 3D estimate.", "")
    truth = (
        f"the simulator's truth dashed ({c.n_truth} answers recorded)"
        if c.n_truth
        else "no truth recorded (a rig without a simulator)"
    )
    intro = (
        f"The estimated target centre in the rig frame, {c.n_estimates} estimates"
        f" (one every {c.grid.sample_every} cycles drawn) at their exposure times; {truth}."
    )
    return _section("trajectory", intro, _img(_png(trajectory_figure(c)), "trajectory"))


def _errors_section(c: Collected, info: RunInfo) -> str:
    s = info.summary or {}
    e = c.errors
    if not c.n_estimates:
        return _section("errors", "No estimate, no error to show.", "")
    if c.n_truth:
        position = (
            f"Position error of {e.compared} estimates against the truth at each estimate's time:"
            f" RMS {_mm(e.rms_m())}, largest {_mm(e.worst[0])} at {_fmt(e.worst[1], ' s')}"
            f" (the run's summary: RMS {_mm(s.get('position_rms_error_m'))})"
            + (f"; {e.unmatched} estimates outside the recorded truth" if e.unmatched else "")
            + "."
        )
    else:
        position = "No truth recorded: no position error (a rig without a simulator)."
    offsets = (
        " Right: each view's measured target centroid, its distance from the principal point the"
        f" tracker used ({info.principal_points_note}), at the drawn estimates."
        if info.principal_points is not None
        else f" Right: no measured offsets ({info.principal_points_note})."
    )
    gaze = (
        " The gaze error against the true target centre needs the camera poses each estimate used,"
        " which are not recorded: the run's summary gives"
        f" {_fmt(s.get('gaze_rms_error_px'), ' px')} RMS."
    )
    intro = html.escape(position + offsets + gaze)
    return _section("errors", intro, _img(_png(errors_figure(c, info.principal_points)), "errors"))


def _heads_section(c: Collected) -> str:
    intro = (
        "Each axis' encoder angle and the setpoint the loop sent in the same cycle"
        f" (one cycle in {c.grid.sample_every} drawn); below, setpoint minus encoder."
    )
    return _section("heads", intro, _img(_png(heads_figure(c)), "head angles"))


def _frames_section(c: Collected) -> str:
    intro = (
        "Windows per frame each view's board sent; a lost frame is one whose first window (the one"
        " tracked) is flagged lost; a cycle without a frame is one in which the board had no new frame."
    )
    return _section("frames", intro, _img(_png(frames_figure(c)), "frames"))


def _timing_section(c: Collected, info: RunInfo, period_us: float) -> str:
    s = info.summary or {}
    quoted = " ".join(
        f"{name}: p50 {v['p50']} us, p99 {v['p99']} us, max {v['max']} us."
        for name, key in (("lateness", "lateness_us"), ("compute", "compute_us"), ("cycle", "cycle_us"))
        if isinstance(v := s.get(key), dict)
    )
    intro = (
        f"{c.timing.recorded} recorded cycles: lateness is the wake-up after the cycle's nominal start,"
        " compute the tracking work, cycle the time from reading the devices to recording the cycle."
        f" The run's summary: {quoted or 'n/a'}"
    )
    return _section(
        "timing",
        html.escape(intro),
        _img(_png(timing_figure(c, period_us)), "timing"),
    )


def _deadlines_section(c: Collected) -> str:
    events = c.events
    intro = (
        "A deadline is missed when a cycle's work ends after the next cycle's start; skipped cycles"
        " are those the scheduler dropped to catch up; events are the warnings and errors gazeloop"
        f" logged during the run ({events.total})."
    )
    body = _img(_png(deadlines_figure(c)), "deadlines") + _events_tables(events)
    return _section("deadlines", intro, body)


def _events_tables(events: Events) -> str:
    """Events per level and logger, and the first ones listed (folded)."""
    if not events.total:
        return "<p>No event recorded.</p>"
    sources = "".join(
        f"<tr><td>{level}</td><td>{html.escape(name)}</td><td>{n}</td>"
        f"<td>{first:.3f}</td><td>{last:.3f}</td></tr>"
        for (level, name), (n, first, last) in sorted(events.by_source.items(), key=lambda kv: -kv[1][0])
    )
    listed = "".join(
        f"<tr><td>{e.time:.3f}</td><td>{e.level_name}</td><td>{html.escape(e.name)}</td>"
        f"<td>{html.escape(e.text)}</td></tr>"
        for e in events.listed
    )
    return (
        '<table class="events"><tr><th>level</th><th>logger</th><th>events</th><th>first (s)</th>'
        f"<th>last (s)</th></tr>{sources}</table>"
        f"<details><summary>the first {len(events.listed)} of {events.total} events</summary>"
        '<table class="events"><tr><th>time (s)</th><th>level</th><th>logger</th><th>message</th></tr>'
        f"{listed}</table></details>"
    )


def _counters_section(c: Collected, info: RunInfo) -> str:
    counters, source = final_counters(c, info)
    if not counters:
        return _section("counters", "No counters recorded.", "")
    tables = "".join(
        f'<div class="counter"><h3>{html.escape(group)}</h3>{_counts_table(values)}</div>'
        for group, values in _counter_groups(counters).items()
    )
    intro = html.escape(source + " Counts other than 0 in bold.")
    return _section("counters", intro, f'<div class="grid">{tables}</div>')


def _counter_groups(counters: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Each device's counters, those named ``VIEW.name`` in a group of their own (``tracking left``)."""
    groups: dict[str, dict[str, Any]] = {}
    for device, values in counters.items():
        for key, value in values.items():
            prefix, dot, name = key.rpartition(".")
            group = f"{device} {prefix}" if dot else device
            groups.setdefault(group, {})[name] = value
    return groups


def _counts_table(values: Mapping[str, Any]) -> str:
    rows = []
    for key, value in values.items():
        css = "" if str(value) == "0" else ' class="nz"'
        rows.append(f"<tr><th>{html.escape(key)}</th><td{css}>{html.escape(str(value))}</td></tr>")
    return f'<table class="counts">{"".join(rows)}</table>'


def final_counters(c: Collected, info: RunInfo) -> tuple[dict[str, Mapping[str, Any]], str]:
    """(device -> counters, where they come from): the summary's, else the last /diagnostics."""
    if info.summary is not None and isinstance(info.summary.get("counters"), dict):
        return info.summary["counters"], "The run's final counters, from its summary."
    if c.last_diagnostics is None:
        return {}, ""
    msg = typestore().deserialize_cdr(c.last_diagnostics, DIAGNOSTICS)
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    counters = {s.hardware_id: {kv.key: kv.value for kv in s.values} for s in msg.status}
    return counters, f"The last /diagnostics message, at {stamp:.3f} s (the run recorded no summary)."


def _run_section(info: RunInfo, c: Collected) -> str:
    s = info.summary or {}
    cycles = s.get("cycles")
    drops = None if cycles is None else cycles - info.cycles_recorded
    rows = [
        ("views", ", ".join(c.views)),
        ("cycles", cycles),
        ("cycles recorded", info.cycles_recorded),
        ("cycles not recorded (the writer fell behind)", drops),
        ("rate", f"{info.run.get('rate_hz', '?')} Hz"),
        ("clock", info.run.get("clock")),
        ("seed", info.run.get("seed")),
        ("duration asked", f"{info.run.get('duration_s', '?')} s"),
        ("scenario", s.get("scenario")),
        ("result", ("ok" if s.get("ok") else "failed") if s else None),
        ("error", s.get("error")),
        ("interrupted", s.get("interrupted")),
        ("missed deadlines", s.get("missed_deadlines")),
        ("skipped cycles", s.get("skipped_cycles")),
        ("realtime factor", s.get("realtime_factor")),
        ("position RMS error", _fmt(s.get("position_rms_error_m"), " m")),
        ("position largest error", _fmt(s.get("position_max_error_m"), " m")),
        ("gaze RMS error", _fmt(s.get("gaze_rms_error_px"), " px")),
        ("estimates compared", s.get("estimates_compared")),
        ("NEES (3 expected)", s.get("position_nees")),
        ("digest", s.get("digest")),
    ]
    versions = _table(sorted(info.versions.items()))
    rig = (
        f"<details><summary>the rig as run ({RIG_ATTACHMENT})</summary>"
        f"<pre>{html.escape(info.rig_text)}</pre></details>"
        if info.rig_text
        else "<p>The recording carries no rig file.</p>"
    )
    body = (
        f'<div class="two"><div><h3>summary</h3>{_table(rows)}</div>'
        f"<div><h3>versions</h3>{versions}</div></div>{rig}"
    )
    intro = "The run's summary as it printed it, the recording's own figures, and the versions it ran with."
    return _section("run", intro, body)


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 0; background: #f4f5f7;
       color: #1d1f23; font-size: 15px; line-height: 1.45; }
main { max-width: 1240px; margin: 0 auto; padding: 20px 24px 40px; }
header h1 { margin: 0 0 4px; font-size: 26px; }
.file { margin: 0 0 12px; color: #555; word-break: break-all; }
.good { color: #17803d; font-weight: 600; } .bad { color: #b42318; font-weight: 600; }
.cards { display: flex; flex-wrap: wrap; gap: 10px; margin-bottom: 10px; }
.card { background: #fff; border: 1px solid #d9dce1; border-radius: 6px; padding: 6px 12px; }
.card .k { font-size: 12px; color: #666; } .card .v { font-size: 17px; font-weight: 600; }
nav a { color: #1f5fbf; text-decoration: none; }
section { background: #fff; border: 1px solid #d9dce1; border-radius: 6px; padding: 12px 20px 16px;
          margin: 16px 0; }
h2 { margin: 4px 0 6px; font-size: 20px; } h3 { margin: 8px 0 4px; font-size: 15px; }
.intro { margin: 0 0 8px; color: #333; }
img { width: 100%; height: auto; display: block; }
table { border-collapse: collapse; font-size: 13px; }
th, td { text-align: left; padding: 2px 10px 2px 0; border-bottom: 1px solid #eceef1; vertical-align: top; }
td { font-variant-numeric: tabular-nums; word-break: break-all; }
table.events { margin-top: 10px; width: 100%; }
.grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(280px, 1fr)); gap: 4px 24px; }
.two { display: grid; grid-template-columns: 3fr 2fr; gap: 24px; }
td.nz { font-weight: 700; }
td { color: #555; }
table.counts th { font-weight: 500; }
pre { background: #f6f7f9; padding: 8px; font-size: 12px; overflow-x: auto; }
"""


def render_page(info: RunInfo, c: Collected) -> tuple[str, list[str]]:
    """The page, and the anchors of the sections that hold a plot."""
    period_us = c.grid.period_s * 1e6
    sections = [
        _trajectory_section(c),
        _errors_section(c, info),
        _heads_section(c),
        _frames_section(c),
        _timing_section(c, info, period_us),
        _deadlines_section(c),
        _counters_section(c, info),
        _run_section(info, c),
    ]
    plotted = [a for (a, _), text in zip(_SECTIONS, sections, strict=True) if "<img " in text]
    page = (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f"<title>gazeloop run report: {html.escape(info.path.name)}</title><style>{_CSS}</style></head>"
        f"<body><main>{_header(info, c)}{''.join(sections)}</main></body></html>"
    )
    return page, plotted


# ---- the command's function


def write_run_report(recording: Path, output: Path, progress: TextIO | None = None) -> dict[str, Any]:
    """Write the report of ``recording`` (a finished MCAP file of ``gazeloop run --record``) to
    ``output`` (one HTML file, overwritten) and return what went in: cycles, estimates, truth
    answers, the position error figures, the sections with a plot, the page's size.

    ``progress`` (a terminal stream, or None) gets a ``\\r[gazeloop] report  N %`` line while the
    file is read, and a newline after.  ``ConfigurationError`` (one line) for a file that is not
    a recording or is unfinished, and for an output path that cannot be written (checked before
    the recording is read, and on writing).
    """
    _check_writable(output)
    with Recording(recording) as rec:
        info = run_info(rec)
        collected = collect(rec, Progress(progress, rec.last_cycle()))
    page, plotted = render_page(info, collected)
    try:
        output.write_text(page, encoding="utf-8")
    except OSError as err:
        raise ConfigurationError(f"{output}: cannot write the report: {err.strerror}") from None
    s = info.summary or {}
    return {
        "output": str(output),
        "cycles": s.get("cycles", info.cycles_recorded),
        "cycles_recorded": info.cycles_recorded,
        "digest": s.get("digest"),
        "estimates": collected.n_estimates,
        "truth_answers": collected.n_truth,
        "estimates_compared": collected.errors.compared,
        "position_rms_error_m": collected.errors.rms_m(),
        "position_max_error_m": collected.errors.worst[0] if collected.errors.compared else None,
        "events": collected.events.total,
        "missed_deadlines": int(collected.timing.missed.sum()),
        "plots": plotted,
        "bytes": len(page.encode("utf-8")),
    }


def _check_writable(output: Path) -> None:
    try:
        output_file(str(output))
    except argparse.ArgumentTypeError as err:
        raise ConfigurationError(f"cannot write the report: {err}") from None
