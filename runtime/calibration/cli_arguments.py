"""The arguments of ``gazeloop calibrate`` (``add_calibrate_parser``), apart from the commands.

Defining the parser imports no OpenCV: every ``gazeloop`` command builds the whole parser
(each subcommand's ``--help`` included) before it runs one command, and the commands
themselves (``runtime.calibration.cli``) load OpenCV only when ``calibrate`` runs.  So the
distortion models' names live here too; ``intrinsics`` builds its OpenCV flags from them.
"""

from __future__ import annotations

import argparse
from typing import Any

from runtime.calibration.distortion import DEFAULT_DISTORTION, DISTORTION_MODEL_NAMES
from runtime.calibration.quality import MAX_PIVOT_RESIDUAL_M, MAX_RMS_PX
from runtime.cli_types import finite_float, output_file, positive_float, positive_int, seed


def _common_options() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-o", "--output", metavar="FILE", type=output_file, help="write the calibration file here"
    )
    common.add_argument("--mock", action="store_true", help="render the views through the mock rig's cameras")
    common.add_argument("--seed", type=seed, default=0, help="seed of the mock's poses and noise (0)")
    common.add_argument("--views", type=positive_int, metavar="N", help="views the mock renders")
    common.add_argument("--min-views", type=positive_int, metavar="N", help="refuse fewer views (per kind)")
    common.add_argument(
        "--max-rms-px",
        type=positive_float,
        default=MAX_RMS_PX,
        metavar="PX",
        help=f"refuse a higher RMS reprojection error ({MAX_RMS_PX:g})",
    )
    return common


def _target_options() -> argparse.ArgumentParser:
    target = argparse.ArgumentParser(add_help=False)
    target.add_argument("--board", metavar="COLSxROWS", help="checkerboard inner corners, e.g. 6x5")
    target.add_argument("--charuco", metavar="SXxSY", help="ChArUco board squares, e.g. 5x7")
    target.add_argument("--square-m", type=positive_float, metavar="M", help="square side, m")
    target.add_argument("--marker-m", type=positive_float, metavar="M", help="ChArUco marker side, m")
    target.add_argument("--dictionary", default="DICT_4X4_50", help="ChArUco dictionary (DICT_4X4_50)")
    return target


def _view_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--view", default="left", help="the mock rig's view to calibrate (left)")


def add_calibrate_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``calibrate`` and its four subcommands to ``subparsers`` (an ``add_subparsers()`` result)."""
    calibrate = subparsers.add_parser(
        "calibrate",
        help="calibrate intrinsics, stereo, hand-eye or a pivot (see --help)",
        description="Calibrate a camera's intrinsics, the two cameras' relative pose, a camera's"
        " mount on its head or a tracked tool's tip, and write a versioned calibration file.",
    )
    kinds = calibrate.add_subparsers(dest="calibration", required=True, metavar="KIND")
    common, target = _common_options(), _target_options()

    intrinsics = kinds.add_parser("intrinsics", parents=[common, target], help="one camera's intrinsics")
    intrinsics.add_argument("images", nargs="*", metavar="IMAGE", help="views of the board")
    intrinsics.add_argument(
        "--distortion",
        choices=DISTORTION_MODEL_NAMES,
        default=DEFAULT_DISTORTION,
        help=f"distortion terms to fit ({DEFAULT_DISTORTION})",
    )
    _view_option(intrinsics)

    stereo = kinds.add_parser("stereo", parents=[common, target], help="camera 2's pose from camera 1")
    stereo.add_argument("--left", nargs="+", default=[], metavar="IMAGE", help="camera 1's images")
    stereo.add_argument("--right", nargs="+", default=[], metavar="IMAGE", help="camera 2's, same order")
    stereo.add_argument("--left-cal", metavar="FILE", help="camera 1's intrinsics calibration")
    stereo.add_argument("--right-cal", metavar="FILE", help="camera 2's intrinsics calibration")
    stereo.add_argument(
        "--head-angles",
        nargs=4,
        type=finite_float,
        metavar=("PAN1", "TILT1", "PAN2", "TILT2"),
        help="the heads' angles (rad) while the images were taken, recorded in the file",
    )

    hand_eye = kinds.add_parser("hand-eye", parents=[common, target], help="a camera's pose on its head")
    hand_eye.add_argument("--images", nargs="+", default=[], metavar="IMAGE", help="views of a still board")
    hand_eye.add_argument(
        "--angles", metavar="CSV", help="pan,tilt (rad, encoder angles) of the head per image"
    )
    hand_eye.add_argument("--cal", metavar="FILE", help="the camera's intrinsics calibration")
    _view_option(hand_eye)

    pivot = kinds.add_parser(
        "pivot", parents=[common, target], help="a tracked tool's tip, turned about it in a fixed divot"
    )
    pivot.add_argument("--poses", metavar="JSON", help='tool poses: [{"R": 3x3, "t": [x, y, z]}, ...], m')
    pivot.add_argument(
        "--max-residual-m",
        type=positive_float,
        default=MAX_PIVOT_RESIDUAL_M,
        metavar="M",
        help=f"refuse a higher RMS tip residual ({MAX_PIVOT_RESIDUAL_M:g} m)",
    )
    pivot.add_argument("--cal", metavar="FILE", help="mock only: intrinsics to measure the poses with")
    _view_option(pivot)
    return calibrate
