"""Calibration images rendered through the mock rig's own cameras, with their ground truth.

A planar target (``targets``) is rasterised exactly: each pixel is the mean of
``SUPERSAMPLE x SUPERSAMPLE`` samples whose rays are intersected with the
board plane (the homography ``K [r1 r2 t]``, skew included), which is the area
average a real sensor takes, so sub-pixel corner detection works on the
mock's 128 x 128 images.  Grey noise (``NOISE_SIGMA``) is added from a stream
of ``sim_backends.noise.rng_stream``: poses and pixels have separate streams,
so a run is a pure function of its seed.  The lens is the rig's pinhole (the
mock cameras have no distortion).

What works at 128 x 128 px, fx = 200 px (measured, see tests): the default
board ``MOCK_BOARD`` (6 x 5 inner corners, 10 mm squares, a 9 x 8 cm sheet)
filling 50-70 % of the image, tilted 25-35 deg, with the board centre up to
16 % of the width off the image centre.  Smaller boards in the image or
steeper tilts make the corners (6-8 px squares) unreliable; distances and
offsets scale with the camera's ``fx`` and size, so other cameras get the
same image-space design.  A pose that would put the sheet partly outside the
image is drawn again.

Frames: ``board_poses`` are ``T_cam<-board``; the stereo truth is
``X2 = R X1 + t`` (camera 1 = the rig's first view); the hand-eye truth is
the view's ``T_head<-cam`` (identity on the mock rig unless overridden).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.errors import ConfigurationError
from drivers.geometry import CameraIntrinsics, Pose, camera_pose, head_rotation, look_at_angles, relative_pose
from runtime.calibration.targets import Checkerboard, Target
from runtime.config import RigConfig, ViewSettings
from sim_backends.noise import rng_stream

Matrix = NDArray[np.float64]
Image = NDArray[np.uint8]
T = TypeVar("T")

MOCK_BOARD = Checkerboard(6, 5, 0.01)
SUPERSAMPLE = 8  # samples per pixel side
NOISE_SIGMA = 2.0  # grey levels, 1 sigma
BACKGROUND_LEVEL = 90.0  # grey level around the printed sheet
# The intrinsics design, in image terms (see module doc).
SHEET_FILL = (0.5, 0.7)  # sheet width / image width
TILT_DEG = (25.0, 35.0)
ROLL_RAD = 0.4  # +- about the board normal
CENTRE_OFFSET = 0.16  # +- fraction of the image size
# Stereo: both heads fixate a point this far ahead; boards tilt less, both cameras must see them.
STEREO_FIXATION_M = 0.25
STEREO_TILT_DEG = (15.0, 28.0)
# Hand-eye: the board stands this far ahead of the head; pan and tilt sweep +- this much.
HAND_EYE_DISTANCE_M = 0.25
HAND_EYE_SWEEP_RAD = 0.14
# Pivot: the tool is the board; its tip sits this far behind the board centre, the pivot point this
# far ahead of the camera, and the tool wobbles by this much about the tip.
PIVOT_TIP_DEPTH_M = 0.08
PIVOT_DISTANCE_M = 0.31
PIVOT_WOBBLE_DEG = (6.0, 14.0)
_MAX_DRAWS = 200  # pose draws per view before giving up (the design leaves most draws visible)


def mock_view(rig: RigConfig, name: str) -> ViewSettings:
    """The rig's view called ``name``."""
    for view in rig.view:
        if view.name == name:
            return view
    raise ConfigurationError(f"the rig has no view {name!r} ({', '.join(v.name for v in rig.view)})")


def _rotation(vector: Matrix) -> Matrix:
    return cv2.Rodrigues(np.asarray(vector, dtype=np.float64))[0]


def _sheet_corners(target: Target, inset: float = 0.0) -> Matrix:
    x0, x1, y0, y1 = target.extent()
    return np.array(
        [
            [x0 + inset, y0 + inset, 0],
            [x1 - inset, y0 + inset, 0],
            [x1 - inset, y1 - inset, 0],
            [x0 + inset, y1 - inset, 0],
        ]
    )


def target_centre(target: Target) -> Matrix:
    """Centre of the printed sheet, board frame."""
    x0, x1, y0, y1 = target.extent()
    return np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0])


def in_view(intrinsics: CameraIntrinsics, board_in_camera: Pose, target: Target) -> bool:
    """Whether the sheet, less half a square of its white margin, lies inside the image."""
    points = board_in_camera.apply(_sheet_corners(target, 0.5 * target.square_m))
    if np.any(points[:, 2] <= 0.0):
        return False
    uv = (intrinsics.matrix() @ (points / points[:, 2:3]).T).T[:, :2]
    return bool(
        np.all(uv[:, 0] >= 1.0)
        and np.all(uv[:, 0] <= intrinsics.width - 2.0)
        and np.all(uv[:, 1] >= 1.0)
        and np.all(uv[:, 1] <= intrinsics.height - 2.0)
    )


def render_target(
    intrinsics: CameraIntrinsics,
    board_in_camera: Pose,
    target: Target,
    rng: np.random.Generator,
    *,
    noise_sigma: float = NOISE_SIGMA,
    supersample: int = SUPERSAMPLE,
) -> Image:
    """The grey image (height x width, uint8) of ``target`` at ``T_cam<-board``, noise from ``rng``.

    Raises ``ValueError`` if the sheet reaches behind the camera (a pose-design error).
    """
    width, height = intrinsics.width, intrinsics.height
    rotation, translation = board_in_camera
    corners = board_in_camera.apply(_sheet_corners(target))
    if np.any(corners[:, 2] <= 0.0):
        raise ValueError("the target reaches behind the camera")
    homography = intrinsics.matrix() @ np.column_stack([rotation[:, 0], rotation[:, 1], translation])
    uv = (intrinsics.matrix() @ (corners / corners[:, 2:3]).T).T
    u0, u1 = max(0, math.floor(uv[:, 0].min())), min(width - 1, math.ceil(uv[:, 0].max()))
    v0, v1 = max(0, math.floor(uv[:, 1].min())), min(height - 1, math.ceil(uv[:, 1].max()))
    image = np.full((height, width), BACKGROUND_LEVEL)
    if u0 <= u1 and v0 <= v1:
        # Only the sheet's bounding box is supersampled: outside it every sample is background.
        s = supersample
        us = u0 - 0.5 + (np.arange((u1 - u0 + 1) * s) + 0.5) / s
        vs = v0 - 0.5 + (np.arange((v1 - v0 + 1) * s) + 0.5) / s
        inv = np.linalg.inv(homography)
        w = inv[2, 0] * us[None, :] + inv[2, 1] * vs[:, None] + inv[2, 2]
        x = (inv[0, 0] * us[None, :] + inv[0, 1] * vs[:, None] + inv[0, 2]) / w
        y = (inv[1, 0] * us[None, :] + inv[1, 1] * vs[:, None] + inv[1, 2]) / w
        x0, x1, y0, y1 = target.extent()
        on_sheet = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        samples = np.where(on_sheet, target.shade(x, y), BACKGROUND_LEVEL)
        image[v0 : v1 + 1, u0 : u1 + 1] = samples.reshape(v1 - v0 + 1, s, u1 - u0 + 1, s).mean(axis=(1, 3))
    if noise_sigma > 0:
        image += rng.normal(0.0, noise_sigma, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _draw(make_pose: Callable[[], T], accept: Callable[[T], bool], what: str) -> T:
    """The first of up to ``_MAX_DRAWS`` poses from ``make_pose`` that ``accept`` takes."""
    for _ in range(_MAX_DRAWS):
        pose = make_pose()
        if accept(pose):
            return pose
    raise ConfigurationError(f"no {what} pose keeps the target in view: the camera or target is too small")


class IntrinsicsViews(NamedTuple):
    images: list[Image]
    board_poses: list[Pose]  # T_cam<-board
    intrinsics: CameraIntrinsics  # the truth
    target: Target


def intrinsics_views(
    view: ViewSettings,
    *,
    count: int,
    seed: int,
    target: Target = MOCK_BOARD,
    noise_sigma: float = NOISE_SIGMA,
) -> IntrinsicsViews:
    """``count`` views of ``target`` at designed poses in front of ``view``'s camera.

    View ``k`` tilts the board by 25-35 deg about an axis at azimuth ``2 pi k / count``
    (jittered), so every view constrains the focal length from another direction.
    """
    intrinsics = view.camera.intrinsics()
    poses_rng = rng_stream(seed, view.name, "calibration-intrinsics-poses")
    pixels_rng = rng_stream(seed, view.name, "calibration-intrinsics-pixels")
    x0, x1, _, _ = target.extent()
    focal = 0.5 * (intrinsics.fx + intrinsics.fy)
    size = min(intrinsics.width, intrinsics.height)
    centre = target_centre(target)

    def make_pose(k: int) -> Pose:
        azimuth = 2.0 * math.pi * (k + poses_rng.uniform(-0.3, 0.3)) / count
        tilt = math.radians(poses_rng.uniform(*TILT_DEG))
        rotation = _rotation(tilt * np.array([math.cos(azimuth), math.sin(azimuth), 0.0])) @ _rotation(
            np.array([0.0, 0.0, poses_rng.uniform(-ROLL_RAD, ROLL_RAD)])
        )
        z = focal * (x1 - x0) / (poses_rng.uniform(*SHEET_FILL) * size)
        du, dv = poses_rng.uniform(-CENTRE_OFFSET, CENTRE_OFFSET, 2) * size
        offset = np.array([du * z / intrinsics.fx, dv * z / intrinsics.fy, z])
        return Pose(rotation, offset - rotation @ centre)

    poses = [
        _draw(lambda k=k: make_pose(k), lambda p: in_view(intrinsics, p, target), "intrinsics")
        for k in range(count)
    ]
    images = [render_target(intrinsics, p, target, pixels_rng, noise_sigma=noise_sigma) for p in poses]
    return IntrinsicsViews(images, poses, intrinsics, target)


class StereoViews(NamedTuple):
    images: tuple[list[Image], list[Image]]  # camera 1's, camera 2's
    board_poses_rig: list[Pose]  # T_rig<-board
    stereo: Pose  # the truth: X2 = R X1 + t
    head_angles_rad: tuple[tuple[float, float], tuple[float, float]]
    intrinsics: tuple[CameraIntrinsics, CameraIntrinsics]
    target: Target


def stereo_views(
    rig: RigConfig,
    *,
    count: int,
    seed: int,
    target: Target = MOCK_BOARD,
    fixation_m: float = STEREO_FIXATION_M,
    noise_sigma: float = NOISE_SIGMA,
) -> StereoViews:
    """``count`` pairs of views of ``target`` by the rig's two cameras, both heads fixating
    ``(0, 0, fixation_m)`` (rig frame), the board around that point in both fields of view."""
    views = rig.view
    fixation = np.array([0.0, 0.0, fixation_m])
    angles = tuple(look_at_angles(v.mount.mount(), fixation) for v in views)
    cameras = [camera_pose(v.mount.mount(), *a) for v, a in zip(views, angles, strict=True)]
    intrinsics = tuple(v.camera.intrinsics() for v in views)
    poses_rng = rng_stream(seed, "rig", "calibration-stereo-poses")
    pixel_rngs = [rng_stream(seed, v.name, "calibration-stereo-pixels") for v in views]
    centre = target_centre(target)
    lateral = 0.015 * fixation_m / STEREO_FIXATION_M

    def make_pose(k: int) -> Pose:
        azimuth = 2.0 * math.pi * (k + poses_rng.uniform(-0.3, 0.3)) / count
        tilt = math.radians(poses_rng.uniform(*STEREO_TILT_DEG))
        rotation = _rotation(tilt * np.array([math.cos(azimuth), math.sin(azimuth), 0.0])) @ _rotation(
            np.array([0.0, 0.0, poses_rng.uniform(-ROLL_RAD, ROLL_RAD)])
        )
        offset = np.array(
            [*poses_rng.uniform(-lateral, lateral, 2), poses_rng.uniform(-0.1, 0.1) * fixation_m]
        )
        return Pose(rotation, fixation + offset - rotation @ centre)

    def seen_by_both(board: Pose) -> bool:
        return all(
            in_view(k, cam.inverse().compose(board), target)
            for k, cam in zip(intrinsics, cameras, strict=True)
        )

    boards = [_draw(lambda k=k: make_pose(k), seen_by_both, "stereo") for k in range(count)]
    images = tuple(
        [render_target(k, cam.inverse().compose(b), target, rng, noise_sigma=noise_sigma) for b in boards]
        for k, cam, rng in zip(intrinsics, cameras, pixel_rngs, strict=True)
    )
    return StereoViews(
        (images[0], images[1]),
        boards,
        relative_pose(cameras[0], cameras[1]),
        (angles[0], angles[1]),
        (intrinsics[0], intrinsics[1]),
        target,
    )


class HandEyeViews(NamedTuple):
    images: list[Image]
    angles_rad: list[tuple[float, float]]  # (pan, tilt) per image
    hand_eye: Pose  # the truth: T_head<-cam
    board_in_base: Pose  # T_base<-board, fixed
    intrinsics: CameraIntrinsics
    target: Target


def hand_eye_views(
    view: ViewSettings,
    *,
    count: int,
    seed: int,
    target: Target = MOCK_BOARD,
    hand_eye: Pose | None = None,
    noise_sigma: float = NOISE_SIGMA,
) -> HandEyeViews:
    """``count`` views of a board standing still in front of ``view``'s head while pan and tilt sweep.

    ``hand_eye`` replaces the view's own ``T_head<-cam`` (the mock rig's is the
    identity), to test a camera that sits off the head's axes.
    """
    intrinsics = view.camera.intrinsics()
    truth = view.mount.mount().hand_eye if hand_eye is None else hand_eye
    poses_rng = rng_stream(seed, view.name, "calibration-hand-eye-poses")
    pixels_rng = rng_stream(seed, view.name, "calibration-hand-eye-pixels")
    azimuth = poses_rng.uniform(0.0, 2.0 * math.pi)
    tilt = math.radians(poses_rng.uniform(10.0, 20.0))
    board_rotation = _rotation(tilt * np.array([math.cos(azimuth), math.sin(azimuth), 0.0]))
    board = Pose(
        board_rotation, np.array([0.0, 0.0, HAND_EYE_DISTANCE_M]) - board_rotation @ target_centre(target)
    )

    def board_in_camera(angles: tuple[float, float]) -> Pose:
        head = Pose(head_rotation(*angles), np.zeros(3))
        return head.compose(truth).inverse().compose(board)

    def make_angles() -> tuple[float, float]:
        pan, tilt = poses_rng.uniform(-HAND_EYE_SWEEP_RAD, HAND_EYE_SWEEP_RAD, 2)
        return float(pan), float(tilt)

    angles = [
        _draw(make_angles, lambda a: in_view(intrinsics, board_in_camera(a), target), "hand-eye")
        for _ in range(count)
    ]
    images = [
        render_target(intrinsics, board_in_camera(a), target, pixels_rng, noise_sigma=noise_sigma)
        for a in angles
    ]
    return HandEyeViews(images, angles, truth, board, intrinsics, target)


class PivotViews(NamedTuple):
    images: list[Image]
    tool_poses: list[Pose]  # T_cam<-tool (the tool frame is the board frame)
    tip_tool_m: Matrix  # the truth: the tip in the tool frame
    pivot_camera_m: Matrix  # the truth: the fixed tip in the camera frame
    intrinsics: CameraIntrinsics
    target: Target


def pivot_views(
    view: ViewSettings,
    *,
    count: int,
    seed: int,
    target: Target = MOCK_BOARD,
    noise_sigma: float = NOISE_SIGMA,
) -> PivotViews:
    """``count`` views of a tool (the board on a stylus) pivoting about its tip in front of ``view``'s camera.

    The tip is ``PIVOT_TIP_DEPTH_M`` behind the board centre (away from the
    camera) and rests at ``(0, 0, PIVOT_DISTANCE_M)`` in the camera frame; each
    pose tilts the stylus 6-14 deg about an axis across it and turns it about itself.
    """
    intrinsics = view.camera.intrinsics()
    poses_rng = rng_stream(seed, view.name, "calibration-pivot-poses")
    pixels_rng = rng_stream(seed, view.name, "calibration-pivot-pixels")
    tip = target_centre(target) + np.array([0.0, 0.0, PIVOT_TIP_DEPTH_M])
    pivot = np.array([0.0, 0.0, PIVOT_DISTANCE_M])

    def make_pose(k: int) -> Pose:
        azimuth = 2.0 * math.pi * (k + poses_rng.uniform(-0.3, 0.3)) / count
        wobble = math.radians(poses_rng.uniform(*PIVOT_WOBBLE_DEG))
        rotation = _rotation(wobble * np.array([math.cos(azimuth), math.sin(azimuth), 0.0])) @ _rotation(
            np.array([0.0, 0.0, poses_rng.uniform(-ROLL_RAD, ROLL_RAD)])
        )
        return Pose(rotation, pivot - rotation @ tip)

    poses = [
        _draw(lambda k=k: make_pose(k), lambda p: in_view(intrinsics, p, target), "pivot")
        for k in range(count)
    ]
    images = [render_target(intrinsics, p, target, pixels_rng, noise_sigma=noise_sigma) for p in poses]
    return PivotViews(images, poses, tip, pivot, intrinsics, target)
