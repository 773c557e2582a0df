"""A backend of one's own: examples/testcard_board, installed as pip installs a package, found by
its entry point alone, runs in a rig file and passes the shipped contract suite."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from runtime.config import dump_rig, mock_rig
from tests.rig_processes import ROOT, STARTUP_DEADLINE_S

PACKAGE = ROOT / "examples" / "testcard_board"


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder holding the package as ``pip install --target`` leaves it: its modules and a
    ``.dist-info`` with the entry points its pyproject.toml declares."""
    site = tmp_path_factory.mktemp("site")
    shutil.copytree(PACKAGE / "gazeloop_testcard", site / "gazeloop_testcard")
    project = tomllib.loads((PACKAGE / "pyproject.toml").read_text())["project"]
    info = site / f"gazeloop_testcard-{project['version']}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n"
    )
    points = "".join(
        f"[{group}]\n" + "".join(f"{name} = {value}\n" for name, value in entries.items())
        for group, entries in project["entry-points"].items()
    )
    (info / "entry_points.txt").write_text(points)
    return site


def _run(site: Path, *argv: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join((str(site), str(ROOT)))}
    return subprocess.run(
        [sys.executable, *argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=STARTUP_DEADLINE_S
    )


def test_the_plugin_is_listed_and_gazeloop_names_it_nowhere(site: Path) -> None:
    listed = _run(site, "-m", "runtime.cli", "devices", "--backends")
    assert listed.returncode == 0, listed.stderr
    line = next(line for line in listed.stdout.splitlines() if "testcard://" in line)
    assert "plugin gazeloop_testcard:SPEC" in line and "a still disc" in line
    sources = [p for p in ROOT.glob("*/**/*.py") if "examples" not in p.parts and ".venv" not in p.parts]
    assert not [p for p in sources if "testcard" in p.read_text() and p.name != Path(__file__).name]


def test_a_rig_with_the_plugins_board_runs(site: Path, tmp_path: Path) -> None:
    text = dump_rig(mock_rig())  # this process has no plugin: the rig file is edited as text
    for view in ("left", "right"):
        text = text.replace(f'board = "sim://board/{view}"', f'board = "testcard://board/{view}?radius=10"')
    (tmp_path / "rig.toml").write_text(text)
    run = _run(site, "-m", "runtime.cli", "run", str(tmp_path / "rig.toml"), "--duration", "0.5", "--json")
    assert run.returncode in (0, 1), run.stderr  # 1: the tracker's verdict on a still disc, not a crash
    summary = json.loads(run.stdout)
    assert summary["cycles"] == 500 and summary["counters"]["board.left"]["frames"] == 500
    assert summary["counters"]["tracking"]["no_frame"] == 0


def test_the_plugin_passes_the_contract_suite_as_a_pytest_fixture(site: Path, tmp_path: Path) -> None:
    (tmp_path / "test_testcard.py").write_text(
        "from drivers.registry import open_board\n"
        "from runtime.config import mock_rig\n\n\n"
        "def test_testcard_keeps_the_contract(backend_contract):\n"
        "    rig = mock_rig()\n"
        "    view = rig.view[0]\n"
        "    context = rig.device_context(view, 0, {})\n"
        "    backend_contract.board(lambda: open_board('testcard://board/left', context))\n"
    )
    run = _run(site, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_testcard.py", cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "1 passed" in run.stdout
