"""The shape low-pass (runtime.tracking.shape_filter): averaging, sign of the axis, restarts."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from runtime.tracking.shape_filter import ShapeFilter

AXIS = np.array([0.6, 0.0, 0.8])


def test_a_constant_shape_passes_unchanged_whatever_the_axis_sign() -> None:
    f = ShapeFilter(0.1, 0.05)
    for k in range(50):
        out = f.update(k * 1e-3, AXIS if k % 2 else -AXIS, (0.1, 0.05))
    assert np.allclose(np.abs(out.axis_rig), AXIS) and out.semi_axes == pytest.approx((0.1, 0.05))
    assert out.samples == 50


def test_white_noise_shrinks_by_the_square_root_of_two_tau_over_dt() -> None:
    rng = np.random.default_rng(0)
    f = ShapeFilter(0.05, 0.05)
    dt, n = 1e-3, 20000
    values = [f.update(k * dt, AXIS, (0.1 + rng.normal(0.0, 1e-3), 0.05)).semi_axes[0] for k in range(n)]
    spread = np.std(values[1000:])
    alpha = 1.0 - math.exp(-dt / 0.05)
    assert spread == pytest.approx(1e-3 * math.sqrt(alpha / (2.0 - alpha)), rel=0.1)  # ~ 1e-3 / 10


def test_the_axis_follows_a_step_within_a_few_time_constants() -> None:
    f = ShapeFilter(0.02, 1.0)
    f.update(0.0, np.array([1.0, 0.0, 0.0]), (0.1, 0.05))
    turned = np.array([0.0, 1.0, 0.0])
    angles = []
    for k in range(1, 101):
        out = f.update(k * 1e-3, turned, (0.1, 0.05))
        angles.append(math.degrees(math.atan2(out.axis_rig[1], out.axis_rig[0])))
    assert 30.0 < angles[19] < 70.0  # one time constant: well on the way
    assert angles[99] > 85.0  # five: there
    assert all(b >= a for a, b in itertools.pairwise(angles))  # monotone, no overshoot


def test_a_gap_restarts_and_zero_tau_passes_through() -> None:
    f = ShapeFilter(0.1, 0.05)
    f.update(0.0, AXIS, (0.1, 0.05))
    restarted = f.update(0.2, np.array([0.0, 0.0, 1.0]), (0.2, 0.1))
    assert restarted.axis_rig == (0.0, 0.0, 1.0) and restarted.semi_axes == (0.2, 0.1)
    assert restarted.samples == 1
    none = ShapeFilter(0.0, 0.05)
    none.update(0.0, AXIS, (0.1, 0.05))
    assert none.update(0.001, np.array([0.0, 1.0, 0.0]), (0.3, 0.1)).semi_axes == (0.3, 0.1)
    with pytest.raises(ValueError):
        ShapeFilter(-1.0, 0.05)
