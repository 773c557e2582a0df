"""Image-based PD gaze control (``docs/tracking-math.md`` section 7)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.geometry import CameraIntrinsics, HeadMount, Pose, camera_pose
from runtime.tracking.gaze import GazeController, angular_error

NAN = float("nan")


def test_angular_error_at_principal_point_and_45_degrees() -> None:
    intr = CameraIntrinsics(fx=200.0, fy=180.0, cx=63.5, cy=64.5)
    assert angular_error(63.5, 64.5, intr) == (0.0, 0.0)
    pan, tilt = angular_error(63.5 + 200.0, 64.5 - 180.0, intr)
    assert pan == pytest.approx(math.pi / 4) and tilt == pytest.approx(-math.pi / 4)
    pan, tilt = angular_error(73.5, 73.5, intr)
    assert pan == pytest.approx(math.atan(10 / 200)) and tilt == pytest.approx(math.atan(9 / 180))


def test_angular_error_with_skew_is_the_normalised_coordinate() -> None:
    intr = CameraIntrinsics(fx=200.0, fy=180.0, cx=63.5, cy=64.5, skew=15.0)
    u, v = 90.0, 20.0
    x, y, _ = intr.inverse_matrix() @ [u, v, 1.0]
    assert angular_error(u, v, intr) == pytest.approx((math.atan(x), math.atan(y)), rel=1e-14)


def test_errors_have_the_head_signs() -> None:
    # A point right of and below the image centre: turning the head by the errors
    # (positive pan = right, positive tilt = down) brings it onto the optical axis.
    intr = CameraIntrinsics(fx=200.0, fy=200.0, cx=64.0, cy=64.0)
    mount = HeadMount(Pose.identity(), Pose.identity())
    pan, tilt = angular_error(64.0 + 30.0, 64.0 + 20.0, intr)
    assert pan > 0 and tilt > 0
    # Direction of that pixel in the rig frame (head at zero = camera frame).
    ray = np.array([30.0 / 200.0, 20.0 / 200.0, 1.0])
    cam = camera_pose(mount, pan, 0.0)
    # After panning, the ray has no x component in the new camera frame.
    assert abs((cam.rotation.T @ ray)[0]) < 1e-12
    # Tilt alone, for a point straight below the centre.
    _, tilt = angular_error(64.0, 64.0 + 20.0, intr)
    cam = camera_pose(mount, 0.0, tilt)
    assert abs((cam.rotation.T @ np.array([0.0, 0.1, 1.0]))[1]) < 1e-12


def test_proportional_term() -> None:
    c = GazeController(kp=20.0, kd=0.0)
    assert c.update((0.01, -0.02), 0.0) == pytest.approx((0.2, -0.4))
    assert c.update((0.03, 0.0), 0.001) == pytest.approx((0.6, 0.0))


def test_per_axis_gains() -> None:
    c = GazeController(kp=(10.0, 5.0), kd=(0.0, 0.0))
    assert c.update((0.1, 0.1), 0.0) == pytest.approx((1.0, 0.5))


def test_derivative_term_by_finite_difference() -> None:
    c = GazeController(kp=0.0, kd=0.5)
    assert c.update((0.01, 0.02), 1.000) == (0.0, 0.0)  # first call: derivative 0
    # d(eps)/dt = (0.013 - 0.01) / 0.002 = 1.5 rad/s, (0.018 - 0.02) / 0.002 = -1 rad/s
    assert c.update((0.013, 0.018), 1.002) == pytest.approx((0.75, -0.5))
    assert c.error_rate == pytest.approx((1.5, -1.0))


def test_pd_combined() -> None:
    c = GazeController(kp=30.0, kd=0.2)
    c.update((0.0, 0.0), 0.0)
    wp, wt = c.update((0.001, -0.002), 0.001)
    assert wp == pytest.approx(30 * 0.001 + 0.2 * 1.0)
    assert wt == pytest.approx(30 * -0.002 + 0.2 * -2.0)


def test_non_increasing_time_holds_the_derivative() -> None:
    c = GazeController(kp=0.0, kd=1.0)
    c.update((0.0, 0.0), 0.0)
    assert c.update((0.001, 0.0), 0.001) == pytest.approx((1.0, 0.0))
    # Same time again (a repeated frame) and a clock step back: derivative held.
    assert c.update((0.5, 0.5), 0.001) == pytest.approx((1.0, 0.0))
    assert c.update((0.6, 0.5), 0.0005) == pytest.approx((1.0, 0.0))
    # The newest sample is the reference afterwards: (0.7 - 0.6) / 0.001.
    assert c.update((0.7, 0.5), 0.0015) == pytest.approx((100.0, 0.0))


def test_reset_forgets_the_previous_sample() -> None:
    c = GazeController(kp=2.0, kd=1.0)
    c.update((0.0, 0.0), 0.0)
    c.update((0.01, 0.01), 0.001)
    c.reset()
    assert c.error_rate == (0.0, 0.0)
    # After reset the first call has no derivative, even though the error jumped.
    assert c.update((0.3, -0.1), 0.002) == pytest.approx((0.6, -0.2))


def test_nan_input_returns_zero_and_keeps_state() -> None:
    c = GazeController(kp=10.0, kd=1.0)
    c.update((0.0, 0.0), 0.0)
    assert c.update((NAN, 0.0), 0.001) == (0.0, 0.0)
    assert c.update((0.0, math.inf), 0.001) == (0.0, 0.0)
    assert c.update((0.0, 0.0), NAN) == (0.0, 0.0)
    # The next good sample differences against the last good one (t = 0).
    wp, wt = c.update((0.002, 0.0), 0.002)
    assert (wp, wt) == pytest.approx((10 * 0.002 + 1.0, 0.0))


def test_finite_input_never_gives_nan() -> None:
    c = GazeController(kp=1e300, kd=1e300)
    c.update((0.0, 0.0), 0.0)
    for err, t in [((1e300, -1e300), 1e-300), ((-1e300, 1e300), 2e-300), ((1.0, 1.0), 1.0)]:
        w = c.update(err, t)
        assert all(math.isfinite(x) for x in w)


def test_feed_forward_adds_the_target_rate_estimate() -> None:
    c = GazeController(kp=10.0, kd=0.1, feed_forward=True)
    c.update((0.0, 0.0), 0.0, head_velocity=(0.5, -0.2))
    # eps rate (1, 0) rad/s; target rate estimate = head velocity + eps rate.
    wp, wt = c.update((0.001, 0.0), 0.001, head_velocity=(0.5, -0.2))
    assert wp == pytest.approx(10 * 0.001 + 0.1 * 1.0 + (0.5 + 1.0))
    assert wt == pytest.approx(0.0 + 0.0 + (-0.2 + 0.0))
    assert c.update((0.001, 0.0), 0.002, head_velocity=(NAN, 0.0)) == (0.0, 0.0)
    # Without feed-forward the head velocity is ignored, NaN or not.
    c = GazeController(kp=10.0, kd=0.0)
    assert c.update((0.001, 0.0), 0.0, head_velocity=(NAN, 3.0)) == pytest.approx((0.01, 0.0))


def test_feed_forward_follows_a_constant_rate_target_without_lag() -> None:
    # Ideal head: it moves at the commanded rate.  Target at constant angular rate.
    dt, rate = 0.001, 0.8
    results = {}
    for ff in (False, True):
        c = GazeController(kp=20.0, kd=0.0, feed_forward=ff)
        head, head_rate = 0.0, 0.0
        for k in range(3000):
            t = k * dt
            eps = rate * t - head
            head_rate, _ = c.update((eps, 0.0), t, head_velocity=(head_rate, 0.0))
            head += head_rate * dt
        results[ff] = eps
    # P only: steady lag rate / kp = 0.04 rad.  With feed-forward it vanishes.
    assert results[False] == pytest.approx(rate / 20.0, rel=0.02)
    assert abs(results[True]) < 1e-9


def test_derivative_low_pass() -> None:
    c = GazeController(kp=0.0, kd=1.0, derivative_tau=0.009)
    c.update((0.0, 0.0), 0.0)
    # A raw rate of 1 rad/s is reached by 10 % in the first step (alpha = 0.001 / 0.01).
    assert c.update((0.001, 0.0), 0.001)[0] == pytest.approx(0.1)
    assert c.update((0.002, 0.0), 0.002)[0] == pytest.approx(0.1 + 0.1 * 0.9)


def test_bad_gains_are_rejected() -> None:
    with pytest.raises(ValueError):
        GazeController(kp=-1.0, kd=0.0)
    with pytest.raises(ValueError):
        GazeController(kp=1.0, kd=NAN)
    with pytest.raises(ValueError):
        GazeController(kp=1.0, kd=0.0, derivative_tau=-0.1)
