"""A simulated board's sensor: the grey frame its camera sees of the scene at a time.

``Sensor`` draws the scene's objects at a time (``Scene``: the target, and the obstacle when the
scenario has one) with ``FrameRenderer`` into one reused buffer, through a camera given as its ray
basis ``[R K^-1 | t]`` (``render.ray_basis``), then flips pixels with ``BoardNoise``.  Both
simulated boards use it: the ``sim://`` board (``sim_backends.devices``) and the simulated firmware
(``sim_backends.cpv_firmware``); what each one's chip then makes of the frame stays with it.
``ray_mount`` gives the mount from which a head's ray basis at any angles is one product.

Nothing here reads a clock: the caller passes the scene time.  A sensor's noise (its pixel flips,
and the exposure jitter and link drops the boards draw from it) is a pure function of the
scene's seed, the view's name and the sequence of calls.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from drivers.geometry import CameraIntrinsics, HeadMount, Pose
from sim_backends.noise import BoardNoise
from sim_backends.render import FrameRenderer, Matrix, sphere_shape
from sim_backends.scene import Scene


def ray_mount(mount: HeadMount, intrinsics: CameraIntrinsics) -> HeadMount:
    """The mount whose ``drivers.geometry.camera_matrix(ray_mount, pan, tilt)[:3]`` is the ray basis
    ``[R K^-1 | t]`` of the camera on ``mount`` with ``intrinsics`` at those head angles."""
    # camera_pose with the hand-eye rotation R_he replaced by R_he K^-1 yields R K^-1 directly:
    # one product fewer per frame, and the head kinematics stay drivers.geometry's alone.
    hand_eye = mount.hand_eye
    return HeadMount(mount.base, Pose(hand_eye.rotation @ intrinsics.inverse_matrix(), hand_eye.translation))


class Sensor:
    """The camera and front end of one view's board: ``frame`` gives the noisy grey frame at a time.

    ``scene`` (its settings give the grey levels, ``board``, and the pixel flips, ``noise``),
    ``intrinsics`` (the frame's size), ``view`` (names the noise streams, with the scene's seed).
    ``noise`` is the board's ``BoardNoise``; ``image`` the buffer every frame is drawn into.
    """

    def __init__(self, scene: Scene, intrinsics: CameraIntrinsics, view: str) -> None:
        settings = scene.settings
        board = settings.board
        self.scene = scene
        self.renderer = FrameRenderer(intrinsics, board.target_level, board.background_level)
        pixels = intrinsics.width * intrinsics.height
        self.noise = BoardNoise(settings.noise, board, scene.seed, view, pixels=pixels)
        self.image = np.empty((intrinsics.height, intrinsics.width), dtype=np.uint8)
        self._sphere_shapes: dict[float, Matrix] = {}  # radius -> Q, for objects_at

    def frame(self, time: float, rays: Matrix) -> NDArray[np.uint8]:
        """The grey frame of the scene at ``time`` through the camera ``rays`` (``[R K^-1 | t]``,
        3 x 4), pixel flips included: ``image``, overwritten by the next call."""
        image = self.renderer.render_rays(rays, self.objects_at(time), self.image)
        self.noise.flip_pixels(image)
        return image

    def objects_at(self, time: float) -> list[tuple[Matrix, Matrix]]:
        """``(centre, Q)`` of every object in the scene at ``time`` (target first); ``Q`` may be a
        shared read-only array."""
        objects = [self.scene.target_shape(time)]
        obstacle = self.scene.obstacle_at(time)
        if obstacle is not None:
            centre, radius = obstacle
            shape = self._sphere_shapes.get(radius)
            if shape is None:  # the obstacle keeps its radius: its Q is built once
                shape = self._sphere_shapes[radius] = sphere_shape(radius)
                shape.flags.writeable = False
            objects.append((centre, shape))
        return objects
