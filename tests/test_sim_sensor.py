"""The simulated boards' shared sensor: the scene rendered through a camera, then the board's noise."""

from __future__ import annotations

import numpy as np

from drivers.geometry import camera_pose, look_at_angles
from drivers.mock_geometry import MOCK_INTRINSICS, MOCK_MOUNTS
from sim_backends.noise import BoardNoise
from sim_backends.render import FrameRenderer, ray_basis, sphere_shape
from sim_backends.scene import Scene
from sim_backends.sensor import Sensor
from sim_backends.settings import NoiseSettings, ObstacleSettings, SimSettings


def test_a_frame_is_the_target_and_obstacle_rendered_through_the_rays_then_flipped() -> None:
    settings = SimSettings(obstacle=ObstacleSettings(enabled=True), noise=NoiseSettings(pixel_flip_prob=0.01))
    scene = Scene(settings, 4)
    sensor = Sensor(scene, MOCK_INTRINSICS, "left")
    mount = MOCK_MOUNTS["left"]
    rays = ray_basis(
        MOCK_INTRINSICS.inverse_matrix(), camera_pose(mount, *look_at_angles(mount, scene.target_centre(0.0)))
    )
    board = settings.board
    renderer = FrameRenderer(MOCK_INTRINSICS, board.target_level, board.background_level)
    noise = BoardNoise(
        settings.noise, board, 4, "left", pixels=MOCK_INTRINSICS.width * MOCK_INTRINSICS.height
    )
    for t in (0.0, 0.25, 0.5):
        centre, radius = scene.obstacle_at(t)
        target_only = renderer.render_rays(rays, [scene.target_shape(t)])
        clean = renderer.render_rays(rays, [scene.target_shape(t), (centre, sphere_shape(radius))])
        assert not np.array_equal(clean, target_only)  # the obstacle is in view
        expected = clean.copy()
        noise.flip_pixels(expected)
        assert not np.array_equal(expected, clean)
        assert np.array_equal(sensor.frame(t, rays), expected)
