"""The calibration file: exact round trips of every kind, and one-line errors for bad files."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import ConfigurationError
from drivers.geometry import CameraIntrinsics, Pose
from runtime.calibration.calibration_file import (
    CALIBRATION_FORMAT,
    CALIBRATION_VERSION,
    Calibration,
    PivotResult,
    calibration_to_json,
    load_calibration,
    write_calibration,
)

K1 = CameraIntrinsics(200.123456789, 199.5, 63.25, 62.75, 0.0, 128, 128)
K2 = CameraIntrinsics(201.0, 200.5, 64.0, 63.0, 0.01, 128, 128)
DIST = (0.0123, -0.456, 0.0, 0.0, 0.0)
TURN = Pose.from_euler((-0.098, 0.0001, 0.0196), (0.001, 0.3948, -0.002))
CREATED = {"utc": "2024-01-01T00:00:00+00:00", "by": "test", "source": "hand-made"}

CALIBRATIONS = {
    "intrinsics": Calibration(
        kind="intrinsics",
        views=18,
        rms_reprojection_px=0.071,
        intrinsics=K1,
        distortion=DIST,
        intrinsics_sigma={"fx": 0.9, "fy": 0.8, "cx": 0.4, "cy": 0.45},
        created=CREATED,
    ),
    "stereo": Calibration(
        kind="stereo",
        views=15,
        rms_reprojection_px=0.08,
        intrinsics=K1,
        distortion=DIST,
        intrinsics_2=K2,
        distortion_2=(0.1, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        stereo=TURN,
        head_angles_rad=((0.1974, 0.0), (-0.1974, 0.0)),
    ),
    "hand-eye": Calibration(
        kind="hand-eye",
        views=20,
        rms_reprojection_px=0.098,
        intrinsics=K1,
        distortion=DIST,
        hand_eye=Pose.from_euler((0.01, -0.02, 0.015), (0.02, -0.03, 0.05)),
        motion_spread_rad=(0.21, 0.26),
    ),
    "pivot": Calibration(
        kind="pivot",
        views=12,
        pivot=PivotResult(np.array([0.025, 0.02, 0.08]), np.array([0.0, 0.0, 0.31]), 0.00033, 0.094),
    ),
}


def _same(a: Calibration, b: Calibration) -> None:
    assert calibration_to_json(a) == calibration_to_json(b)


@pytest.mark.parametrize("kind", list(CALIBRATIONS))
def test_every_kind_round_trips_exactly(tmp_path: Path, kind: str) -> None:
    path = tmp_path / f"{kind}.json"
    write_calibration(path, CALIBRATIONS[kind])
    loaded = load_calibration(path)
    _same(loaded, CALIBRATIONS[kind])
    table = json.loads(path.read_text())
    assert (table["format"], table["version"], table["kind"]) == (
        CALIBRATION_FORMAT,
        CALIBRATION_VERSION,
        kind,
    )
    assert not list(tmp_path.glob("*.partial"))


def test_loaded_values_are_usable_as_they_are(tmp_path: Path) -> None:
    write_calibration(tmp_path / "s.json", CALIBRATIONS["stereo"])
    cal = load_calibration(tmp_path / "s.json", kinds=("stereo",))
    assert cal.intrinsics == K1 and cal.intrinsics.fx == 200.123456789
    assert np.array_equal(cal.stereo.rotation, TURN.rotation)
    assert np.array_equal(cal.camera_matrix(second=True), K2.matrix())
    assert cal.distortion_array(second=True).shape == (8,)
    assert cal.head_angles_rad == ((0.1974, 0.0), (-0.1974, 0.0))


def test_a_stereo_file_may_leave_the_head_angles_unknown(tmp_path: Path) -> None:
    cal = Calibration(**{**CALIBRATIONS["stereo"].__dict__, "head_angles_rad": None})
    write_calibration(tmp_path / "s.json", cal)
    assert json.loads((tmp_path / "s.json").read_text())["head_angles_rad"] is None
    assert load_calibration(tmp_path / "s.json").head_angles_rad is None


def test_the_expected_kind_is_enforced(tmp_path: Path) -> None:
    write_calibration(tmp_path / "p.json", CALIBRATIONS["pivot"])
    with pytest.raises(
        ConfigurationError, match=r"p.json: a pivot calibration, expected intrinsics or hand-eye$"
    ):
        load_calibration(tmp_path / "p.json", kinds=("intrinsics", "hand-eye"))


def _good_table(kind: str = "intrinsics") -> dict:
    return calibration_to_json(CALIBRATIONS[kind])


def _edit(table: dict, dotted: str, value: object) -> dict:
    *parents, last = dotted.split(".")
    node = table
    for key in parents:
        node = node[key]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return table


@pytest.mark.parametrize(
    ("dotted", "value", "message"),
    [
        ("format", "something-else", r"not a calibration file \(format is 'something-else'\)"),
        ("version", 2, "calibration file version 2; this gazeloop reads version 1"),
        ("kind", "lens", "kind: 'lens' is not one of"),
        ("views", -1, "views: -1 is not an integer >= 0"),
        ("views", 2.5, "views: 2.5 is not an integer >= 0"),
        ("intrinsics.fx", KeyError, "intrinsics.fx: missing"),
        ("intrinsics.fx", "200", "intrinsics.fx: '200' is not a finite number"),
        ("intrinsics.fx", True, "intrinsics.fx: True is not a finite number"),
        ("intrinsics.fx", 10**400, "intrinsics.fx: 1000.* is not a finite number"),  # no float holds it
        ("distortion", [10**400, 0, 0, 0], "distortion: must be a list of finite numbers"),
        ("intrinsics.fx", -5.0, "intrinsics: fx and fy must be > 0"),
        ("intrinsics.width", 0, "intrinsics.width: 0 is not an integer >= 1"),
        ("distortion", [0.1, 0.2, 0.3], "distortion: 3 coefficients, OpenCV takes 4, 5, 8, 12, 14"),
        ("distortion", ["0.1", 0, 0, 0], "distortion: must be a list of finite numbers"),
        ("distortion", KeyError, "a intrinsics calibration needs 'distortion'"),
        ("rms_reprojection_px", KeyError, "a intrinsics calibration needs 'rms_reprojection_px'"),
        ("created", {"utc": 5}, "created: must be an object of strings"),
    ],
)
def test_malformed_files_fail_with_one_line(tmp_path: Path, dotted: str, value: object, message: str) -> None:
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(_edit(_good_table(), dotted, value)))
    with pytest.raises(ConfigurationError, match=message) as err:
        load_calibration(path)
    text = str(err.value)
    assert text.startswith(f"{path}: ") and "\n" not in text


@pytest.mark.parametrize(
    ("kind", "dotted", "value", "message"),
    [
        ("stereo", "stereo.R", [[1, 0, 0], [0, 1, 0], [0, 0, -1]], r"stereo.R: not a rotation"),
        ("stereo", "stereo.R", [[2, 0, 0], [0, 1, 0], [0, 0, 1]], r"stereo.R: not a rotation"),
        ("stereo", "stereo.t", [1, 2], r"stereo.t: must be 3 finite numbers"),
        ("stereo", "intrinsics_2", KeyError, "a stereo calibration needs 'intrinsics_2'"),
        ("stereo", "head_angles_rad", [[0, 0]], "head_angles_rad: must be 2x2 finite numbers"),
        ("hand-eye", "hand_eye.R", [[1, 0], [0, 1]], "hand_eye.R: must be 3x3 finite numbers"),
        ("hand-eye", "motion_spread_rad.tilt", KeyError, "motion_spread_rad.tilt: missing"),
        ("pivot", "pivot.condition", None, "pivot.condition: None is not a finite number"),
        ("pivot", "pivot", KeyError, "a pivot calibration needs 'pivot'"),
    ],
)
def test_malformed_sections_fail_with_one_line(
    tmp_path: Path, kind: str, dotted: str, value: object, message: str
) -> None:
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(_edit(_good_table(kind), dotted, value)))
    with pytest.raises(ConfigurationError, match=message) as err:
        load_calibration(path)
    assert "\n" not in str(err.value)


def test_unreadable_files_fail_with_one_line(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match=r"missing.json: no such calibration file$"):
        load_calibration(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"format": "gazeloop-calibration",\n "version": }')
    with pytest.raises(
        ConfigurationError, match=r"bad.json: not a calibration file \(invalid JSON at line 2 column"
    ):
        load_calibration(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(ConfigurationError, match="the top level is not a JSON object"):
        load_calibration(tmp_path / "list.json")
    (tmp_path / "nan.json").write_text(json.dumps(_good_table()).replace("0.071", "NaN"))
    with pytest.raises(ConfigurationError, match="rms_reprojection_px: nan is not a finite number"):
        load_calibration(tmp_path / "nan.json")


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _sparse(path: Path) -> Path:
    with path.open("wb") as f:
        f.truncate(8 << 20)
    return path


def _deep(path: Path) -> Path:
    path.write_text('{"format": "gazeloop-calibration", "distortion": ' + "[" * 100_000 + "]" * 100_000 + "}")
    return path


def _deep_below_jsons_limit(path: Path) -> Path:
    table = json.dumps(_good_table()).replace('"distortion": [', '"distortion": [' + "[" * 900, 1)
    path.write_text(table.replace("]", "]" + "]" * 900, 1))
    return path


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (_fifo, r"a FIFO, not a calibration file"),
        (_sparse, r"larger than 1 MiB, too large for a calibration file"),
        (_deep, r"not a calibration file \(JSON nested deeper than 32 levels\)"),
        (_deep_below_jsons_limit, r"not a calibration file \(JSON nested deeper than 32 levels\)"),
        (lambda path: Path("/dev/zero"), r"a character device, not a calibration file"),
    ],
)
def test_hostile_files_fail_with_one_line(tmp_path: Path, make, message: str) -> None:
    path = make(tmp_path / "cal.json")
    with pytest.raises(ConfigurationError, match=message) as err:
        load_calibration(path)
    text = str(err.value)
    assert text.startswith(f"{path}: ") and "\n" not in text


def test_a_failed_write_leaves_nothing_behind(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match=r"^cannot write .*nowhere/cal.json: "):
        write_calibration(tmp_path / "nowhere" / "cal.json", CALIBRATIONS["intrinsics"])
    target = tmp_path / "cal.json"
    write_calibration(target, CALIBRATIONS["pivot"])
    write_calibration(target, CALIBRATIONS["intrinsics"])  # replaces the old file whole
    assert load_calibration(target).kind == "intrinsics"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]


def test_a_record_is_validated_when_built() -> None:
    with pytest.raises(ConfigurationError, match="a hand-eye calibration needs 'hand_eye'"):
        Calibration(kind="hand-eye", views=5, rms_reprojection_px=0.1, intrinsics=K1, distortion=DIST)
    with pytest.raises(ConfigurationError, match="kind 'zoom': must be one of"):
        Calibration(kind="zoom", views=5)
    with pytest.raises(ConfigurationError, match=r"hand_eye\.R: not a rotation"):
        Calibration(
            kind="hand-eye",
            views=5,
            rms_reprojection_px=0.1,
            intrinsics=K1,
            distortion=DIST,
            hand_eye=Pose(np.eye(3) * 2, np.zeros(3)),
        )
