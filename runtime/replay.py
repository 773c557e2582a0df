"""``gazeloop replay FILE.mcap [--rig RIG.toml]``: a recorded run, played back through the loop.

The rig (the recording's own, or ``--rig``) is run with every board and head replaced by its
``replay://FILE#VIEW`` backend (``runtime.recording.devices``) on the replay's clock, which runs the
cycles the recording holds and skips those the recorded run skipped.  With the recorded rig
the digest is the recorded one, bit for bit: the loop is a function of its inputs.  With a
changed rig (tracking parameters, self-window mode, calibration files) the summary's
``replay.estimates`` says how the estimates moved against the recorded ones, cycle by cycle.

Open loop: the heads move as they were recorded, and the masks and setpoints of a changed
pipeline do not change the recorded frames.  What cannot be replayed is refused: other views,
another rate.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, TextIO

from drivers.errors import ConfigurationError
from runtime.clock import VirtualClock
from runtime.config import RigConfig, load_rig, parse_rig
from runtime.recording.devices import SHARED_KEY
from runtime.recording.metadata import CALIBRATION_PREFIX, RIG_ATTACHMENT
from runtime.recording.reader import CycleInputs, Recording
from runtime.scheduler import Cycle
from runtime.session import RunOptions, RunResult, run_rig


class ReplayClock(VirtualClock):
    """The virtual clock, except that after a cycle the recorded run skipped cycles after, it
    reports the time the recorded run reached, so the scheduler skips the same ones; ``end`` is
    the index the recorded run stopped before (its last cycles may have been skipped too)."""

    def __init__(self, period_ns: int, inputs: CycleInputs, end: int) -> None:
        super().__init__()
        self.period_ns = period_ns
        self.inputs = inputs
        self.end = end

    def now_ns(self) -> int:
        following = self.inputs.next_index()  # asked after the cycle: the one it loaded is done
        if following is None:
            following = self.end
        index = self._now // self.period_ns
        if following <= index + 1:
            return self._now
        return (following - 1) * self.period_ns + 1  # past the deadline: the scheduler resumes at `following`


class EstimateChanges:
    """A recorder comparing each cycle's estimate with the recorded one of the same cycle."""

    def __init__(self, inputs: CycleInputs) -> None:
        self.inputs = inputs
        self.both = self.only_recorded = self.only_replayed = 0
        self._sq = {"position_m": 0.0, "semi_axes_m": 0.0, "axis_deg": 0.0}
        self._max = dict.fromkeys(self._sq, 0.0)

    def record(self, cycle: Cycle) -> None:
        recorded, replayed = self.inputs.estimate, cycle.estimate
        if recorded is None or replayed is None:
            self.only_recorded += recorded is not None
            self.only_replayed += replayed is not None
            return
        self.both += 1
        shape = replayed.spheroid
        now = (*replayed.position, *shape.semi_axes, *shape.axis_cam1)
        dp = math.dist(now[0:3], recorded[1:4])
        ds = math.dist(now[3:5], recorded[5:7])
        cos = abs(sum(a * b for a, b in zip(now[5:8], recorded[7:10], strict=True)))
        da = math.degrees(math.acos(min(1.0, cos)))
        for name, value in (("position_m", dp), ("semi_axes_m", ds), ("axis_deg", da)):
            self._sq[name] += value * value
            self._max[name] = max(self._max[name], value)

    def summary(self) -> dict[str, Any]:
        n = self.both
        return {
            "compared": n,
            "only_recorded": self.only_recorded,
            "only_replayed": self.only_replayed,
            **{f"{k}_rms": math.sqrt(v / n) if n else None for k, v in self._sq.items()},
            **{f"{k}_max": v if n else None for k, v in self._max.items()},
        }


def recorded_rig(recording: Recording, folder: Path) -> RigConfig:
    """The rig the recording was made with, its calibration files copied into ``folder``."""
    attachments = recording.attachments()
    if RIG_ATTACHMENT not in attachments:
        raise ConfigurationError(f"{recording.path}: the recording carries no rig ({RIG_ATTACHMENT})")
    files = {}
    for name, data in attachments.items():
        if name.startswith(CALIBRATION_PREFIX):
            key = name[len(CALIBRATION_PREFIX) :]
            copy = folder / f"{len(files)}.json"
            copy.write_bytes(data)
            files[key] = str(copy)
    text = attachments[RIG_ATTACHMENT].decode()
    return parse_rig(text, f"{recording.path}:{RIG_ATTACHMENT}", files=files)


def replay_rig(rig: RigConfig, path: Path) -> RigConfig:
    """``rig`` with every device replaced by its replay, on the virtual clock, not recording."""
    views = tuple(
        replace(v, board=f"replay://{path}#{v.name}", head=f"replay://{path}#{v.name}") for v in rig.view
    )
    return replace(
        rig,
        view=views,
        loop=replace(rig.loop, clock="virtual"),
        record=replace(rig.record, path=""),
    )


def check_replayable(rig: RigConfig, recording: Recording, source: str) -> None:
    """``ConfigurationError`` naming what differs when ``rig`` cannot replay ``recording``."""
    names = tuple(v.name for v in rig.view)
    if names != recording.views:
        raise ConfigurationError(
            f"{source}: views {', '.join(names)}; the recording has {', '.join(recording.views)}:"
            " a replay needs the same views"
        )
    if rig.loop.rate_hz != recording.rate_hz:
        raise ConfigurationError(
            f"{source}: loop.rate_hz = {rig.loop.rate_hz:g}; the recording ran at {recording.rate_hz:g} Hz:"
            " a replay needs the same rate"
        )


def changed_settings(recorded: RigConfig, rig: RigConfig) -> list[str]:
    """``key: old -> new`` for every setting ``rig`` changes (devices, clock and recording aside)."""
    ignored = ("board", "head", "clock", "record", "source")
    before, after = _flat(asdict(recorded)), _flat(asdict(rig))
    return [
        f"{key}: {before.get(key)!r} -> {after.get(key)!r}"
        for key in sorted(set(before) | set(after))
        if before.get(key) != after.get(key) and not any(part in ignored for part in key.split("."))
    ]


def _flat(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(value, list | tuple) and value and isinstance(value[0], dict):
        out = {}
        for i, v in enumerate(value):
            out.update(_flat(v, f"{prefix}[{i}]"))
        return out
    return {prefix: value}


def replay(path: Path, rig_path: Path | None = None, progress: TextIO | None = None) -> RunResult:
    """Replay the recording at ``path`` (with the rig at ``rig_path`` instead of its own),
    drawing a progress line on ``progress`` if given."""
    # the recording's calibration files are copied into `folder`, read while the run starts
    with tempfile.TemporaryDirectory(prefix="gazeloop-replay-") as folder, Recording(path) as recording:
        original = recorded_rig(recording, Path(folder))
        rig = original if rig_path is None else load_rig(rig_path)
        check_replayable(rig, recording, str(rig_path or path))
        recorded = recording.recorded_summary()
        inputs = CycleInputs(recording)  # one reader for every replay device and the comparison
        changes = EstimateChanges(inputs)
        end = recording.last_cycle() + 1
        if recorded is not None:  # the cycles it ran and those it skipped, the last ones included
            end = max(end, recorded["cycles"] + recorded["skipped_cycles"])
        result = run_rig(
            replay_rig(rig, path),
            RunOptions(
                duration_s=end / rig.loop.rate_hz,
                seed=int(recording.metadata["run"]["seed"]),
                progress=progress,
            ),
            recorders=[changes],
            clock=ReplayClock(rig.loop.period_ns, inputs, end),
            shared={SHARED_KEY: {path.resolve(): inputs}},
        )
    summary = result.summary
    recorded_digest = None if recorded is None else recorded.get("digest")
    changed = [] if rig_path is None else changed_settings(original, rig)
    summary["replay"] = {
        "recording": str(path),
        "recorded_digest": recorded_digest,
        "digest_matches": recorded_digest == summary["digest"],
        "changed_settings": changed,
        "recorded_error": None if recorded is None else recorded.get("error"),
        "estimates": changes.summary(),
    }
    if not changed and recorded_digest is not None and recorded_digest != summary["digest"]:
        summary["ok"] = False
        summary["error"] = (
            f"the replay's digest {summary['digest'][:12]} is not the recording's {recorded_digest[:12]}"
        )
    return RunResult(bool(summary["ok"]), summary)
