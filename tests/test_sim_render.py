"""The renderer against a brute-force per-pixel ray/ellipsoid intersection."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.ellipsoid_image import image_conic
from drivers.geometry import CameraIntrinsics, Pose, rotation_zyx
from sim_backends.render import FrameRenderer, conic_bounding_box, sphere_shape

TARGET, BACKGROUND = 200, 30


def ellipsoid_shape(semi_axes: tuple[float, float, float], rxyz: tuple[float, float, float]) -> np.ndarray:
    r = rotation_zyx(*rxyz)
    return r @ np.diag([1.0 / a**2 for a in semi_axes]) @ r.T


def brute_force(
    intrinsics: CameraIntrinsics, camera: Pose, centre: np.ndarray, shape: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(hit, ambiguous) per pixel by solving the ray's quadratic directly, pixel by pixel."""
    k_inv = intrinsics.inverse_matrix()
    hit = np.zeros((intrinsics.height, intrinsics.width), dtype=bool)
    ambiguous = np.zeros_like(hit)
    o = camera.translation - centre
    c = float(o @ shape @ o) - 1.0
    for v in range(intrinsics.height):
        for u in range(intrinsics.width):
            w = camera.rotation @ (k_inv @ np.array([u, v, 1.0]))
            a = float(w @ shape @ w)
            b = float(w @ shape @ o)
            disc = b * b - a * c
            scale = b * b + abs(a * c)
            if abs(disc) <= 1e-9 * scale:
                ambiguous[v, u] = True  # tangent ray: either answer is right
                continue
            if disc < 0:
                continue
            far_root = (-b + math.sqrt(disc)) / a
            if abs(far_root) <= 1e-9 * (abs(b) / a + 1e-300):
                ambiguous[v, u] = True
                continue
            hit[v, u] = far_root > 0
    return hit, ambiguous


INTRINSICS = CameraIntrinsics(fx=160.0, fy=150.0, cx=63.5, cy=60.0, skew=0.7, width=128, height=96)

CASES = [
    # (camera pose, centre, semi-axes, orientation): ordinary views of a tilted spheroid
    (Pose.identity(), (0.0, 0.0, 0.8), (0.10, 0.05, 0.05), (0.0, 0.35, 0.52)),
    (
        Pose.from_euler((-0.05, 0.0, 0.0), (0.05, 0.1, 0.0)),
        (0.02, -0.03, 0.75),
        (0.10, 0.05, 0.05),
        (0.3, -0.6, 1.2),
    ),
    # partly out of the frame
    (Pose.identity(), (0.3, 0.1, 0.8), (0.10, 0.05, 0.05), (0.0, 0.2, -0.4)),
    # a general ellipsoid, close, rotated camera
    (
        Pose.from_euler((0.1, 0.05, -0.1), (-0.2, 0.3, 0.4)),
        (0.3, 0.0, 0.5),
        (0.07, 0.04, 0.02),
        (1.0, 0.2, 0.5),
    ),
    # crossing the camera's plane beside it: the image conic is a hyperbola (full-frame path)
    (Pose.identity(), (0.12, 0.0, 0.0), (0.05, 0.05, 0.4), (0.0, 0.0, 0.0)),
]


@pytest.mark.parametrize("camera, centre, semi_axes, rxyz", CASES)
def test_render_matches_brute_force_ray_intersection(camera, centre, semi_axes, rxyz):
    centre = np.asarray(centre)
    shape = ellipsoid_shape(semi_axes, rxyz)
    image = FrameRenderer(INTRINSICS, TARGET, BACKGROUND).render(camera, [(centre, shape)])
    hit, ambiguous = brute_force(INTRINSICS, camera, centre, shape)
    assert image.dtype == np.uint8 and image.shape == (96, 128)
    assert set(np.unique(image)) <= {TARGET, BACKGROUND}
    rendered = image == TARGET
    mismatch = (rendered != hit) & ~ambiguous
    assert not mismatch.any(), f"{mismatch.sum()} pixels differ, e.g. {np.argwhere(mismatch)[:5]}"
    assert hit.sum() > 50  # the case is not vacuous


def test_hyperbola_case_takes_the_unbounded_path():
    camera, centre, semi_axes, rxyz = CASES[-1]
    conic, _ = image_conic(
        INTRINSICS.inverse_matrix(), camera, np.asarray(centre), ellipsoid_shape(semi_axes, rxyz)
    )
    assert conic_bounding_box(conic) is None


def test_object_behind_the_camera_is_invisible():
    image = FrameRenderer(INTRINSICS, TARGET, BACKGROUND).render(
        Pose.identity(), [(np.array([0.0, 0.0, -0.8]), sphere_shape(0.1))]
    )
    assert (image == BACKGROUND).all()


def test_camera_inside_the_object_sees_only_object():
    image = FrameRenderer(INTRINSICS, TARGET, BACKGROUND).render(
        Pose.identity(), [(np.array([0.0, 0.0, 0.05]), sphere_shape(0.1))]
    )
    assert (image == TARGET).all()


def test_union_of_target_and_obstacle():
    renderer = FrameRenderer(INTRINSICS, TARGET, BACKGROUND)
    a = (np.array([-0.1, 0.0, 0.8]), sphere_shape(0.05))
    b = (np.array([0.1, 0.0, 0.8]), sphere_shape(0.05))
    both = renderer.render(Pose.identity(), [a, b]) == TARGET
    only_a = renderer.render(Pose.identity(), [a]) == TARGET
    only_b = renderer.render(Pose.identity(), [b]) == TARGET
    assert (both == (only_a | only_b)).all()
    assert only_a.sum() > 0 and only_b.sum() > 0


def test_bounding_box_is_tight():
    """The analytic box touches the rendered ellipse: no rendered pixel outside, edges within 1 px."""
    k_inv = INTRINSICS.inverse_matrix()
    centre, shape = np.array([0.01, 0.02, 0.8]), ellipsoid_shape((0.1, 0.05, 0.05), (0.0, 0.35, 0.52))
    conic, _ = image_conic(k_inv, Pose.identity(), centre, shape)
    u0, u1, v0, v1 = conic_bounding_box(conic)
    image = FrameRenderer(INTRINSICS, TARGET, BACKGROUND).render(Pose.identity(), [(centre, shape)])
    vs, us = np.nonzero(image == TARGET)
    assert u0 <= us.min() < u0 + 1 and u1 - 1 < us.max() <= u1
    assert v0 <= vs.min() < v0 + 1 and v1 - 1 < vs.max() <= v1


@pytest.mark.parametrize("position", [(0.0, 0.0, 2.0), (0.05, -0.03, 2.0), (-0.08, 0.06, 2.5)])
def test_centroid_of_small_far_sphere_is_its_projected_centre(position):
    intrinsics = CameraIntrinsics(fx=1000.0, fy=1000.0, cx=63.5, cy=63.5)
    centre, radius = np.asarray(position), 0.02
    image = FrameRenderer(intrinsics, 1, 0).render(Pose.identity(), [(centre, sphere_shape(radius))])
    vs, us = np.nonzero(image)
    projected = intrinsics.matrix() @ (centre / centre[2])
    radius_px = intrinsics.fx * radius / centre[2]
    # Perspective moves an off-axis sphere's image centre by ~ f tan(a) (r/Z)^2 < 0.01 px here;
    # pixel quantisation of a disc of radius >= 8 px moves its centroid by a few hundredths.
    assert abs(us.mean() - projected[0]) < 0.05
    assert abs(vs.mean() - projected[1]) < 0.05
    assert len(us) == pytest.approx(math.pi * radius_px**2, rel=0.06)  # lattice-point count of a small disc
