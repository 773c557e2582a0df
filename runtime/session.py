"""One run of a rig: open the devices, walk their lifecycle, run the loop, summarise.

``run_rig`` is what ``gazeloop run`` calls.  Devices are opened from their
addresses through ``drivers.registry``, configured and activated in rig
order, and deactivated and closed in reverse order however the run ends
(normally, Ctrl-C, or an exception): a run never leaves a device active.
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from drivers.errors import GazeloopError
from drivers.interfaces import Device, GroundTruthSource, PanTiltHead, VisionBoard
from drivers.registry import open_board, open_head
from runtime import stop
from runtime.clock import Clock, RealTimeClock, VirtualClock
from runtime.config import RigConfig
from runtime.exit_status import one_line
from runtime.pipeline import TrackingTask
from runtime.realtime import realtime_process
from runtime.record import DigestRecorder, TruthMetrics
from runtime.scheduler import Cycle, OverrunPolicy, Recorder, Scheduler, Task
from runtime.timing_stats import DurationHistogram
from runtime.uncertainty_metrics import UncertaintyMetrics
from runtime.verdict import verdict

if TYPE_CHECKING:
    from runtime.recording.tap import RecordingTap

log = logging.getLogger("gazeloop.session")


@dataclass(frozen=True)
class RunOptions:
    duration_s: float = 10.0
    seed: int = 0
    progress: TextIO | None = None  # where to draw a progress line, or None
    record: Path | None = None  # record the run to this MCAP file (else the rig's [record] path, if any)
    live: str | None = None  # serve a live view on HOST:PORT (else the rig's [live] address, if any)
    publish: str | None = None  # publish on ROS 2 over this middleware (else the rig's [publish], if any)


@dataclass
class RunResult:
    """The outcome of a run; ``summary`` is what ``--json`` prints."""

    ok: bool
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Loop:
    """One run's scheduler and the task and recorders whose figures the summary reports."""

    scheduler: Scheduler
    tracking: TrackingTask
    digest: DigestRecorder
    metrics: TruthMetrics | None
    uncertainty: UncertaintyMetrics | None


def _build_loop(
    rig: RigConfig,
    clock: Clock,
    boards: dict[str, VisionBoard],
    heads: dict[str, PanTiltHead],
    progress: ProgressLine | None,
    extra: Sequence[Recorder] = (),
    recording: RecordingTap | None = None,
) -> _Loop:
    tracking = TrackingTask(rig, rig.loop.period_ns * 1e-9)
    digest = DigestRecorder(tuple(v.name for v in rig.view), () if recording is None else (recording.cycle,))
    truth: GroundTruthSource | None = next(
        (b for b in boards.values() if isinstance(b, GroundTruthSource)), None
    )
    if recording is not None:
        if truth is not None:
            truth = recording.watch_truth(truth)  # every answer recorded: a replay gives the same figures
        recording.counters = lambda: _counters(tracking, boards, heads)
        recording.clock = clock
    metrics = TruthMetrics(truth, tracking) if truth is not None else None
    uncertainty = UncertaintyMetrics(truth) if truth is not None else None
    recorders = [r for r in (digest, metrics, uncertainty, progress) if r is not None] + list(extra)
    tasks = [Task("tracking", tracking.step)]
    observers = () if recording is None else (recording,)
    scheduler = Scheduler(
        clock, rig.loop.period_ns, boards, heads, tasks, recorders, OverrunPolicy(rig.loop.overrun), observers
    )
    return _Loop(scheduler, tracking, digest, metrics, uncertainty)


def run_rig(
    rig: RigConfig,
    options: RunOptions,
    recorders: Sequence[Recorder] = (),
    clock: Clock | None = None,
    shared: dict[str, Any] | None = None,
) -> RunResult:
    """Run ``rig`` for ``options.duration_s``; ``recorders`` see every finished cycle too.

    ``clock`` replaces the one the rig names and ``shared`` seeds the state the devices share
    (``DeviceContext.shared``): a replay's clock and reader (``runtime.replay``).  With
    ``options.record`` or the rig's ``[record] path`` the run is recorded (``runtime.recording``);
    the summary's ``recording`` says how that went.

    ``rig`` was checked when it was built (``RigConfig``: addresses, clock,
    CAN buses).  Raises ``GazeloopError`` when the run cannot start (a device
    missing or not answering).  An error during the run (a device fault, a broken link)
    ends it: the devices are deactivated and the result says what happened,
    with the figures of the cycles that ran.
    """
    n_cycles = max(1, round(options.duration_s * rig.loop.rate_hz))
    clock = _make_clock(rig) if clock is None else clock
    progress = None
    if options.progress is not None:
        progress = ProgressLine(options.progress, rig.loop.rate_hz, n_cycles)
    # A stop signal (runtime.stop) cuts the start short, ends the loop after the cycle it
    # arrives in, and never cuts the shutdown short; the summary says it was stopped.
    with stop.deferred():
        recording = _start_recording(rig, options)
        summary: dict[str, Any] = {"ok": False, "error": "the run did not start"}
        try:
            with active_devices(rig, options.seed, shared) as (boards, heads):
                loop = _build_loop(rig, clock, boards, heads, progress, recorders, recording)
                error = None
                with _realtime_if(clock, rig) as applied:
                    try:
                        loop.scheduler.run(n_cycles, should_stop=stop.is_requested)
                    except GazeloopError as err:
                        error = str(err)
                if options.progress is not None:
                    options.progress.write("\n")
            summary = _summary(rig, options, loop, boards, heads, applied)
            interrupted = stop.requested()
            summary["interrupted"] = None if interrupted is None else interrupted.name
            if error is not None:
                summary["ok"], summary["error"] = False, error
            elif interrupted is not None:
                summary["ok"] = False
                summary["error"] = f"stopped by {interrupted.name} after {summary['cycles']} cycles"
        except BaseException as err:
            summary["error"] = one_line(str(err)) or type(err).__name__
            raise
        finally:
            if recording is not None:
                outcome = recording.close(summary)
                live_port, live_messages = outcome.pop("live_port"), outcome.pop("live_messages")
                lagging, full = outcome.pop("live_lagging_clients"), outcome.pop("live_full_outboxes")
                if recording.path is not None:
                    summary["recording"] = outcome
                if recording.live is not None:
                    summary["live"] = {
                        "address": recording.live,
                        "port": live_port,
                        "messages": live_messages,
                        "lagging_clients": lagging,
                        "full_outboxes": full,
                        "error": outcome["error"],
                    }
                if recording.publish is not None:
                    summary["publish"] = {**(outcome["publish"] or {}), "error": outcome["error"]}
    return RunResult(bool(summary["ok"]), summary)


def _start_recording(rig: RigConfig, options: RunOptions) -> RecordingTap | None:
    """The run's recording (``--record``, else the rig's ``[record] path``), its files and
    metadata queued; None when the run is not recorded."""
    path = options.record or (Path(rig.record.path) if rig.record.path else None)
    live = options.live or rig.live.address or None
    publish = _publish_options(rig, options)
    if path is None and live is None and publish is None:
        return None
    # Imported here: a run that is not recorded never loads the recording's libraries.
    from runtime.recording import metadata
    from runtime.recording.tap import RecordingTap

    loop_cpu = rig.realtime.cpu if rig.loop.clock == "realtime" else -1  # the writer keeps off it
    recording = RecordingTap(path, tuple(v.name for v in rig.view), rig.loop.rate_hz, live, publish, loop_cpu)
    recording.wait_ready()
    if live is not None:  # for a person to connect to (a port of 0 was any free one)
        host = live.rpartition(":")[0]
        print(f"gazeloop: live view on ws://{host}:{recording.live_port} (docs/live.md)", file=sys.stderr)
    if publish is not None:
        routers = len(recording.ready.get("publish", {}).get("routers", []))
        print(
            f"gazeloop: publishing on ROS 2 domain {rig.publish.domain_id} as node {rig.publish.node}"
            f" over Zenoh, {routers} router(s) connected (docs/ros2.md)",
            file=sys.stderr,
        )
    recording.metadata("run", metadata.run_metadata(rig, options.seed, options.duration_s))
    recording.metadata("versions", metadata.versions())
    for name, media_type, data in metadata.attachments(rig):
        recording.attach(name, media_type, data)
    return recording


def _publish_options(rig: RigConfig, options: RunOptions) -> dict[str, Any] | None:
    """The writer's ``--publish`` options (``[publish]`` without its switch), or None when the run
    does not publish."""
    if (options.publish or rig.publish.middleware) != "zenoh":
        return None
    settings = asdict(rig.publish)
    del settings["middleware"]
    return settings


def _counters(
    tracking: TrackingTask, boards: dict[str, VisionBoard], heads: dict[str, PanTiltHead]
) -> dict[str, dict[str, int]]:
    """Every counter of a run by device (``tracking``, ``board.VIEW``, ``head.VIEW``)."""
    return {
        "tracking": tracking.counters(),
        **{f"board.{n}": b.counters() for n, b in boards.items()},
        **{f"head.{n}": h.counters() for n, h in heads.items()},
    }


@contextlib.contextmanager
def active_devices(
    rig: RigConfig, seed: int, shared: dict[str, Any] | None = None
) -> Iterator[tuple[dict[str, VisionBoard], dict[str, PanTiltHead]]]:
    """Open, configure and activate every device of ``rig``; yield (boards, heads) by view name.

    On leaving the block, however it is left, every device opened is
    deactivated and closed, in reverse order: a broken link on one device
    does not keep the others active, and a stop signal cuts short only the
    start (``runtime.stop``).
    """
    shared = {} if shared is None else shared
    boards: dict[str, VisionBoard] = {}
    heads: dict[str, PanTiltHead] = {}
    opened: list[Device] = []
    # The shutdown below runs whole, whatever signal arrives (runtime.stop); only the start is
    # cut short by one.
    with stop.deferred():
        try:
            with stop.interruptible():
                for view in rig.view:
                    context = rig.device_context(view, seed, shared)
                    boards[view.name] = open_board(view.board, context)
                    opened.append(boards[view.name])
                    heads[view.name] = open_head(view.head, rig.head_context(view, context))
                    opened.append(heads[view.name])
                for device in opened:
                    device.configure()
                for device in opened:
                    device.activate()
            yield boards, heads
        finally:
            for device in reversed(opened):  # never raises: a broken link is logged (drivers.interfaces)
                device.deactivate()
            for device in reversed(opened):
                device.close()


def _make_clock(rig: RigConfig) -> Clock:
    if rig.loop.clock == "virtual":
        return VirtualClock()
    return RealTimeClock(spin_ns=round(rig.realtime.spin_us * 1000))


@contextlib.contextmanager
def _realtime_if(clock: Clock, rig: RigConfig) -> Iterator[list[str]]:
    if not clock.realtime:
        yield []
        return
    with realtime_process(rig.realtime, rig.loop.period_ns) as applied:
        yield applied


class ProgressLine:
    """A recorder that redraws one progress line per simulated second."""

    def __init__(self, stream: TextIO, rate_hz: float, n_cycles: int) -> None:
        self.stream = stream
        self.every = max(1, round(rate_hz))
        self.total = n_cycles / rate_hz

    def record(self, cycle: Cycle) -> None:
        if cycle.index % self.every == 0:
            self.stream.write(f"\r[gazeloop] {cycle.time:7.1f} / {self.total:.1f} s")
            self.stream.flush()


def _percentiles_us(durations: DurationHistogram) -> dict[str, float]:
    return {
        "p50": round(durations.percentile_ns(50) / 1e3, 2),
        "p99": round(durations.percentile_ns(99) / 1e3, 2),
        "max": round(durations.max_ns / 1e3, 2),
    }


def _summary(
    rig: RigConfig,
    options: RunOptions,
    loop: _Loop,
    boards: dict[str, VisionBoard],
    heads: dict[str, PanTiltHead],
    applied: list[str],
) -> dict[str, Any]:
    """What ``--json`` prints of a run that ended, its devices closed.

    ``ok`` and ``error`` are ``runtime.verdict``'s, from the tracking counters and each device's
    ``outage()``.  A board whose link broke is not a reason to stop the run: its driver keeps
    reconnecting, the heads hold position without its frames (``tracking.vision_timeout_s``)
    and a board plugged back in is tracked again; one still down at the end fails the run,
    named with its last link error (docs/safety.md).  ``run_rig`` puts the error of a run that
    stopped on a fault in their place.
    """
    timings = loop.scheduler.timings
    assert timings is not None
    tracking = loop.tracking
    simulated_s = (timings.cycles + timings.skipped_cycles) / rig.loop.rate_hz
    truth: dict[str, Any] = loop.metrics.summary() if loop.metrics else dict.fromkeys(TruthMetrics.ERRORS)
    if loop.uncertainty is not None:
        truth.update(loop.uncertainty.summary())
    counters = tracking.counters()
    outages = {f"board {n}": b.outage() for n, b in boards.items()} | {
        f"head {n}": h.outage() for n, h in heads.items()
    }
    ok, error = verdict(timings.cycles, counters, outages)
    return {
        "ok": ok,
        "error": error,
        "clock": rig.loop.clock,
        "rate_hz": rig.loop.rate_hz,
        "seed": options.seed,
        "scenario": rig.sim.scenario if rig.uses_sim() else None,
        "cycles": timings.cycles,
        "missed_deadlines": timings.missed_deadlines,
        "skipped_cycles": timings.skipped_cycles,
        "lateness_us": _percentiles_us(timings.lateness),
        "compute_us": _percentiles_us(timings.compute),
        "cycle_us": _percentiles_us(timings.cycle),
        "realtime_factor": round(simulated_s / timings.wall_s, 3) if timings.wall_s > 0 else math.inf,
        **truth,
        "digest": loop.digest.hexdigest(),
        "realtime_settings": applied,
        "counters": _counters(tracking, boards, heads) | {"tracking": counters},
    }


def progress_stream() -> TextIO | None:
    """stderr when it is a terminal (the progress line is for a person watching), else None."""
    return sys.stderr if sys.stderr.isatty() else None
