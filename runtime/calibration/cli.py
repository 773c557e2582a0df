"""``gazeloop calibrate``: intrinsics, stereo, hand-eye and pivot, from real data or the mock rig.

    gazeloop calibrate intrinsics IMAGE... --board 6x5 --square-m 0.01 [--distortion k1k2] -o CAL.json
    gazeloop calibrate stereo --left IMAGE... --right IMAGE... --left-cal A.json --right-cal B.json
                              [--head-angles PAN1 TILT1 PAN2 TILT2] -o STEREO.json
    gazeloop calibrate hand-eye --images IMAGE... --angles ANGLES.csv --cal A.json -o HAND_EYE.json
    gazeloop calibrate pivot --poses POSES.json -o PIVOT.json

ChArUco boards instead of ``--board``: ``--charuco 5x7 --square-m S --marker-m M
[--dictionary DICT_4X4_50]``.  With ``--mock [--view left|right] [--seed N]
[--views N]`` a command renders its views through the mock rig's cameras
(``runtime.config.mock_rig``) and prints the estimate beside the truth;
``-o`` is then optional.  ``--min-views`` and ``--max-rms-px`` (pivot:
``--max-residual-m``) override the refusal limits of ``quality``.

Exit status: 0 the calibration was computed (and written, given ``-o``); 1
it was refused (too few views, too high an error: one line says why); 2 bad
input (files, options).  Errors are one line on stderr, never a traceback.

The arguments are defined in ``cli_arguments``, which loads no OpenCV: the commands here do.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import replace
from datetime import UTC, datetime
from typing import Any

import cv2
import numpy as np

from drivers.errors import ConfigurationError
from drivers.geometry import CameraIntrinsics, Pose
from runtime.calibration import mock_views
from runtime.calibration.board_pose import board_pose
from runtime.calibration.calibration_file import Calibration, load_calibration, write_calibration
from runtime.calibration.cli_arguments import add_calibrate_parser
from runtime.calibration.hand_eye import calibrate_hand_eye
from runtime.calibration.inputs import read_angles, read_images, read_poses
from runtime.calibration.intrinsics import calibrate_intrinsics
from runtime.calibration.pivot import calibrate_pivot
from runtime.calibration.quality import MAX_PIVOT_RESIDUAL_M, CalibrationRejected, QualityLimits
from runtime.calibration.stereo import calibrate_stereo
from runtime.calibration.targets import CharucoTarget, Checkerboard, Target, parse_size, require_oriented
from runtime.config import mock_rig
from runtime.exit_status import EXIT_BAD_INPUT, EXIT_OK
from runtime.exit_status import EXIT_FAILED as EXIT_REFUSED

# Views the mock renders when --views is not given, per command.
MOCK_VIEWS = {"intrinsics": 20, "stereo": 15, "hand-eye": 20, "pivot": 12}
# Views of each camera's own intrinsics calibration when a mock stereo or hand-eye run has no file.
MOCK_INTRINSICS_VIEWS = 20
_CAMERA_KINDS = ("intrinsics", "hand-eye")


# ---- shared steps -------------------------------------------------------------------------------


def _target(args: argparse.Namespace) -> Target:
    if args.board and args.charuco:
        raise ConfigurationError("give --board or --charuco, not both")
    if args.charuco:
        squares_x, squares_y = parse_size(args.charuco, "--charuco")
        if args.square_m is None or args.marker_m is None:
            raise ConfigurationError("--charuco needs --square-m and --marker-m")
        return CharucoTarget(squares_x, squares_y, args.square_m, args.marker_m, args.dictionary)
    if not args.mock and (args.board is None or args.square_m is None):
        raise ConfigurationError("give the target: --board COLSxROWS --square-m M (or --charuco ...)")
    mock = mock_views.MOCK_BOARD
    cols, rows = (mock.cols, mock.rows) if args.board is None else parse_size(args.board, "--board")
    return Checkerboard(cols, rows, args.square_m or mock.square_m)


def _check_mode(args: argparse.Namespace, inputs: Sequence[Any]) -> None:
    """Either ``--mock`` or real inputs (then ``-o`` too)."""
    given = any(inputs)
    if args.mock and given:
        raise ConfigurationError("--mock renders its own views: give no input files with it")
    if not args.mock and not given:
        raise ConfigurationError("give input files, or --mock")
    if not args.mock and not args.output:
        raise ConfigurationError("-o FILE is required: where to write the calibration")


def _limits(args: argparse.Namespace) -> QualityLimits:
    return QualityLimits(
        min_views=args.min_views,
        max_rms_px=args.max_rms_px,
        max_residual_m=getattr(args, "max_residual_m", MAX_PIVOT_RESIDUAL_M),
    )


def _views(args: argparse.Namespace) -> int:
    return args.views if args.views is not None else MOCK_VIEWS[args.calibration]


def _finish(args: argparse.Namespace, cal: Calibration, source: str) -> int:
    cal = replace(
        cal,
        created={
            "utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "by": f"gazeloop calibrate {args.calibration}",
            "source": source,
        },
    )
    if args.output:
        write_calibration(args.output, cal)
        print(f"written {args.output}")
    else:
        print("not written (no -o)")
    return EXIT_OK


def _source(paths: Sequence[str]) -> str:
    return f"{len(paths)} images ({paths[0]} .. {paths[-1]})" if len(paths) > 1 else f"1 image ({paths[0]})"


def _print_camera(cal: Calibration, truth: CameraIntrinsics | None = None) -> None:
    k = cal.intrinsics
    sigma = cal.intrinsics_sigma or {}
    print(f"views used        {cal.views}")
    print(f"RMS reprojection  {cal.rms_reprojection_px:.3f} px")
    header = "              estimate" + ("      truth     error" if truth is not None else "") + "   1 sigma"
    print(header)
    for name in ("fx", "fy", "cx", "cy"):
        value = getattr(k, name)
        row = f"  {name:<10} {value:10.3f}"
        if truth is not None:
            row += f" {getattr(truth, name):10.3f} {value - getattr(truth, name):+9.3f}"
        row += f" {sigma[name]:9.3f}" if name in sigma else ""
        print(row)
    names = ("k1", "k2", "p1", "p2", "k3")
    print(
        "  distortion " + "  ".join(f"{n} {c:.4g}" for n, c in zip(names, cal.distortion or (), strict=False))
    )


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (deg) of the rotation taking ``b`` to ``a``."""
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(a @ b.T)[0])))


def _vector(values: np.ndarray) -> str:
    return "[" + " ".join(f"{v:9.3f}" for v in np.ravel(values)) + "]"


def _print_pose(label: str, estimate: Pose, truth: Pose | None) -> None:
    """A pose as its Rodrigues vector (deg) and translation (mm), with the truth and the errors if known."""
    rows = [("estimate", estimate)] + ([("truth", truth)] if truth is not None else [])
    print(label)
    print(f"{'':13}{'rotation vector (deg)':<33}translation (mm)")
    for name, pose in rows:
        rvec = np.degrees(cv2.Rodrigues(pose.rotation)[0])
        print(f"  {name:<10} {_vector(rvec)}  {_vector(pose.translation * 1e3)}")
    if truth is not None:
        error_mm = np.linalg.norm(estimate.translation - truth.translation) * 1e3
        print(
            f"error: rotation {_angle_deg(estimate.rotation, truth.rotation):.3f} deg,"
            f" translation {error_mm:.3f} mm"
        )


def _mock_camera(
    args: argparse.Namespace, view_name: str, target: Target, cal_path: str | None
) -> Calibration:
    """A camera's intrinsics for a mock run: from ``cal_path``, else calibrated from its own mock views."""
    if cal_path:
        return load_calibration(cal_path, _CAMERA_KINDS)
    view = mock_views.mock_view(mock_rig(), view_name)
    rendered = mock_views.intrinsics_views(view, count=MOCK_INTRINSICS_VIEWS, seed=args.seed, target=target)
    cal = calibrate_intrinsics([target.detect(i) for i in rendered.images], _size(rendered.intrinsics))
    k = cal.intrinsics
    print(
        f"{view_name} intrinsics from {cal.views} mock views: fx {k.fx:.2f} fy {k.fy:.2f}"
        f" cx {k.cx:.2f} cy {k.cy:.2f} (RMS {cal.rms_reprojection_px:.3f} px)"
    )
    return cal


def _size(intrinsics: CameraIntrinsics) -> tuple[int, int]:
    return int(intrinsics.width), int(intrinsics.height)


def _check_size(images: Sequence[np.ndarray], cal: Calibration, what: str) -> None:
    h, w = images[0].shape[:2]
    k = cal.intrinsics
    if k is not None and (w, h) != (k.width, k.height):
        raise ConfigurationError(
            f"{what} images are {w}x{h} px, but their calibration is {k.width}x{k.height} px"
        )


# ---- the four commands ------------------------------------------------------------------------


def _cmd_intrinsics(args: argparse.Namespace, limits: QualityLimits) -> int:
    _check_mode(args, args.images)
    target = _target(args)
    if args.mock:
        view = mock_views.mock_view(mock_rig(), args.view)
        rendered = mock_views.intrinsics_views(view, count=_views(args), seed=args.seed, target=target)
        images, truth = rendered.images, rendered.intrinsics
        source = f"mock rig view {args.view}, seed {args.seed}, {len(images)} views of {target.name}"
        print(f"calibrate intrinsics --mock: {source}, {truth.width}x{truth.height} px")
    else:
        images, truth, source = read_images(args.images), None, _source(args.images)
    detections = [target.detect(i) for i in images]
    h, w = images[0].shape[:2]
    cal = calibrate_intrinsics(detections, (w, h), distortion=args.distortion, limits=limits)
    print(f"target found in   {sum(d is not None for d in detections)} of {len(images)} images")
    _print_camera(cal, truth)
    return _finish(args, cal, source)


def _cmd_stereo(args: argparse.Namespace, limits: QualityLimits) -> int:
    _check_mode(args, [*args.left, *args.right])
    target = _target(args)
    require_oriented(target, "stereo")
    head_angles = None
    if args.head_angles is not None:
        a = args.head_angles
        head_angles = ((a[0], a[1]), (a[2], a[3]))
    if args.mock:
        rig = mock_rig()
        cameras = [
            _mock_camera(args, v.name, target, path)
            for v, path in zip(rig.view, (args.left_cal, args.right_cal), strict=True)
        ]
        rendered = mock_views.stereo_views(rig, count=_views(args), seed=args.seed, target=target)
        left, right = rendered.images
        truth, head_angles = rendered.stereo, rendered.head_angles_rad
        source = f"mock rig, seed {args.seed}, {len(left)} pairs of {target.name}"
        print(f"calibrate stereo --mock: {source}, heads fixating {mock_views.STEREO_FIXATION_M:g} m ahead")
    else:
        if len(args.left) != len(args.right):
            raise ConfigurationError(f"{len(args.left)} --left images but {len(args.right)} --right images")
        if not (args.left_cal and args.right_cal):
            raise ConfigurationError("--left-cal and --right-cal are required (each camera's intrinsics)")
        cameras = [load_calibration(p, _CAMERA_KINDS) for p in (args.left_cal, args.right_cal)]
        left, right = read_images(args.left), read_images(args.right)
        _check_size(left, cameras[0], "--left")
        _check_size(right, cameras[1], "--right")
        truth, source = None, f"{len(left)} pairs ({args.left[0]}, {args.right[0]} ..)"
    pairs = [(target.detect(a), target.detect(b)) for a, b in zip(left, right, strict=True)]
    cal = calibrate_stereo(pairs, cameras[0], cameras[1], head_angles_rad=head_angles, limits=limits)
    print(f"pairs used        {cal.views} of {len(pairs)}")
    print(f"RMS reprojection  {cal.rms_reprojection_px:.3f} px")
    _print_pose("camera 2 from camera 1 (X2 = R X1 + t)", cal.stereo, truth)
    if truth is not None:
        baseline = np.linalg.norm(cal.stereo.translation) - np.linalg.norm(truth.translation)
        print(f"baseline length error {baseline * 1e3:+.3f} mm")
    return _finish(args, cal, source)


def _cmd_hand_eye(args: argparse.Namespace, limits: QualityLimits) -> int:
    _check_mode(args, [*args.images, args.angles])
    target = _target(args)
    require_oriented(target, "hand-eye")
    if args.mock:
        view = mock_views.mock_view(mock_rig(), args.view)
        camera = _mock_camera(args, args.view, target, args.cal)
        rendered = mock_views.hand_eye_views(view, count=_views(args), seed=args.seed, target=target)
        images, angles, truth = rendered.images, rendered.angles_rad, rendered.hand_eye
        source = f"mock rig view {args.view}, seed {args.seed}, {len(images)} head poses"
        print(f"calibrate hand-eye --mock: {source}, a still {target.name}")
    else:
        if not (args.images and args.angles and args.cal):
            raise ConfigurationError("hand-eye needs --images, --angles and --cal")
        camera = load_calibration(args.cal, _CAMERA_KINDS)
        images, angles, truth = read_images(args.images), read_angles(args.angles), None
        if len(angles) != len(images):
            raise ConfigurationError(f"{args.angles}: {len(angles)} rows for {len(images)} images")
        _check_size(images, camera, "--images")
        source = _source(args.images)
    cal = calibrate_hand_eye([target.detect(i) for i in images], angles, camera, limits=limits)
    print(f"poses used        {cal.views} of {len(images)}")
    print(f"RMS reprojection  {cal.rms_reprojection_px:.3f} px (the whole head model)")
    print(
        f"sweep             pan {cal.motion_spread_rad[0]:.3f} rad, tilt {cal.motion_spread_rad[1]:.3f} rad"
    )
    _print_pose("T_head<-cam (X_head = R X_cam + t)", cal.hand_eye, truth)
    return _finish(args, cal, source)


def _cmd_pivot(args: argparse.Namespace, limits: QualityLimits) -> int:
    _check_mode(args, [args.poses])
    if args.mock:
        target = _target(args)
        require_oriented(target, "a tracked tool")
        view = mock_views.mock_view(mock_rig(), args.view)
        camera = load_calibration(args.cal, _CAMERA_KINDS) if args.cal else None
        rendered = mock_views.pivot_views(view, count=_views(args), seed=args.seed, target=target)
        k = rendered.intrinsics.matrix() if camera is None else camera.camera_matrix()
        d = np.zeros(5) if camera is None else camera.distortion_array()
        fitted = [
            board_pose(det, k, d) for det in (target.detect(i) for i in rendered.images) if det is not None
        ]
        poses = [f[0] for f in fitted if f is not None]
        print(
            f"calibrate pivot --mock: the board on a stylus seen by view {args.view}; "
            f"{len(poses)} of {len(rendered.images)} poses measured by solvePnP"
        )
        truth = (rendered.tip_tool_m, rendered.pivot_camera_m)
        source = f"mock rig view {args.view}, seed {args.seed}, {len(poses)} tool poses"
    else:
        poses, truth, source = read_poses(args.poses), None, f"{args.poses}"
    cal = calibrate_pivot(poses, limits=limits)
    p = cal.pivot
    print(f"poses used        {cal.views}")
    print(f"tip residual      {p.residual_rms_m * 1e3:.3f} mm RMS, condition {p.condition:.3f}")
    for label, estimate, index in (
        ("tip in tool (mm)  ", p.tip_tool_m, 0),
        ("pivot point (mm)  ", p.pivot_world_m, 1),
    ):
        row = f"{label}{_vector(estimate * 1e3)}"
        if truth is not None:
            error = np.linalg.norm(estimate - truth[index]) * 1e3
            row += f"  truth {_vector(truth[index] * 1e3)}  error {error:.3f} mm"
        print(row)
    return _finish(args, cal, source)


_COMMANDS = {
    "intrinsics": _cmd_intrinsics,
    "stereo": _cmd_stereo,
    "hand-eye": _cmd_hand_eye,
    "pivot": _cmd_pivot,
}


def run_calibrate(args: argparse.Namespace) -> int:
    """Run the parsed ``calibrate`` command; returns the exit status (see module doc)."""
    try:
        return _COMMANDS[args.calibration](args, _limits(args))
    except CalibrationRejected as err:
        print(f"gazeloop: {err}", file=sys.stderr)
        return EXIT_REFUSED
    except ConfigurationError as err:
        print(f"gazeloop: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m runtime.calibration.cli calibrate ...``: the command before it is in ``gazeloop``."""
    parser = argparse.ArgumentParser(prog="gazeloop")
    add_calibrate_parser(parser.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    return run_calibrate(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
