"""examples/lab-rig.toml, the file a lab copies for the real rig: valid, every key commented,
real device addresses, and a run without the hardware fails at once naming the first missing device."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tomllib
from pathlib import Path

from drivers.fields import range_text
from runtime.config import RigConfig, load_rig
from runtime.config_schema import load

LAB_RIG = Path(__file__).resolve().parents[1] / "examples" / "lab-rig.toml"


def test_lab_rig_is_a_valid_rig_with_real_devices_one_can_bus_per_head() -> None:
    rig = load_rig(LAB_RIG)
    assert rig.loop.clock == "realtime"
    assert not rig.uses_sim()
    assert [v.board.partition("://")[0] for v in rig.view] == ["serial", "usb"]
    assert [v.head for v in rig.view] == ["can://socketcan/can0", "can://socketcan/can1"]
    nodes = [axis.drive.node_id for v in rig.view for axis in (v.pan, v.tilt)]
    assert len(set(nodes)) == 4  # distinct even across buses: the heads may share one at 500 Hz


def test_every_key_of_the_lab_rig_carries_a_comment() -> None:
    lines = LAB_RIG.read_text(encoding="utf-8").splitlines()
    keys = [i for i, line in enumerate(lines) if "=" in line and not line.lstrip().startswith("#")]
    assert keys
    uncommented = [lines[i] for i in keys if not lines[i - 1].lstrip().startswith("#")]
    assert not uncommented


def test_the_comment_of_every_number_of_the_lab_rig_states_its_range() -> None:
    """The lab rig's comments are written by hand: each number's must end with its range, as the
    ``doc`` the rig-file writer would print does."""
    text = LAB_RIG.read_text(encoding="utf-8")
    rig = load(RigConfig, tomllib.loads(text))
    lines = text.splitlines()
    stated = 0
    path = ""
    for i, line in enumerate(lines):
        if line.startswith("["):
            path = line.strip("[]")
            continue
        if "=" not in line or line.startswith("#"):
            continue
        key = line.split("=")[0].strip()
        f = _field(rig, f"{path}.{key}" if path else key)
        if "range" not in f.metadata:
            continue
        above = i - 1
        while lines[above - 1].startswith("#"):
            above -= 1
        comment = " ".join(lines[above:i])
        assert range_text(*f.metadata["range"]) in comment, (line, comment)
        stated += 1
    assert stated > 60


def _field(rig: RigConfig, dotted: str) -> dataclasses.Field:
    """The dataclass field a rig file's ``[table] key`` names (arrays of tables: their first element)."""
    obj: object = rig
    *tables, key = dotted.split(".")
    for name in tables:
        obj = getattr(obj, name)
        obj = obj[0] if isinstance(obj, tuple) else obj
    return next(f for f in dataclasses.fields(obj) if f.name == key)


def test_running_the_lab_rig_without_hardware_names_the_first_missing_device() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "run", str(LAB_RIG), "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,  # a hang fails here: the port is simply not there
    )
    assert proc.returncode == 1  # a device missing: the run failed (bad input would be 2)
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "/dev/ttyACM0" in err  # the left board, the first device configured
