"""``gazeloop record info FILE``: what a recording holds, in a few lines (or one JSON object)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from runtime.recording.reader import Recording


def recording_info(path: Path) -> dict[str, Any]:
    """Duration, cycles, channels with their types and message counts, drops, the digest."""
    with Recording(path) as recording:
        stats = recording.summary.statistics
        assert stats is not None
        summary = recording.recorded_summary() or {}
        types = {
            c.topic: recording.summary.schemas[c.schema_id].name for c in recording.summary.channels.values()
        }
        counts = recording.message_counts()
        own = summary.get("recording", {})
        return {
            "path": str(path),
            "duration_s": (stats.message_end_time - stats.message_start_time) * 1e-9,
            "cycles": counts.get("/gazeloop/timing", 0),
            "views": list(recording.views),
            "rate_hz": recording.rate_hz,
            "seed": int(recording.metadata["run"]["seed"]),
            "channels": {topic: {"type": types[topic], "messages": n} for topic, n in sorted(counts.items())},
            "dropped_cycles": own.get("dropped_cycles"),
            "finished": "summary" in recording.metadata,
            "ok": summary.get("ok"),
            "error": summary.get("error"),
            "digest": summary.get("digest"),
            "attachments": sorted(recording.attachments()),
        }


def format_info(info: dict[str, Any]) -> str:
    lines = [
        f"{info['path']}: {info['cycles']} cycles, {info['duration_s']:.3f} s at {info['rate_hz']:g} Hz,"
        f" views {', '.join(info['views'])}, seed {info['seed']}",
        f"digest   {info['digest'] or 'none (the run did not finish its summary)'}",
        f"dropped  {info['dropped_cycles'] if info['dropped_cycles'] is not None else 'unknown'} cycles",
        f"run      {_verdict(info)}",
        f"files    {', '.join(info['attachments'])}",
    ]
    width = max(len(t) for t in info["channels"])
    lines += [f"  {t:<{width}}  {c['messages']:>9}  {c['type']}" for t, c in info["channels"].items()]
    return "\n".join(lines)


def _verdict(info: dict[str, Any]) -> str:
    if info["ok"] is None:
        return "no summary (the run did not finish)"
    return "ok" if info["ok"] else f"failed: {info['error']}"
