"""What a quick command loads: checking a rig file builds the whole command line (every
subcommand's arguments) but imports none of the commands' heavy libraries."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from runtime.config import dump_rig, mock_rig

# Loaded only by the commands that need them: numba by `run` and `next-view` (compiled kernels),
# OpenCV by `calibrate`.
HEAVY = ("numba", "cv2")


def imported_modules(args: list[str]) -> tuple[subprocess.CompletedProcess[str], set[str]]:
    """Run ``python -X importtime -m runtime.cli ARGS``; its result and every module it imported."""
    cmd = [sys.executable, "-X", "importtime", "-m", "runtime.cli", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    # -X importtime writes "import time: SELF | CUMULATIVE | NAME" (indented by depth) on stderr.
    modules = {
        line.rsplit("|", 1)[1].strip() for line in done.stderr.splitlines() if line.startswith("import time:")
    }
    return done, modules


@pytest.fixture
def mock_rig_file(tmp_path: Path) -> Path:
    path = tmp_path / "mock.toml"
    path.write_text(dump_rig(mock_rig()), encoding="utf-8")
    return path


def test_checking_a_rig_file_imports_no_heavy_library(mock_rig_file: Path) -> None:
    done, modules = imported_modules(["config", str(mock_rig_file)])
    assert done.returncode == 0, done.stderr
    assert done.stdout == f"{mock_rig_file}: ok (left, right)\n"
    assert "runtime.config" in modules  # the probe sees the imports
    assert not {m.split(".")[0] for m in modules} & set(HEAVY)


@pytest.mark.parametrize(
    ("args", "shown"),
    [
        (["calibrate", "intrinsics", "--help"], "{none,k1,k1k2,k1k2p1p2,k1k2p1p2k3}"),
        (["calibrate", "pivot", "--help"], "refuse a higher RMS tip residual (0.002 m)"),
        (["next-view", "--help"], "--move {both,each}"),
    ],
)
def test_a_commands_help_imports_none_of_its_heavy_libraries(args: list[str], shown: str) -> None:
    done, modules = imported_modules(args)
    assert done.returncode == 0, done.stderr
    assert shown in " ".join(done.stdout.split())  # argparse wraps the help to the terminal's width
    assert not {m.split(".")[0] for m in modules} & set(HEAVY)
