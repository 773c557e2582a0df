"""Sensitivity of the estimate to a calibration error in R_b (runtime.tracking.sensitivity)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from runtime.config import mock_rig
from runtime.tracking.sensitivity import DEFAULT_ANGLES_DEG, exact_moments, mock_scene, rotation_sensitivity

SCENE = mock_scene(mock_rig())
TABLE = rotation_sensitivity(SCENE)


def rows_about(axis: str):
    return [r for r in TABLE.rows if r.axis == axis]


def test_table_covers_every_axis_and_angle_in_order() -> None:
    assert [(r.axis, r.angle_deg) for r in TABLE.rows] == [
        (axis, angle) for axis in "xyz" for angle in DEFAULT_ANGLES_DEG
    ]


def test_zero_error_changes_nothing() -> None:
    for row in TABLE.rows:
        if row.angle_deg == 0.0:
            e = row.errors
            values = (*e.depth_pct, *e.theta_z_deg, *e.theta_y_deg, e.axis_deg, *e.semi_axes_pct)
            values += e.position_mm
            assert values == pytest.approx([0.0] * len(values), abs=1e-9)


def test_errors_grow_monotonically_with_the_calibration_error() -> None:
    for axis in "xyz":
        norms = [r.errors.position_norm_mm for r in rows_about(axis)]
        tilts = [r.errors.axis_deg for r in rows_about(axis)]
        assert all(a < b for a, b in itertools.pairwise(norms)), (axis, norms)
        assert all(a < b for a, b in itertools.pairwise(tilts)), (axis, tilts)
    depths = [abs(r.errors.depth_pct[0]) for r in rows_about("y")]
    assert all(a < b for a, b in itertools.pairwise(depths))


def test_a_vergence_error_moves_the_depth_as_triangulation_predicts() -> None:
    """About camera 2's y axis (the vergence): dZ / Z ~ -Z d / B for a small angle d.

    A positive turn makes the believed rays converge more, so the target comes out nearer.
    """
    z = SCENE.cameras[0].inverse().apply(SCENE.centre)[2]
    baseline = np.linalg.norm(SCENE.cameras[1].translation - SCENE.cameras[0].translation)
    row = next(r for r in rows_about("y") if r.angle_deg == 0.1)
    predicted = -100.0 * z * math.radians(0.1) / baseline
    assert row.errors.depth_pct[0] == pytest.approx(predicted, rel=0.1)
    assert row.errors.depth_pct[1] == pytest.approx(predicted, rel=0.1)
    # b_s = b Tz: the same relative error as the depths.
    assert row.errors.semi_axes_pct[1] == pytest.approx(row.errors.depth_pct[0], rel=0.05)


def test_the_image_angles_do_not_depend_on_r_b_but_theta_y_does() -> None:
    for row in TABLE.rows:
        assert row.errors.theta_z_deg == pytest.approx((0.0, 0.0), abs=1e-9)
    # A roll of camera 2 about its optical axis hardly moves the centre but turns the
    # recovered symmetry axis by many times the error: the reference paper's theta_y trouble.
    roll = next(r for r in rows_about("z") if r.angle_deg == 1.0)
    assert roll.errors.position_norm_mm < 2.0
    assert abs(roll.errors.theta_y_deg[0]) > 10.0


def test_calibrated_estimate_is_close_to_the_truth() -> None:
    """The weak-perspective model's own bias at the mock's geometry: small, but not zero."""
    bias = TABLE.calibrated_vs_truth
    assert all(abs(d) < 1.0 for d in bias.depth_pct)
    assert all(abs(s) < 2.0 for s in bias.semi_axes_pct)
    assert bias.axis_deg < 1.0
    assert 0.0 < bias.position_norm_mm < 10.0


def test_exact_moments_of_a_sphere_on_the_axis() -> None:
    """A sphere (radius R, depth Z, on the optical axis) images as a disk of radius f R / sqrt(Z^2 - R^2)."""
    intr = SCENE.intrinsics[0]
    camera = SCENE.cameras[0]
    radius, depth = 0.05, 0.8
    centre = camera.apply(np.array([0.0, 0.0, depth]))
    m = exact_moments(intr, camera, centre, np.eye(3) / radius**2)
    r_img = intr.fx * radius / math.sqrt(depth**2 - radius**2)
    assert m[0] == pytest.approx(math.pi * r_img**2, rel=1e-9)
    assert m[1] / m[0] == pytest.approx(intr.cx, abs=1e-9)
    assert m[3] / m[0] - (m[1] / m[0]) ** 2 == pytest.approx(r_img**2 / 4, rel=1e-9)
    with pytest.raises(ValueError, match="inside"):
        exact_moments(intr, camera, camera.translation, np.eye(3))
