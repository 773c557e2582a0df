"""The two-view solution's vergence bound: heads that do not look at the target give no solution."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.geometry import Pose, relative_pose, rot_y
from runtime.tracking.spheroid import SpheroidEstimate, estimate_spheroid
from tests.test_spheroid import weak_perspective_image

TARGET = np.array([0.0, 0.0, 0.8])
AXIS = np.array([math.cos(0.5), 0.3, math.sin(0.5)]) / math.hypot(1.0, 0.3)
SEMI_AXES = (0.1, 0.05)


def _solve(yaw: float, ratio: float) -> SpheroidEstimate | None:
    """The target seen by cameras at x = -+5 cm, turned inwards by ``yaw`` (rad) each."""
    poses = [Pose(rot_y(s * yaw), np.array([-s * 0.05, 0.0, 0.0])) for s in (1.0, -1.0)]
    images = [
        weak_perspective_image(p.inverse().apply(TARGET), p.rotation.T @ AXIS, *SEMI_AXES) for p in poses
    ]
    baseline = relative_pose(*poses)
    return estimate_spheroid(*images, baseline.rotation, baseline.translation, min_vergence_ratio=ratio)


def test_heads_looking_at_the_target_are_solved_with_the_bound() -> None:
    looking = math.atan2(0.05, 0.8)  # both optical axes through the target: ratio 1
    estimate = _solve(looking, 0.5)
    assert estimate is not None
    assert estimate.semi_axes == pytest.approx(SEMI_AXES, rel=1e-6)
    assert math.sqrt(estimate.ray_sin2) == pytest.approx(math.sin(2 * looking), rel=1e-6)


@pytest.mark.parametrize("yaw", [0.005, 0.0])
def test_heads_that_look_near_parallel_have_no_solution_with_the_bound(yaw: float) -> None:
    """Optical axes 0.01 rad (or 0) apart while the rays to the target meet at 0.125 rad."""
    assert _solve(yaw, 0.5) is None
    if yaw:  # without the bound the nearly parallel views still give an answer
        assert _solve(yaw, 0.0) is not None
