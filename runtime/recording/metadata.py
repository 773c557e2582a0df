"""What a recording holds besides the cycles: the rig, its calibration files, the versions.

Attachments: ``rig.toml`` (the rig as run, overrides applied, ``dump_rig``), the rig file as
written when there is one (``source.toml``), and each calibration file the rig references, named
``calibration/KEY`` with ``KEY`` its rig-file key path (``view[0].camera.calibration``).
Metadata: ``run`` (seed, duration, clock, rate, start time), ``versions`` (gazeloop, Python and
the libraries that shape a run), ``summary`` (the run's summary and digest, written last).
"""

from __future__ import annotations

import datetime
import platform
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path

from runtime.config import RigConfig, dump_rig

CALIBRATION_PREFIX = "calibration/"
RIG_ATTACHMENT = "rig.toml"
SOURCE_ATTACHMENT = "source.toml"
_VERSIONED = (
    "gazeloop",
    "numpy",
    "numba",
    "opencv-python-headless",
    "pyserial",
    "python-can",
    "canopen",
    "pyusb",
    "foxglove-sdk",
    "rosbags",
)


def calibration_files(rig: RigConfig) -> Iterator[tuple[str, str]]:
    """(rig-file key path, file path) of every calibration file ``rig`` references."""
    if rig.stereo_calibration:
        yield "stereo_calibration", rig.stereo_calibration
    for i, view in enumerate(rig.view):
        if view.camera.calibration:
            yield f"view[{i}].camera.calibration", view.camera.calibration
        if view.mount.hand_eye_calibration:
            yield f"view[{i}].mount.hand_eye_calibration", view.mount.hand_eye_calibration


def versions() -> dict[str, str]:
    found = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


def run_metadata(rig: RigConfig, seed: int, duration_s: float) -> dict[str, str]:
    return {
        "seed": str(seed),
        "duration_s": repr(duration_s),
        "clock": rig.loop.clock,
        "rate_hz": repr(rig.loop.rate_hz),
        "views": ",".join(v.name for v in rig.view),
        "started_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def attachments(rig: RigConfig) -> Iterator[tuple[str, str, bytes]]:
    """(name, media type, data) of every file a recording of ``rig`` carries."""
    yield RIG_ATTACHMENT, "application/toml", dump_rig(rig).encode()
    if rig.source is not None:
        yield SOURCE_ATTACHMENT, "application/toml", rig.source.text.encode()
    for key, path in calibration_files(rig):
        # read when the rig was loaded and checked; a file gone since is the rig's problem, not ours
        yield CALIBRATION_PREFIX + key, "application/json", Path(path).read_bytes()
