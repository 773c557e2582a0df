"""``gazeloop calibrate`` as a user meets it: mock runs, real files in, exit codes, one-line errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.calibration.board_pose import board_pose
from runtime.calibration.calibration_file import load_calibration
from runtime.calibration.cli import main
from runtime.calibration.mock_views import (
    MOCK_BOARD,
    hand_eye_views,
    intrinsics_views,
    pivot_views,
    stereo_views,
)
from runtime.config import mock_rig

ROOT = Path(__file__).resolve().parent.parent
RIG = mock_rig()
LEFT, RIGHT = RIG.view


def _calibrate(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    status = main(["calibrate", *map(str, args)])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _calibrate_files(paths: list[str], out: Path) -> int:
    """``gazeloop calibrate intrinsics`` on image files of the mock's 6x5, 10 mm board."""
    return main(["calibrate", "intrinsics", *paths, "--board", "6x5", "--square-m", "0.01", "-o", str(out)])


def _save(images: list[np.ndarray], folder: Path, stem: str) -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, image in enumerate(images):
        path = folder / f"{stem}{k:02d}.png"
        assert cv2.imwrite(str(path), image)
        paths.append(str(path))
    return paths


@pytest.fixture(scope="module")
def left_cal(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``calibrate intrinsics`` on PNG files of the mock's left camera, as a user would run it."""
    folder = tmp_path_factory.mktemp("left")
    paths = _save(intrinsics_views(LEFT, count=16, seed=4).images, folder, "board")
    assert _calibrate_files(paths, folder / "cal.json") == 0
    return folder / "cal.json"


def test_mock_intrinsics_print_estimate_beside_truth_and_write(capsys, tmp_path: Path) -> None:
    out_file = tmp_path / "left.json"
    status, out, err = _calibrate(capsys, "intrinsics", "--mock", "--seed", "1", "-o", out_file)
    assert status == 0 and err == ""
    assert "truth" in out and f"written {out_file}" in out
    cal = load_calibration(out_file, kinds=("intrinsics",))
    assert abs(cal.intrinsics.fx - 200.0) < 2.0 and cal.views >= 18
    assert cal.created["by"] == "gazeloop calibrate intrinsics" and "seed 1" in cal.created["source"]


@pytest.mark.parametrize(
    ("kind", "expect"),
    [
        ("stereo", "baseline length error"),
        ("hand-eye", "T_head<-cam (X_head = R X_cam + t)"),
        ("pivot", "tip in tool (mm)"),
    ],
)
def test_every_kind_runs_on_the_mock(capsys, kind: str, expect: str) -> None:
    status, out, err = _calibrate(capsys, kind, "--mock", "--views", "10")
    assert status == 0, err
    assert expect in out and "truth" in out and "error" in out and "not written (no -o)" in out


def test_real_files_intrinsics_then_hand_eye(capsys, tmp_path: Path, left_cal: Path) -> None:
    cal = load_calibration(left_cal)
    assert abs(cal.intrinsics.fx - 200.0) < 2.0 and abs(cal.intrinsics.cx - 63.5) < 1.5
    rendered = hand_eye_views(LEFT, count=12, seed=2)
    paths = _save(rendered.images, tmp_path, "sweep")
    angles = tmp_path / "angles.csv"
    angles.write_text("pan,tilt\n" + "".join(f"{p!r},{t!r}\n" for p, t in rendered.angles_rad))
    out_file = tmp_path / "hand_eye.json"
    status, _, err = _calibrate(
        capsys,
        "hand-eye",
        "--images",
        *paths,
        "--angles",
        angles,
        "--cal",
        left_cal,
        "--board",
        "6x5",
        "--square-m",
        "0.01",
        "-o",
        out_file,
    )
    assert status == 0, err
    hand_eye = load_calibration(out_file, kinds=("hand-eye",))
    assert np.linalg.norm(hand_eye.hand_eye.translation) < 0.004  # the mock's camera is on the head's axes
    assert hand_eye.intrinsics == cal.intrinsics  # one file per camera carries everything


def test_real_files_stereo(capsys, tmp_path: Path, left_cal: Path) -> None:
    right_folder = tmp_path / "right"
    right_paths = _save(intrinsics_views(RIGHT, count=16, seed=4).images, right_folder, "board")
    assert _calibrate_files(right_paths, tmp_path / "right.json") == 0
    rendered = stereo_views(RIG, count=10, seed=3)
    left = _save(rendered.images[0], tmp_path / "pairs", "l")
    right = _save(rendered.images[1], tmp_path / "pairs", "r")
    (p1, t1), (p2, t2) = rendered.head_angles_rad
    status, _, err = _calibrate(
        capsys,
        "stereo",
        "--left",
        *left,
        "--right",
        *right,
        "--left-cal",
        left_cal,
        "--right-cal",
        tmp_path / "right.json",
        "--board",
        "6x5",
        "--square-m",
        "0.01",
        "--head-angles",
        p1,
        t1,
        p2,
        t2,
        "-o",
        tmp_path / "stereo.json",
    )
    assert status == 0, err
    stereo = load_calibration(tmp_path / "stereo.json", kinds=("stereo",))
    assert np.linalg.norm(stereo.stereo.translation - rendered.stereo.translation) < 0.004
    assert stereo.head_angles_rad == rendered.head_angles_rad


def test_real_files_pivot(capsys, tmp_path: Path) -> None:
    rendered = pivot_views(LEFT, count=10, seed=1)
    k = rendered.intrinsics.matrix()
    poses = [board_pose(MOCK_BOARD.detect(i), k, np.zeros(5))[0] for i in rendered.images]
    poses_file = tmp_path / "poses.json"
    poses_file.write_text(
        json.dumps([{"R": p.rotation.tolist(), "t": p.translation.tolist()} for p in poses])
    )
    status, _, err = _calibrate(capsys, "pivot", "--poses", poses_file, "-o", tmp_path / "pivot.json")
    assert status == 0, err
    pivot = load_calibration(tmp_path / "pivot.json").pivot
    assert np.linalg.norm(pivot.tip_tool_m - rendered.tip_tool_m) < 0.0015


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["intrinsics", "--mock", "--views", "5"],
            "gazeloop: refused: 5 views, need >= 8 (target found in 5 of 5 images)",
        ),
        (
            ["intrinsics", "--mock", "--views", "10", "--max-rms-px", "0.01"],
            "gazeloop: refused: RMS reprojection error",
        ),
        (
            ["hand-eye", "--mock", "--views", "4", "--cal", "{left_cal}"],
            "gazeloop: refused: 4 poses, need >= 5",
        ),
        (["pivot", "--mock", "--views", "5"], "gazeloop: refused: 5 poses, need >= 6"),
    ],
)
def test_refusals_exit_1_with_one_line(capsys, left_cal: Path, args: list[str], message: str) -> None:
    status, _, err = _calibrate(capsys, *(a.format(left_cal=left_cal) for a in args))
    assert status == 1
    assert err.startswith(message) and err.count("\n") == 1


def test_limits_can_be_lowered(capsys) -> None:
    status, _, err = _calibrate(capsys, "intrinsics", "--mock", "--views", "5", "--min-views", "5")
    assert status == 0, err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["intrinsics", "{tmp}/none.png", "--board", "6x5", "--square-m", "0.01", "-o", "{tmp}/c.json"],
            "none.png: no such image file",
        ),
        (
            ["intrinsics", "{tmp}/text.png", "--board", "6x5", "--square-m", "0.01", "-o", "{tmp}/c.json"],
            "text.png: not an image OpenCV can read",
        ),
        (["intrinsics", "{tmp}/text.png", "--board", "6x5", "--square-m", "0.01"], "-o FILE is required"),
        (
            ["intrinsics", "{tmp}/text.png", "-o", "{tmp}/c.json"],
            "give the target: --board COLSxROWS --square-m M",
        ),
        (["intrinsics", "--mock", "--board", "6by5"], "--board '6by5': expected COLSxROWS"),
        (["intrinsics", "--mock", "{tmp}/text.png"], "--mock renders its own views"),
        (["intrinsics"], "give input files, or --mock"),
        (["intrinsics", "--mock", "--view", "middle"], "the rig has no view 'middle' (left, right)"),
        (
            ["stereo", "--mock", "--board", "6x6"],
            "checkerboard 6x6 @ 0.01 m looks the same after a half turn",
        ),
        (
            ["stereo", "--mock", "--left-cal", "{tmp}/text.png"],
            "text.png: not a calibration file (invalid JSON",
        ),
        (["hand-eye", "--mock", "--cal", "{tmp}/missing.json"], "missing.json: no such calibration file"),
        (
            ["pivot", "--poses", "{tmp}/text.png", "-o", "{tmp}/p.json"],
            "text.png: not a poses file (invalid JSON at line 1",
        ),
        (
            ["pivot", "--poses", "{tmp}/deep.json", "-o", "{tmp}/p.json"],
            "deep.json: not a poses file (JSON nested deeper than 32 levels)",
        ),
        (["pivot", "--poses", "{tmp}/fifo", "-o", "{tmp}/p.json"], "fifo: a FIFO, not a poses file"),
        (["pivot", "--poses", "/dev/zero", "-o", "{tmp}/p.json"], "/dev/zero: a character device"),
        (
            ["hand-eye", "--mock", "--cal", "{tmp}/deep.json"],
            "deep.json: not a calibration file (JSON nested deeper than 32 levels)",
        ),
        (["intrinsics", "--mock", "--charuco", "5x4"], "--charuco needs --square-m and --marker-m"),
    ],
)
def test_bad_input_exits_2_with_one_line(capsys, tmp_path: Path, args: list[str], message: str) -> None:
    (tmp_path / "text.png").write_text("not an image")
    (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    os.mkfifo(tmp_path / "fifo")
    status, _, err = _calibrate(capsys, *(a.format(tmp=tmp_path) for a in args))
    assert status == 2
    assert err.startswith("gazeloop: error: ") and message in err and err.count("\n") == 1


def test_hand_eye_files_must_agree(capsys, tmp_path: Path, left_cal: Path) -> None:
    paths = _save(hand_eye_views(LEFT, count=6, seed=0).images, tmp_path, "sweep")
    angles = tmp_path / "angles.csv"
    angles.write_text("0.0,0.0\n0.1,x\n")
    common = ["--cal", str(left_cal), "--board", "6x5", "--square-m", "0.01", "-o", str(tmp_path / "h.json")]
    status, _, err = _calibrate(capsys, "hand-eye", "--images", *paths, "--angles", angles, *common)
    assert status == 2 and "angles.csv:2: expected 'pan,tilt' in rad, got '0.1,x'" in err
    angles.write_text("0.0,0.0\n0.1,0.1\n")
    status, _, err = _calibrate(capsys, "hand-eye", "--images", *paths, "--angles", angles, *common)
    assert status == 2 and "angles.csv: 2 rows for 6 images" in err


def test_a_subprocess_sees_no_traceback(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "runtime.calibration.cli",
            "calibrate",
            "pivot",
            "--poses",
            str(tmp_path / "no.json"),
            "-o",
            str(tmp_path / "p.json"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"gazeloop: error: {tmp_path / 'no.json'}: no such poses file"
    assert "Traceback" not in proc.stderr
    usage = subprocess.run(
        [sys.executable, "-m", "runtime.calibration.cli", "calibrate", "intrinsics", "--seed", "-3"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert usage.returncode == 2 and "must be >= 0" in usage.stderr and "Traceback" not in usage.stderr
