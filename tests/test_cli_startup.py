"""What a quick command loads: checking a rig file builds the whole command line (every
subcommand's arguments) but imports none of the commands' heavy libraries, nor the simulator."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from runtime.config import dump_rig, mock_rig

# Loaded only by the commands that need them: numba by `run` and `next-view` (compiled kernels),
# OpenCV by `calibrate`.
HEAVY = {"numba", "cv2"}
# What a rig of simulated devices loads of the simulator to be checked: the sim:// addresses'
# parsers and the [sim] table's settings.
SIMULATOR_TO_CHECK = {"sim_backends", "sim_backends.addresses", "sim_backends.settings"}
# `gazeloop ARGS` (runtime.cli.main, as the console script runs it), then every module loaded
# (sys.modules, which sees modules imported by name too) as one JSON line on stderr.
PROBE = """
import json, sys
from runtime.cli import main
try:
    status = main(sys.argv[1:])
except SystemExit as exit:  # --help
    status = exit.code
print(json.dumps(sorted(sys.modules)), file=sys.stderr)
sys.exit(status)
"""


def run_probed(args: list[str]) -> tuple[subprocess.CompletedProcess[str], set[str]]:
    """Run ``gazeloop ARGS`` in a fresh interpreter; its result and the modules it loaded."""
    done = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=120)
    lines = done.stderr.splitlines()
    assert lines, done.stdout
    return done, set(json.loads(lines[-1]))


def heavy_loaded(modules: set[str]) -> set[str]:
    """The modules of ``modules`` that a quick command must not load."""
    simulator = {m for m in modules if m.split(".")[0] == "sim_backends"} - SIMULATOR_TO_CHECK
    return {m for m in modules if m.split(".")[0] in HEAVY} | simulator


@pytest.fixture
def mock_rig_file(tmp_path: Path) -> Path:
    path = tmp_path / "mock.toml"
    path.write_text(dump_rig(mock_rig()), encoding="utf-8")
    return path


def test_checking_a_rig_file_imports_no_heavy_library(mock_rig_file: Path) -> None:
    done, modules = run_probed(["config", str(mock_rig_file)])
    assert done.returncode == 0, done.stderr
    assert done.stdout == f"{mock_rig_file}: ok (left, right)\n"
    assert {"runtime.cli", "runtime.config", "sim_backends.settings"} <= modules  # the probe sees them
    assert not heavy_loaded(modules)


@pytest.mark.parametrize(
    ("args", "shown"),
    [
        (["calibrate", "intrinsics", "--help"], "{none,k1,k1k2,k1k2p1p2,k1k2p1p2k3}"),
        (["calibrate", "pivot", "--help"], "refuse a higher RMS tip residual (0.002 m)"),
        (["next-view", "--help"], "--move {both,each}"),
    ],
)
def test_a_commands_help_imports_none_of_its_heavy_libraries(args: list[str], shown: str) -> None:
    done, modules = run_probed(args)
    assert done.returncode == 0, done.stderr
    assert shown in " ".join(done.stdout.split())  # argparse wraps the help to the terminal's width
    assert not heavy_loaded(modules)
