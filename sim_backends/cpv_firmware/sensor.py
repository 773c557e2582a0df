"""The simulated board's sensor: the frame the chip sees at an exposure, and what its windows make of it.

``Sensor`` renders the mock rig's scene (``Scene``) with ``FrameRenderer``, from a fixed camera (aimed at
the target's position at scene time 0) or through a ``Viewpoint`` (a moving head), adds ``BoardNoise``
pixel flips and thresholds: the binary frame ``S`` (0/1, height x width).  Its noise also gives each
frame's exposure jitter.  ``window_fields`` runs the chip's per-window self-windowing
(``drivers.cpv_chip.WindowTracker``, with each window's 3D mask from ``WindowMasks``) on one frame and
returns the FEATURE_FRAME window fields.

Nothing here reads a clock or knows the protocol's states: the device passes the times in (scene time,
and the exposure on the transport's clock for a ``Viewpoint``) and queues what comes out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.cpv_chip import WindowTracker
from drivers.geometry import CameraIntrinsics, HeadMount, camera_pose, look_at_angles
from drivers.types import EpipolarMask
from firmware_protocol import SelfWindowMode
from sim_backends.noise import BoardNoise
from sim_backends.render import FrameRenderer, ray_basis, sphere_shape
from sim_backends.scene import Scene
from sim_backends.settings import SimSettings

Viewpoint = Callable[[float], tuple[float, NDArray[np.float64]]]
"""A frame's exposure time on the transport's clock (s) -> ``(scene time s, ray basis [R K^-1 | t])``."""


class Sensor:
    """The camera and front end of one board: ``sense`` gives the binary frame at an exposure.

    ``settings`` (validated; ``settings.board`` gives grey levels, ``settings.noise`` the pixel flips
    and exposure jitter), ``seed`` and ``view`` (name the noise streams), ``intrinsics``, ``mount``
    (the fixed camera, aimed at the target's position at scene time 0), ``viewpoint`` (replaces the
    fixed camera when given).  ``image`` is the grey frame of the last ``sense``, drawn in place.
    """

    def __init__(
        self,
        settings: SimSettings,
        seed: int,
        view: str,
        intrinsics: CameraIntrinsics,
        mount: HeadMount,
        viewpoint: Viewpoint | None,
    ) -> None:
        board = settings.board
        self._viewpoint = viewpoint
        self.scene = Scene(settings, seed)
        pan, tilt = look_at_angles(mount, self.scene.target_centre(0.0))
        self.camera = camera_pose(mount, pan, tilt)
        self._rays = ray_basis(intrinsics.inverse_matrix(), self.camera)
        self.renderer = FrameRenderer(intrinsics, board.target_level, board.background_level)
        self.noise = BoardNoise(
            settings.noise, board, seed, view, pixels=intrinsics.width * intrinsics.height
        )
        self.image = np.empty((intrinsics.height, intrinsics.width), dtype=np.uint8)

    def sense(self, scene_time_s: float, exposure_host_s: float, threshold: int) -> NDArray[np.uint8]:
        """The binary frame at an exposure: render, noise, threshold.

        The fixed camera sees the scene at ``scene_time_s``; a ``viewpoint`` is asked with
        ``exposure_host_s`` and says the scene time itself.
        """
        if self._viewpoint is None:
            t, rays = scene_time_s, self._rays
        else:
            t, rays = self._viewpoint(exposure_host_s)
        objects = [self.scene.target_shape(t)]
        obstacle = self.scene.obstacle_at(t)
        if obstacle is not None:
            objects.append((obstacle[0], sphere_shape(obstacle[1])))
        image = self.renderer.render_rays(rays, objects, self.image)
        self.noise.flip_pixels(image)
        return np.greater_equal(image, threshold).view(np.uint8)


@dataclass
class WindowMasks:
    """The 3D masks of one window: the one in force, and those received but not yet due."""

    in_force: EpipolarMask | None = None
    epipole: tuple[float, float] | None = None
    pending: list[tuple[int, EpipolarMask]] = field(
        default_factory=list
    )  # (applies_from_frame, wedge), by receipt

    def for_frame(self, frame_id: int) -> EpipolarMask | None:
        """The mask for ``frame_id``: the newest received one that is due replaces every older one."""
        due = [i for i, (first, _) in enumerate(self.pending) if first <= frame_id]
        if due:
            last = due[-1]
            self.in_force = self.pending[last][1]
            self.epipole = self.in_force.epipole
            del self.pending[: last + 1]
        return self.in_force


def window_fields(
    trackers: Sequence[WindowTracker], masks: Sequence[WindowMasks], binary: NDArray[np.uint8], frame_id: int
) -> list[dict[str, Any]]:
    """Each window's FEATURE_FRAME fields for frame ``frame_id`` (advances the trackers' self-windows)."""
    windows = []
    for tracker, window_masks in zip(trackers, masks, strict=True):
        wedge = window_masks.for_frame(frame_id) if tracker.mode == SelfWindowMode.MODE_3D else None
        flags, m, f = tracker.process(binary, wedge, window_masks.epipole)
        windows.append(
            {
                "flags": int(flags),
                "m00": m[0],
                "m10": m[1],
                "m01": m[2],
                "m20": m[3],
                "m11": m[4],
                "m02": m[5],
                "f_max_u": f[0],
                "f_max_v": f[1],
                "f_min_u": f[2],
                "f_min_v": f[3],
            }
        )
    return windows
