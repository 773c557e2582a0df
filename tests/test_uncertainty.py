"""First-order uncertainty of the two-view estimate (runtime.tracking.uncertainty).

The statistical tests reproduce the simulator's own frame path for each trial:
``FrameRenderer`` (exact ray/ellipsoid rendering) -> ``BoardNoise.flip_pixels``
(seeded per-pixel flips) -> ``CpvEmulator`` (threshold, 2D self-window, moments),
with the mock rig's geometry, grey levels, threshold and dilation.  Only the
heads' dynamics are left out (the cameras are placed directly).  A few frames of
a static target run first, so the self-window has settled after the chip's
full-frame acquisition, as in a running loop.  scipy is not installed here, so
the chi-square quantiles come from the Wilson-Hilferty approximation.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from drivers.cpv_emulator import CpvEmulator
from drivers.geometry import camera_pose, look_at_angles, relative_pose, rotation_zyx
from runtime.config import mock_rig
from runtime.tracking.ellipse import ellipse_from_moments, normalise_ellipse
from runtime.tracking.sensitivity import exact_moments, spheroid_shape
from runtime.tracking.spheroid import estimate_spheroid
from runtime.tracking.uncertainty import (
    PARAMETERS,
    PixelNoise,
    ellipse_jacobian,
    ellipsoid_volume,
    error_ellipsoid,
    estimate_covariance,
    moment_covariance,
)
from sim_backends.noise import BoardNoise
from sim_backends.render import FrameRenderer
from sim_backends.settings import NoiseSettings

RIG = mock_rig()
BOARD = RIG.sim.board
INTRINSICS = tuple(v.camera.intrinsics() for v in RIG.view)
MOUNTS = tuple(v.mount.mount() for v in RIG.view)
K_INV = tuple(k.inverse_matrix() for k in INTRINSICS)
CENTRE = np.asarray(RIG.sim.target.centre_m)
SEMI_AXES = RIG.sim.target.semi_axes_m
WARM_UP_FRAMES = 4  # the full-frame acquisition's stray flips leave the window within 2-3 frames
ORDERS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))


def chi2_quantile(dof: int, p: float) -> float:
    """Wilson-Hilferty: chi2_k quantile ~ k (1 - 2/(9k) + z_p sqrt(2/(9k)))^3."""
    z = {0.025: -1.959964, 0.975: 1.959964}[p]
    h = 2.0 / (9.0 * dof)
    return dof * (1.0 - h + z * math.sqrt(h)) ** 3


def nees_bounds(trials: int, dof: int = 3) -> tuple[float, float]:
    """95 % bounds of the mean NEES over ``trials``: chi2(dof N) / N."""
    return chi2_quantile(dof * trials, 0.025) / trials, chi2_quantile(dof * trials, 0.975) / trials


def chip_moments(cameras, centre, shape, flip_prob: float, seed: int) -> list[tuple[int, ...]]:
    """Each view's moments after the simulator's render -> flips -> CPV emulator path."""
    out = []
    for view, intr, camera in zip(RIG.view, INTRINSICS, cameras, strict=True):
        renderer = FrameRenderer(intr, BOARD.target_level, BOARD.background_level)
        noise = BoardNoise(
            NoiseSettings(pixel_flip_prob=flip_prob), BOARD, seed, view.name, pixels=intr.width * intr.height
        )
        chip = CpvEmulator(intr.width, intr.height, BOARD.threshold, BOARD.dilation_px)
        for _ in range(WARM_UP_FRAMES + 1):
            image = renderer.render(camera, [(centre, shape)])
            noise.flip_pixels(image)
            features = chip.process(image)
        out.append(tuple(features.moments))
    return out


def position_of(moments, r_b, t_b) -> np.ndarray:
    e1, e2 = (normalise_ellipse(ellipse_from_moments(m), k) for m, k in zip(moments, K_INV, strict=True))
    est = estimate_spheroid(e1, e2, r_b, t_b)
    assert est is not None
    return est.position_cam1


def parameters_of(m1, m2, r_b, t_b) -> np.ndarray:
    e1 = normalise_ellipse(ellipse_from_moments(m1), K_INV[0])
    e2 = normalise_ellipse(ellipse_from_moments(m2), K_INV[1])
    est = estimate_spheroid(e1, e2, r_b, t_b)
    return np.array([*est.position_cam1, *est.depths, *est.theta_z, *est.theta_y, *est.semi_axes])


def random_pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A target near the mock's mean pose: centre +-5 mm across, +-4 cm in depth, axis +-5 deg."""
    centre = CENTRE + rng.uniform(-1.0, 1.0, 3) * (0.005, 0.005, 0.04)
    _, ry, rz = RIG.sim.target.orientation_deg
    angles = (rng.uniform(0.0, 90.0), ry + rng.uniform(-5.0, 5.0), rz + rng.uniform(-5.0, 5.0))
    return centre, spheroid_shape(rotation_zyx(*(math.radians(a) for a in angles)), SEMI_AXES)


def mock_cameras(tilt2: float = 0.0):
    """Both heads looking at the target's mean centre; head 2 tilted by ``tilt2`` (rad) more."""
    (p1, t1), (p2, t2) = (look_at_angles(m, CENTRE) for m in MOUNTS)
    return camera_pose(MOUNTS[0], p1, t1), camera_pose(MOUNTS[1], p2, t2 + tilt2)


def covariances(moments, noise: PixelNoise):
    return [
        moment_covariance(m, noise, dilation_px=BOARD.dilation_px, width=k.width, height=k.height)
        for m, k in zip(moments, INTRINSICS, strict=True)
    ]


# --- the moment covariance model ---


def brute_force_sums(centre, e, noise: PixelNoise, r: int, width: int, height: int) -> np.ndarray:
    """The flip covariance from a per-pixel raster of the ellipse and cv2.dilate of it."""
    uu, vv = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    du, dv = uu - centre[0], vv - centre[1]
    inv = np.linalg.inv(e)
    target = ((inv[0, 0] * du * du + 2 * inv[0, 1] * du * dv + inv[1, 1] * dv * dv) <= 1.0).astype(np.uint8)
    window = cv2.dilate(target, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) if r else target
    pr, pa = noise.remove_prob, noise.add_prob
    weight = pr * (1 - pr) * target + pa * (1 - pa) * (window - target)
    phi = [uu**i * vv**j for i, j in ORDERS]
    return np.array([[(weight * a * b).sum() for b in phi] for a in phi])


def ellipse_shape(a: float, b: float, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return rot @ np.diag([a * a, b * b]) @ rot.T


def moments_of_filled(centre, e) -> tuple[float, ...]:
    m00 = math.pi * math.sqrt(np.linalg.det(e))
    mu = m00 * e / 4
    u, v = centre
    return (m00, m00 * u, m00 * v, mu[0, 0] + m00 * u * u, mu[0, 1] + m00 * u * v, mu[1, 1] + m00 * v * v)


def test_flip_covariance_equals_a_per_pixel_raster_with_dilation() -> None:
    rng = np.random.default_rng(3)
    noise = PixelNoise(1e-3, 3e-4, quantisation=False)
    for _ in range(40):
        a = rng.uniform(1.0, 40.0)
        e = ellipse_shape(a, a * rng.uniform(0.3, 1.0), rng.uniform(-2.0, 2.0))
        centre = rng.uniform(-10.0, 138.0, 2)  # some cut by the frame's edges
        r = int(rng.choice([0, 1, 2, 3, 4, 126, 127, 128]))  # 127 and up: a re-acquired whole frame
        model = moment_covariance(moments_of_filled(centre, e), noise, dilation_px=r, width=128, height=120)
        expected = brute_force_sums(centre, e, noise, r, 128, 120)
        np.testing.assert_allclose(model, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max() + 1e-300)


def test_quantisation_model_predicts_the_digitisation_spread() -> None:
    """Random sub-pixel placements (sizes +-3 %) of digitised ellipses against the model.

    The model's stated accuracy: the standard deviations of the area, centroid and
    shape within 10 % (measured within 5 % on 3000 placements).
    """
    rng = np.random.default_rng(0)
    uu, vv = np.meshgrid(np.arange(128.0), np.arange(128.0))
    phi = np.stack([uu**i * vv**j for i, j in ORDERS])
    for a, b, theta in ((25.0, 12.5, 0.5), (10.0, 9.0, 0.3), (40.0, 15.0, 1.0)):
        errors, model = [], []
        for _ in range(800):
            scale = 1.0 + rng.uniform(-0.03, 0.03)
            e = ellipse_shape(a * scale, b * scale, theta + rng.uniform(-0.05, 0.05))
            centre = np.array([64.0, 64.0]) + rng.uniform(0.0, 1.0, 2)
            inv = np.linalg.inv(e)
            du, dv = uu - centre[0], vv - centre[1]
            inside = (inv[0, 0] * du * du + 2 * inv[0, 1] * du * dv + inv[1, 1] * dv * dv) <= 1.0
            exact = moments_of_filled(centre, e)
            jac = ellipse_jacobian(exact, np.eye(3))
            errors.append(jac @ (phi[:, inside].sum(axis=1) - exact))
            cov = moment_covariance(exact, PixelNoise(0.0, 0.0), dilation_px=3, width=128, height=128)
            model.append(jac @ cov @ jac.T)
        ratio = np.std(errors, axis=0) / np.sqrt(np.diag(np.mean(model, axis=0)))
        assert np.all(np.abs(ratio - 1.0) < 0.10), (a, b, theta, ratio)


def test_grey_noise_flip_probabilities() -> None:
    # Levels symmetric about the decision level threshold - 0.5: both ways equally likely.
    noise = PixelNoise.from_grey_noise(20.0, 128, target_level=167.5, background_level=87.5)
    assert noise.remove_prob == pytest.approx(noise.add_prob)
    assert noise.remove_prob == pytest.approx(0.5 * math.erfc(2.0 / math.sqrt(2.0)))  # 2 sigma away
    assert PixelNoise.from_flip_prob(2e-4) == PixelNoise(2e-4, 2e-4, True)
    with pytest.raises(ValueError, match="sigma"):
        PixelNoise.from_grey_noise(0.0, 128, 200, 30)


def test_moment_covariance_rejects_no_target_and_lines() -> None:
    noise = PixelNoise.from_flip_prob(2e-4)
    with pytest.raises(ValueError, match="no target"):
        moment_covariance((0, 0, 0, 0, 0, 0), noise, dilation_px=3, width=128, height=128)
    line = (3, 3 * 10, 3 * 20, 3 * 100 + 2, 3 * 200, 3 * 400)  # three pixels in one row
    with pytest.raises(ValueError, match="without area"):
        moment_covariance(line, noise, dilation_px=3, width=128, height=128)


# --- Jacobians against finite differences of the estimator itself ---


def test_jacobian_matches_central_differences_of_the_estimator() -> None:
    cameras = mock_cameras()
    baseline = relative_pose(*cameras)
    rng = np.random.default_rng(1)
    for _ in range(3):
        centre, shape = random_pose(rng)
        m1, m2 = (exact_moments(k, c, centre, shape) for k, c in zip(INTRINSICS, cameras, strict=True))
        cov1, cov2 = covariances((m1, m2), PixelNoise.from_flip_prob(2e-4))
        result = estimate_covariance(
            m1, m2, cov1, cov2, *K_INV, baseline.rotation, baseline.translation, cameras[0]
        )
        assert result is not None
        x = np.array([*m1, *m2])
        # Step: 1e-3 of each moment's own noise sigma.  Far below the scale on which the
        # estimator bends, far above rounding (the moments are ~1e3..1e7, the step ~1e-4..1).
        steps = 1e-3 * np.sqrt(np.concatenate([np.diag(cov1), np.diag(cov2)]))
        numeric = np.empty((len(PARAMETERS), 12))
        for j, h in enumerate(steps):
            up, down = x.copy(), x.copy()
            up[j] += h
            down[j] -= h
            f_up = parameters_of(up[:6], up[6:], baseline.rotation, baseline.translation)
            f_down = parameters_of(down[:6], down[6:], baseline.rotation, baseline.translation)
            numeric[:, j] = (f_up - f_down) / (2 * h)
        scale = np.abs(numeric).max(axis=1, keepdims=True)
        np.testing.assert_allclose(result.jacobian / scale, numeric / scale, atol=1e-5)
        # The parameter covariance is J Sigma J^T and the rig-frame block is R1 Sigma R1^T.
        j1, j2 = result.jacobian[:, :6], result.jacobian[:, 6:]
        np.testing.assert_allclose(result.parameters, j1 @ cov1 @ j1.T + j2 @ cov2 @ j2.T)
        r1 = cameras[0].rotation
        np.testing.assert_allclose(result.position, r1 @ result.parameters[:3, :3] @ r1.T)


def test_ellipse_jacobian_matches_central_differences() -> None:
    moments = moments_of_filled((70.3, 55.1), ellipse_shape(20.0, 9.0, 0.7))
    k_inv = INTRINSICS[0].inverse_matrix()
    jac = ellipse_jacobian(moments, k_inv)
    scale = np.abs(moments)
    for j in range(6):
        h = 1e-7 * scale[j]
        up, down = list(moments), list(moments)
        up[j] += h
        down[j] -= h
        e_up = normalise_ellipse(ellipse_from_moments(up), k_inv)
        e_down = normalise_ellipse(ellipse_from_moments(down), k_inv)
        numeric = (np.array(e_up[:5]) - np.array(e_down[:5])) / (2 * h)
        np.testing.assert_allclose(jac[:, j], numeric, rtol=1e-4, atol=1e-6 * np.abs(jac[:, j]).max())


def test_no_covariance_for_a_round_image() -> None:
    cameras = mock_cameras()
    baseline = relative_pose(*cameras)
    round_blob = moments_of_filled((60.0, 64.0), ellipse_shape(10.0, 10.0, 0.0))
    other = moments_of_filled((66.0, 64.0), ellipse_shape(20.0, 10.0, 0.5))
    cov = np.eye(6)
    args = (*K_INV, baseline.rotation, baseline.translation, cameras[0])
    assert estimate_covariance(round_blob, other, cov, cov, *args) is None
    assert ellipse_jacobian(round_blob, np.eye(3)) is None


# --- error ellipsoid ---


def test_error_ellipsoid_and_volume_of_a_known_matrix() -> None:
    rot = rotation_zyx(0.3, -0.2, 1.1)
    cov = rot @ np.diag([0.25, 4.0, 1.0]) @ rot.T
    semi_axes, axes = error_ellipsoid(cov, sigma=3.0)
    np.testing.assert_allclose(semi_axes, [6.0, 3.0, 1.5])
    for k, column in enumerate((1, 2, 0)):  # descending: the 4.0, 1.0, 0.25 directions
        assert abs(axes[:, k] @ rot[:, column]) == pytest.approx(1.0)
    assert ellipsoid_volume(cov, sigma=3.0) == pytest.approx(4.0 / 3.0 * math.pi * 6.0 * 3.0 * 1.5)
    assert ellipsoid_volume(np.diag([1.0, 4.0]), sigma=1.0) == pytest.approx(math.pi * 2.0)
    with pytest.raises(ValueError, match="symmetric"):
        error_ellipsoid(np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="positive"):
        error_ellipsoid(np.diag([1.0, -1.0]))


def test_error_ellipsoid_takes_a_covariance_symmetric_to_its_own_rounding() -> None:
    """A rotated covariance is symmetric only to rounding, and an entry that nearly cancels can
    differ from its mirror by more than 1e-9 of itself: judged against the matrix's scale it is
    symmetric (a pty-rig run's summary once failed on such a matrix)."""
    cov = np.array(
        [
            [3.35441545e-07, 1.93565798e-07, -4.60468746e-08],
            [1.93565798e-07, 1.19871051e-07, 2.53485732e-12],
            [-4.60468746e-08, 2.53485732e-12 + 1e-20, 4.71903240e-06],
        ]
    )
    semi_axes, _ = error_ellipsoid(cov, sigma=3.0)
    assert semi_axes[0] == pytest.approx(3.0 * np.sqrt(np.linalg.eigvalsh(cov)[-1]))
    with pytest.raises(ValueError, match="symmetric"):  # asymmetric at the matrix's scale: refused
        error_ellipsoid(cov + np.array([[0.0, 1e-12, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))


# --- NEES over seeded noisy trials ---


def test_chi2_quantiles_by_wilson_hilferty() -> None:
    # Tabulated chi-square quantiles.  The tests use it at 3N = 1200 dof, where it is good to
    # ~1e-4; at 3 dof its lower tail is 16 % off (0.181 for 0.216), so it is not used there.
    assert chi2_quantile(3, 0.975) == pytest.approx(9.348, rel=5e-3)
    assert chi2_quantile(300, 0.975) == pytest.approx(349.87, rel=1e-3)
    assert chi2_quantile(300, 0.025) == pytest.approx(253.91, rel=1e-3)


def test_nees_of_the_pixel_flip_noise_is_chi_square() -> None:
    """Flips only, truth = the same pose's noise-free digitised frames (quantisation excluded).

    p = 2e-3, ten times the mock's default, so a trial has a few flips in each window
    and the error is close to Gaussian (at 2e-4 most trials have none: the mean NEES
    still comes out at ~3.05, but its spread is not chi-square's).
    """
    cameras = mock_cameras()
    baseline = relative_pose(*cameras)
    rng = np.random.default_rng(20)
    noise = PixelNoise.from_flip_prob(2e-3, quantisation=False)
    trials = 1000
    nees = []
    for seed in range(trials):
        centre, shape = random_pose(rng)
        noisy = chip_moments(cameras, centre, shape, 2e-3, seed)
        clean = chip_moments(cameras, centre, shape, 0.0, seed)
        cov1, cov2 = covariances(noisy, noise)
        result = estimate_covariance(
            *noisy, cov1, cov2, *K_INV, baseline.rotation, baseline.translation, cameras[0]
        )
        error = cameras[0].rotation @ (
            result.estimate.position_cam1 - position_of(clean, baseline.rotation, baseline.translation)
        )
        nees.append(error @ np.linalg.solve(result.position, error))
    low, high = nees_bounds(trials)
    assert low <= np.mean(nees) <= high, (np.mean(nees), low, high)


def test_nees_of_flips_and_quantisation_against_the_exact_images() -> None:
    """The mock's default noise on a moving target: truth = the estimate from the exact images.

    Each trial is a new random pose (the quantisation model averages over sub-pixel
    phase).  Head 2 gets a random extra tilt of up to +-0.3 deg (~1 px): with both
    heads at one height the two images' rows would share their vertical sub-pixel
    phase, correlating the two views' quantisation errors (corr ~0.4 in v), which
    the per-view model does not represent (the mean NEES is then ~3.3).
    """
    rng = np.random.default_rng(21)
    noise = PixelNoise.from_flip_prob(RIG.sim.noise.pixel_flip_prob)
    trials = 1000
    nees = []
    for seed in range(trials):
        centre, shape = random_pose(rng)
        cameras = mock_cameras(tilt2=math.radians(rng.uniform(-0.3, 0.3)))
        baseline = relative_pose(*cameras)
        noisy = chip_moments(cameras, centre, shape, RIG.sim.noise.pixel_flip_prob, seed)
        exact = [exact_moments(k, c, centre, shape) for k, c in zip(INTRINSICS, cameras, strict=True)]
        cov1, cov2 = covariances(noisy, noise)
        result = estimate_covariance(
            *noisy, cov1, cov2, *K_INV, baseline.rotation, baseline.translation, cameras[0]
        )
        error = cameras[0].rotation @ (
            result.estimate.position_cam1 - position_of(exact, baseline.rotation, baseline.translation)
        )
        nees.append(error @ np.linalg.solve(result.position, error))
    low, high = nees_bounds(trials)
    assert low <= np.mean(nees) <= high, (np.mean(nees), low, high)
