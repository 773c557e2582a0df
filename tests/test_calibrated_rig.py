"""A rig file that references calibration files: the tracker's geometry comes from them, and the mock
rig calibrated from its own rendered images tracks as accurately as with its true geometry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import ConfigurationError
from drivers.geometry import Pose, camera_pose, relative_pose
from runtime.accuracy_report import ReportSettings, table2_runs
from runtime.calibration import Calibration, load_calibration, write_calibration
from runtime.calibration.rig_geometry import tracking_geometry
from runtime.cli import main
from runtime.config import dump_rig, load_rig, mock_rig


def _rig_with(tmp_path: Path, **calibrations: str) -> Path:
    """The mock rig's file with calibration references (left=, right=, stereo=)."""
    lines = dump_rig(mock_rig()).splitlines()
    out, cameras = [], iter(("left", "right"))
    for line in lines:
        if line == 'calibration = ""':
            name = next(cameras)
            line = f'calibration = "{calibrations[name]}"' if name in calibrations else line
        elif line == 'stereo_calibration = ""' and "stereo" in calibrations:
            line = f'stereo_calibration = "{calibrations["stereo"]}"'
        out.append(line)
    path = tmp_path / "rig.toml"
    path.write_text("\n".join(out) + "\n")
    return path


@pytest.fixture(scope="module")
def calibrated_rig(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The mock rig calibrated end to end by the commands a lab runs: intrinsics of both cameras
    (no distortion: the mock lens has none), then the stereo pose with those intrinsics."""
    folder = tmp_path_factory.mktemp("calibrated")
    for view in ("left", "right"):
        out = str(folder / f"{view}.json")
        assert (
            main(["calibrate", "intrinsics", "--mock", "--view", view, "--distortion", "none", "-o", out])
            == 0
        )
    stereo = ["calibrate", "stereo", "--mock", "-o", str(folder / "stereo.json")]
    assert (
        main([*stereo, "--left-cal", str(folder / "left.json"), "--right-cal", str(folder / "right.json")])
        == 0
    )
    return _rig_with(folder, left="left.json", right="right.json", stereo="stereo.json")


def test_the_tracker_uses_the_calibrated_geometry_and_the_devices_keep_the_numbers(
    calibrated_rig: Path,
) -> None:
    rig = load_rig(calibrated_rig)
    nominal, calibrated = mock_rig(), tracking_geometry(rig)
    for view, geometry in zip(nominal.view, calibrated, strict=True):
        truth = view.camera.intrinsics()
        assert geometry.intrinsics != truth  # estimated, so not exactly the truth
        assert geometry.intrinsics.fx == pytest.approx(truth.fx, rel=0.01)
        assert abs(geometry.intrinsics.cx - truth.cx) < 1.5
    assert rig.view[0].camera.intrinsics() == nominal.view[0].camera.intrinsics()  # the devices' numbers
    # the relative pose at zero head angles: within 0.2 deg and 2 mm of the true one
    true_rel = relative_pose(*(camera_pose(v.mount.mount(), 0.0, 0.0) for v in nominal.view))
    cal_rel = relative_pose(*(camera_pose(g.mount, 0.0, 0.0) for g in calibrated))
    turn = cal_rel.rotation @ true_rel.rotation.T
    # the rotation angle as atan2(sin, cos): acos of the trace loses precision near zero
    sine = 0.5 * np.linalg.norm(turn - turn.T) / math.sqrt(2.0)
    assert math.degrees(math.atan2(sine, 0.5 * (np.trace(turn) - 1.0))) < 0.2
    assert np.linalg.norm(cal_rel.translation - true_rel.translation) < 2e-3


def test_a_run_on_the_calibrated_rig_meets_the_accuracy_targets(calibrated_rig: Path) -> None:
    settings = ReportSettings(
        seeds=(0,), duration_s=3.0, scenarios=("circular",), rig=load_rig(calibrated_rig)
    )
    rows, position = table2_runs(settings)["circular"]
    failed = [
        f"{r.parameter}: rms {r.rms_error:.3f} {r.unit} ({r.target})" for r in rows if not r.meets_target
    ]
    assert not failed, failed
    assert position.rms_error_mm < 8.0  # 1 % of the range
    # the calibration's error is one draw for the whole run; the covariance carries the files'
    # own sigma (intrinsics, stereo pose), so the errors stay inside it
    assert position.within_3sigma_pct > 90.0


def test_the_stereo_file_carries_the_poses_sigma(calibrated_rig: Path) -> None:
    cal = load_calibration(calibrated_rig.parent / "stereo.json")
    assert cal.stereo_sigma is not None
    rotation = [cal.stereo_sigma[k] for k in ("rx", "ry", "rz")]
    translation = [cal.stereo_sigma[k] for k in ("tx", "ty", "tz")]
    assert all(0.0 < r < math.radians(0.2) for r in rotation)  # a good mock calibration
    assert all(0.0 < t < 2e-3 for t in translation)


def test_stereo_from_the_true_pose_reproduces_the_nominal_base(tmp_path: Path) -> None:
    """The stereo file's pose, taken at head angles, places head 2's base back where it is."""
    rig = mock_rig()
    angles = ((0.1, -0.05), (-0.2, 0.03))
    cams = [camera_pose(v.mount.mount(), *a) for v, a in zip(rig.view, angles, strict=True)]
    rel = relative_pose(*cams)
    cal = Calibration(
        "stereo",
        views=10,
        rms_reprojection_px=0.1,
        intrinsics=rig.view[0].camera.intrinsics(),
        intrinsics_2=rig.view[1].camera.intrinsics(),
        distortion=(0.0,) * 5,
        distortion_2=(0.0,) * 5,
        stereo=Pose(rel.rotation, rel.translation),
        head_angles_rad=angles,
    )
    write_calibration(tmp_path / "stereo.json", cal)
    geometry = tracking_geometry(load_rig(_rig_with(tmp_path, stereo="stereo.json")))
    nominal = rig.view[1].mount.mount()
    assert np.allclose(geometry[1].mount.base.rotation, nominal.base.rotation, atol=1e-12)
    assert np.allclose(geometry[1].mount.base.translation, nominal.base.translation, atol=1e-12)


def test_bad_calibration_references_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match=r"rig\.toml: .*missing\.json"):
        load_rig(_rig_with(tmp_path, left="missing.json"))
    nominal = mock_rig().view[0].camera.intrinsics()
    small = Calibration(
        "intrinsics",
        views=10,
        rms_reprojection_px=0.1,
        intrinsics=nominal._replace(width=64),
        distortion=(0.0,) * 5,
    )
    write_calibration(tmp_path / "small.json", small)
    with pytest.raises(ConfigurationError, match="64 x 128 sensor"):
        load_rig(_rig_with(tmp_path, left="small.json"))
    distorted = Calibration(
        "intrinsics",
        views=10,
        rms_reprojection_px=0.1,
        intrinsics=nominal,
        distortion=(0.0, -0.9, 0.0, 0.0, 0.0),
    )
    write_calibration(tmp_path / "distorted.json", distorted)
    with pytest.raises(ConfigurationError, match="does not undistort"):
        load_rig(_rig_with(tmp_path, left="distorted.json"))


def test_a_recording_carries_its_calibration_files_and_replays_without_them(
    calibrated_rig: Path, tmp_path: Path, capsys
) -> None:
    import json
    import shutil

    folder = tmp_path / "lab"
    shutil.copytree(calibrated_rig.parent, folder)
    recording = tmp_path / "calibrated.mcap"
    assert (
        main(["run", str(folder / "rig.toml"), "--duration", "0.5", "--record", str(recording), "--json"])
        == 0
    )
    digest = json.loads(capsys.readouterr().out)["digest"]
    shutil.rmtree(folder)  # the lab's files are gone: the recording's copies are what replays
    assert main(["replay", str(recording), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert replayed["digest"] == digest and replayed["replay"]["digest_matches"]
    from runtime.recording.reader import Recording

    with Recording(recording) as r:
        assert {n for n in r.attachments() if n.startswith("calibration/")} == {
            "calibration/stereo_calibration",
            "calibration/view[0].camera.calibration",
            "calibration/view[1].camera.calibration",
        }
