"""First-order uncertainty of the two-view spheroid estimate (``docs/tracking-math.md`` section 10).

``Sigma_out = J Sigma_in J^T`` from the raw moments of both views, through
ellipse, normalisation and the spheroid (``docs/tracking-math.md`` sections 2, 3 and 4-5),
to the target's position and the other spheroid parameters.

Public API:

* :class:`PixelNoise` and :func:`moment_covariance`: the 6 x 6 covariance of one
  view's raw moments ``(m00, m10, m01, m20, m11, m02)`` (``Moments`` order).
* :func:`estimate_covariance`: the covariance of the estimate
  (:data:`PARAMETERS`) and of the position in the rig frame.
* :func:`error_ellipsoid`, :func:`ellipsoid_volume`: the ``k sigma`` ellipsoid of a covariance.

Moment covariance (derivation)
------------------------------
Write ``phi(u, v) = (1, u, v, u^2, u v, v^2)`` so that ``m = sum_k phi(k) T(k)``
over the pixels ``k`` of the chip's target image ``T``.

*Pixel flips.*  The simulator inverts each pixel independently with
probability ``p`` (``sim_backends.noise``: a Binomial count of uniformly drawn
positions, so independent Bernoulli(``p``) per pixel up to ``O(p^2)``); grey noise
of standard deviation ``sigma`` before the threshold does the same with
``p_remove = P(target pixel < threshold)`` and ``p_add = P(background >= threshold)``
(:meth:`PixelNoise.from_grey_noise`).  Only flips inside the self-window count:
``T = W AND S``, ``W = dilate(T_prev, r)``.  With ``T0`` the noise-free target and
``B = W - T0`` the ring of background pixels inside the window,
``m = sum_{T0} phi (1 - f_k) + sum_B phi f_k`` with independent flip indicators ``f_k``, so

    Cov[m] = p_remove (1 - p_remove) sum_{T0} phi phi^T + p_add (1 - p_add) sum_B phi phi^T,

whose entries are region moments of order up to 4.  ``T0`` is taken as the
digitised moment ellipse (the filled ellipse with the observed moments) and
``W`` as its square dilation by ``dilation_px``, clipped to the frame; both are
rasterised (row by row), as the chip would see them.  Neglected: flipped-in
pixels of the previous frame that widen the window (relative ``~(2r+1)^2 p``, 1 %
at the mock's ``p = 2e-4``; the chip's first, full-frame window leaves stray pixels
for two or three frames), and the mean shift ``E[m] - m0 = p (sum_B phi - sum_{T0} phi)``
(zero for the centroid, since ``B`` and ``T0`` are centrally symmetric; a bias of
about ``0.2 sigma`` on the shape at the mock's ``p = 2e-4``).  A 3D self-window
(``docs/tracking-math.md`` section 9) only cuts the window further, so this is then a slight over-estimate.

*Quantisation.*  A moving target lands at a different sub-pixel phase every
frame, so the digitisation error of its moments is noise, not a bias (it is
one for a target at rest: set ``quantisation=False`` for that, or when the
truth is the digitised image).  For a shape at a random translation ``tau``,
Poisson summation gives ``m(tau) - integral = sum_{k != 0} G^(k) exp(2 pi i k . tau)``
(``G = phi 1_E``, ``k`` on the integer lattice), so by Parseval
``Var = sum_{k != 0} |G^(k)|^2``.  Stationary phase at the two boundary points
``x_+-`` of outward normal ``+-k/|k|`` (radius of curvature ``rho``) gives
``|G^(k)|^2 ~ sum_+- rho phi(x_+-)^2 / (4 pi^2 |k|^3)`` once the cross term,
whose phase depends on the blob's size modulo a pixel, averages out.  Hence

    Cov_q[m] = sum_{k != 0} sum_+- rho(k) phi(x_+-) phi(x_+-)^T / (4 pi^2 |k|^3),

with, for the shape matrix ``E``, ``x_+- = c +- E n / sqrt(n^T E n)`` and
``rho = det E / (n^T E n)^(3/2)``.  The sum runs over ``|k| <= 3`` exactly; the
rest is the continuum ``(1 / K_eff) integral d(angle)``, i.e. a boundary line integral
``oint phi phi^T ds / (2 pi^2 K_eff)``, with ``K_eff`` set so that the lattice sum of
``|k|^-3`` is its exact value (Epstein zeta ``4 zeta(3/2) beta(3/2)``).  For a disk
this is Kendall's ``Var(count) = 0.457 R``.  Against 3000 random placements
of 128 x 128 digitised ellipses (a, b from 9 to 40 px) the predicted standard
deviations of the area, centroid and shape came out within 5 % (most within 3 %).

Limits of the model, measured with the simulator (``tests/test_uncertainty.py``):

* The views are modelled independent.  Two heads at one height image the
  target in the same rows, so their *vertical* sub-pixel phases are locked
  together and their quantisation errors correlate (corr(v1, v2) ~0.4 on the
  mock rig): the mean NEES of the position is then ~3.3 instead of 3.  With the
  lock broken (a random ~1 px vertical offset between the views) it is 3.0-3.1.
* What is covered is noise; the estimator's own bias is not: weak perspective
  puts the mock's estimate ~6 mm from the true centre (depth +0.66 %), several
  sigma of this covariance (``runtime.tracking.sensitivity`` reports it).

Cost (best of 5 x 2000 calls on the 2-core development machine, mock-rig frames):
``moment_covariance`` ~31 us per view (flips ~2, compiled; quantisation ~25),
``estimate_covariance`` ~65 us.

Jacobians
---------
All analytic: moments -> (centroid, shape matrix ``E``) -> normalised
(``A E A^T``, ``A`` the top-left of ``K^-1``) -> ``(x, y, a, b, theta)`` by the
derivative of the 2 x 2 eigen-decomposition -> spheroid, by differentiating
every step of :func:`runtime.tracking.spheroid.estimate_spheroid` (the depths
as the derivative of a least-squares solution, ``N dz = -dA^T g - A^T dA z``).
The tests compare them with central differences of the estimator itself.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numba import types
from numpy.typing import NDArray

from drivers.geometry import Pose
from drivers.kernels import kernel
from drivers.types import Moments
from runtime.tracking.ellipse import Ellipse, ellipse_from_moments, normalise_ellipse
from runtime.tracking.spheroid import SpheroidEstimate, estimate_spheroid

__all__ = [
    "PARAMETERS",
    "EstimateCovariance",
    "PixelNoise",
    "ellipse_jacobian",
    "ellipsoid_volume",
    "error_ellipsoid",
    "estimate_covariance",
    "moment_covariance",
    "normalised_shape_jacobian",
    "parameter_change",
    "parameters_of",
]

Matrix = NDArray[np.float64]

#: Order of the estimate's parameters in :attr:`EstimateCovariance.parameters`: the
#: centre in the camera-1 frame (m), the depths ``Tz1, Tz2`` (m, the reference paper's "distance to
#: each camera"), ``theta_z``, ``theta_y`` of each view (rad), and ``a_s, b_s`` (m).
PARAMETERS = ("x", "y", "z", "depth1", "depth2", "theta_z1", "theta_z2", "theta_y1", "theta_y2", "a_s", "b_s")
# The angles among them: an axis is a line, so their differences are taken modulo pi.
_ANGLES = slice(PARAMETERS.index("theta_z1"), PARAMETERS.index("theta_y2") + 1)


def parameters_of(estimate: SpheroidEstimate) -> Matrix:
    """An estimate's ``PARAMETERS``, as a vector."""
    values = [*estimate.position_cam1.tolist(), *estimate.depths, *estimate.theta_z, *estimate.theta_y]
    return np.array([*values, *estimate.semi_axes])


def parameter_change(moved: SpheroidEstimate, base: Matrix) -> Matrix:
    """``parameters_of(moved) - base``, the angles' differences reduced into (-pi/2, pi/2]."""
    diff = parameters_of(moved) - base
    diff[_ANGLES] = np.remainder(diff[_ANGLES] + np.pi / 2, np.pi) - np.pi / 2
    return diff


# (i, j) of m_ij, in Moments order.
_ORDERS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))
# Cov[m_a, m_b] is the region moment of order (i_a + i_b, j_a + j_b): indices into S[j, i].
_SUM_I = np.array([[ia + ib for ib, _ in _ORDERS] for ia, _ in _ORDERS])
_SUM_J = np.array([[ja + jb for _, jb in _ORDERS] for _, ja in _ORDERS])

# Lattice frequencies |k| <= 3 for the quantisation sum, as unit normals and weights 1/(4 pi^2 |k|^3).
_K_MAX = 3
_LATTICE = np.array(
    [
        (i, j)
        for i in range(-_K_MAX, _K_MAX + 1)
        for j in range(-_K_MAX, _K_MAX + 1)
        if 0 < i * i + j * j <= _K_MAX * _K_MAX
    ],
    dtype=float,
)
_K_NORM = np.hypot(_LATTICE[:, 0], _LATTICE[:, 1])
_K_NORMALS = _LATTICE / _K_NORM[:, None]
_K_WEIGHTS = 1.0 / (4.0 * math.pi**2 * _K_NORM**3)
# sum_{k != 0} |k|^-3 over Z^2 = 4 zeta(3/2) beta(3/2) (zeta(1.5) = 2.6123753487, beta(1.5) = 0.8645026535).
_LATTICE_ZETA3 = 4.0 * 2.612375348685488 * 0.8645026534612020
# The tail |k| > 3 as a continuum: sum ~ (1 / K_eff) * integral over directions.
_K_EFF = 2.0 * math.pi / (_LATTICE_ZETA3 - float(np.sum(_K_NORM**-3.0)))
# Trapezoid points on the ellipse for the tail's line integral (spectrally accurate: periodic).
_TAIL_POINTS = 16
_TAIL_T = np.linspace(0.0, 2.0 * math.pi, _TAIL_POINTS, endpoint=False)
_TAIL_CS = np.stack([np.cos(_TAIL_T), np.sin(_TAIL_T)], axis=1)
_TAIL_SCALE = (2.0 * math.pi / _TAIL_POINTS) / (2.0 * math.pi**2 * _K_EFF)

_POWERS = np.arange(5.0)


class PixelNoise(NamedTuple):
    """Per-pixel noise of a thresholded image (see the module docstring)."""

    remove_prob: float  # P(a target pixel reads as background)
    add_prob: float  # P(a background pixel inside the window reads as target)
    quantisation: bool = True  # add the sub-pixel digitisation noise of a moving target

    @classmethod
    def from_flip_prob(cls, prob: float, *, quantisation: bool = True) -> PixelNoise:
        """The simulator's model: each pixel inverted with probability ``prob`` (``pixel_flip_prob``)."""
        return cls(prob, prob, quantisation)

    @classmethod
    def from_grey_noise(
        cls,
        sigma: float,
        threshold: int,
        target_level: float,
        background_level: float,
        *,
        quantisation: bool = True,
    ) -> PixelNoise:
        """Gaussian grey noise ``sigma`` (grey levels) on two-level pixels, then ``>= threshold``.

        The sensor rounds to integer levels, so a pixel reads as target iff
        ``level + noise >= threshold - 0.5``.
        """
        if not sigma > 0.0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        edge = threshold - 0.5
        scale = 1.0 / (sigma * math.sqrt(2.0))
        return cls(
            0.5 * math.erfc((target_level - edge) * scale),
            0.5 * math.erfc((edge - background_level) * scale),
            quantisation,
        )


class EstimateCovariance(NamedTuple):
    """The first-order covariance of one two-view estimate."""

    position: Matrix  # 3 x 3, the centre in the rig frame, m^2
    parameters: Matrix  # 11 x 11 in PARAMETERS order (position in the camera-1 frame)
    jacobian: Matrix  # 11 x 12: d(parameters) / d(moments of view 1, moments of view 2)
    estimate: SpheroidEstimate  # the estimate the covariance is linearised at


def _shape_of(moments: Moments | Sequence[float]) -> tuple[float, float, float, float, float, float]:
    """``(m00, u, v, E00, E01, E11)``: area, centroid and shape matrix (pixels) of raw moments."""
    m00, m10, m01, m20, m11, m02 = moments
    if not m00 > 0:
        raise ValueError(f"moments with m00 = {m00}: no target")
    # m00 * mu20 = m00 m20 - m10^2 is exact for the chip's integers (no cancellation).
    c20 = m20 * m00 - m10 * m10
    c11 = m11 * m00 - m10 * m01
    c02 = m02 * m00 - m01 * m01
    inv = 1.0 / m00
    s = 4.0 * inv * inv
    return float(m00), m10 * inv, m01 * inv, c20 * s, c11 * s, c02 * s


def _power_columns(values: Matrix) -> Matrix:
    """``values[:, None] ** (0, 1, 2, 3, 4)``."""
    return values[:, None] ** _POWERS


@functools.lru_cache(maxsize=8)
def _prefix_powers(width: int) -> Matrix:
    """``C[u, i] = sum_{u' < u} u'^i`` for ``u`` in ``0..width``: row sums of ``u^i`` in two lookups."""
    table = np.zeros((width + 1, 5))
    table[1:] = np.cumsum(_power_columns(np.arange(width, dtype=float)), axis=0)
    table.flags.writeable = False
    return table


def _flip_sums(
    shape: tuple[float, float, float, float, float, float],
    noise: PixelNoise,
    dilation_px: int,
    width: int,
    height: int,
) -> Matrix:
    """``S[j, i] = p_r (1 - p_r) sum_T0 v^j u^i + p_a (1 - p_a) sum_B v^j u^i`` (5 x 5).

    Rasterised by rows: the lattice points of the moment ellipse in a row form one
    interval (it is convex), and so do those of its square dilation (the union of the
    overlapping intervals of the ``2r + 1`` rows around, grown by ``r``); a row's
    sums of ``u^i`` are then differences of a prefix table.  The same pixels as a
    per-pixel raster followed by ``cv2.dilate``, at a fraction of the cost.
    """
    _, cu, cv, e00, e01, e11 = shape
    wr = noise.remove_prob * (1.0 - noise.remove_prob)
    wa = noise.add_prob * (1.0 - noise.add_prob)
    table = _prefix_powers(width)
    return _flip_sums_kernel(cu, cv, e00, e01, e11, dilation_px, width, height, wr - wa, wa, table)


_TABLE = types.Array(types.float64, 2, "C", readonly=True)  # _prefix_powers' (shared, read-only)


@kernel(
    types.void(types.float64[:, ::1], types.int64, types.float64, types.float64, types.float64, _TABLE),
)
def _add_row(sums, v, lo, hi, weight, table):
    """``sums[j, i] += weight v^j sum_{u = lo..hi} u^i`` (``table``: ``_prefix_powers``)."""
    a, b = int(lo), int(hi) + 1
    vj = weight
    for j in range(5):
        for i in range(5):
            sums[j, i] += vj * (table[b, i] - table[a, i])
        vj *= v


@kernel(
    types.float64[:, ::1](*[types.float64] * 5, *[types.int64] * 3, types.float64, types.float64, _TABLE),
)
def _flip_sums_kernel(cu, cv, e00, e01, e11, r, width, height, target_weight, window_weight, table):
    """``_flip_sums`` compiled (``drivers.kernels``): row intervals of the ellipse ``T0``, weighted
    ``target_weight``, and of its dilation ``W = T0 + B``, weighted ``window_weight``.  As
    numpy calls on ~40-row arrays this was ~60 us of call overhead, the longest slice of the
    loop's covariance work."""
    sums = np.zeros((5, 5))
    det = e00 * e11 - e01 * e01
    half_height = math.sqrt(e11)
    v0 = max(0, math.ceil(cv - half_height))
    v1 = min(height - 1, math.floor(cv + half_height))
    if v0 > v1:
        return sums
    n = v1 - v0 + 1
    left = np.empty(n)
    right = np.empty(n)
    for k in range(n):
        dv = (v0 + k) - cv
        # Row v of (d^T E^-1 d <= 1): u - cu in (e01 dv +- sqrt(det (e11 - dv^2))) / e11.
        half = math.sqrt(max(det / e11 - (det / (e11 * e11)) * (dv * dv), 0.0))
        mid = (e01 / e11) * dv + cu
        left[k] = max(math.ceil(mid - half), 0.0)
        right[k] = min(math.floor(mid + half), width - 1.0)
        if left[k] > right[k]:
            # a row without a lattice point (a tip, a thin slanted ellipse) must not feed the dilation
            left[k], right[k] = math.inf, -math.inf
        elif target_weight != 0.0:
            _add_row(sums, v0 + k, left[k], right[k], target_weight, table)
    if window_weight == 0.0:
        return sums
    # window row j: the union of the target rows j - r .. j + r, grown by r and clipped
    for j in range(max(0, v0 - r), min(height - 1, v1 + r) + 1):
        lo, hi = math.inf, -math.inf
        for k in range(max(0, j - r - v0), min(n - 1, j + r - v0) + 1):
            lo, hi = min(lo, left[k]), max(hi, right[k])
        lo, hi = max(lo - r, 0.0), min(hi + r, width - 1.0)
        if lo <= hi:
            _add_row(sums, j, lo, hi, window_weight, table)
    return sums


def _quantisation_sums(shape: tuple[float, float, float, float, float, float]) -> Matrix:
    """``S[j, i] = sum_points w v^j u^i`` of the stationary-phase model (module docstring)."""
    _, cu, cv, e00, e01, e11 = shape
    det = e00 * e11 - e01 * e01
    nx, ny = _K_NORMALS[:, 0], _K_NORMALS[:, 1]
    enx = e00 * nx + e01 * ny  # E n
    eny = e01 * nx + e11 * ny
    nen = nx * enx + ny * eny
    root = np.sqrt(nen)
    w = _K_WEIGHTS * det / (nen * root)  # rho / (4 pi^2 |k|^3), rho = det E / (n^T E n)^(3/2)
    # The tail: trapezoid on the boundary c + L (cos t, sin t), L L^T = E (Cholesky), ds = |L t'| dt.
    l00 = math.sqrt(e00)
    l10 = e01 / l00
    l11 = math.sqrt(det) / l00
    cos_t, sin_t = _TAIL_CS[:, 0], _TAIL_CS[:, 1]
    ds = np.hypot(l00 * sin_t, l11 * cos_t - l10 * sin_t)
    dx, dy = enx / root, eny / root
    u = np.concatenate([cu + dx, cu - dx, cu + l00 * cos_t])
    v = np.concatenate([cv + dy, cv - dy, cv + l10 * cos_t + l11 * sin_t])
    weights = np.concatenate([w, w, ds * _TAIL_SCALE])
    return (_power_columns(v) * weights[:, None]).T @ _power_columns(u)


def moment_covariance(
    moments: Moments | Sequence[float],
    noise: PixelNoise,
    *,
    dilation_px: int,
    width: int,
    height: int,
) -> Matrix:
    """The 6 x 6 covariance of one window's raw moments, ``Moments`` order, pixels.

    ``moments``: the observed raw moments (evaluated there: first order).
    ``dilation_px``: the self-window's dilation radius ``r`` (``board.dilation_px``; pass
    ``max(width, height)`` for a frame whose window was the whole frame, ``REACQUIRING``).
    ``width``, ``height``: the frame, which clips the window.  Flip and
    quantisation terms as derived in the module docstring.  ``ValueError`` for
    ``m00 <= 0`` or a blob without area (a line: the moment ellipse is degenerate).
    """
    shape = _shape_of(moments)
    _, _, _, e00, e01, e11 = shape
    if not (e00 > 0.0 and e00 * e11 - e01 * e01 > 0.0):
        raise ValueError("moments of a blob without area: no moment ellipse to model")
    sums = np.zeros((5, 5))
    if noise.remove_prob > 0.0 or noise.add_prob > 0.0:
        sums += _flip_sums(shape, noise, dilation_px, width, height)
    if noise.quantisation:
        sums += _quantisation_sums(shape)
    return sums[_SUM_J, _SUM_I]


def _moment_rows(moments: Moments | Sequence[float]) -> list[list[float]]:
    """``d(u, v, E00, E01, E11) / d(m00, m10, m01, m20, m11, m02)`` in pixels, as rows."""
    m00, u, v, _, _, _ = _shape_of(moments)
    _, _, _, m20, m11, m02 = moments
    inv = 1.0 / m00
    mean20, mean11, mean02 = m20 * inv, m11 * inv, m02 * inv
    return [
        [-u * inv, inv, 0.0, 0.0, 0.0, 0.0],
        [-v * inv, 0.0, inv, 0.0, 0.0, 0.0],
        [4.0 * (2.0 * u * u - mean20) * inv, -8.0 * u * inv, 0.0, 4.0 * inv, 0.0, 0.0],
        [4.0 * (2.0 * u * v - mean11) * inv, -4.0 * v * inv, -4.0 * u * inv, 0.0, 4.0 * inv, 0.0],
        [4.0 * (2.0 * v * v - mean02) * inv, 0.0, -8.0 * v * inv, 0.0, 0.0, 4.0 * inv],
    ]


def _normalise_rows(k_inv: Matrix | Sequence[Sequence[float]]) -> list[list[float]]:
    """``d(x, y, F00, F01, F11) / d(u, v, E00, E01, E11)``: ``(x, y) = A (u, v) + b``, ``F = A E A^T``."""
    rows = k_inv.tolist() if hasattr(k_inv, "tolist") else k_inv
    (p00, p01, _), (p10, p11, _) = rows[0], rows[1]
    return [
        [p00, p01, 0.0, 0.0, 0.0],
        [p10, p11, 0.0, 0.0, 0.0],
        [0.0, 0.0, p00 * p00, 2.0 * p00 * p01, p01 * p01],
        [0.0, 0.0, p00 * p10, p00 * p11 + p01 * p10, p01 * p11],
        [0.0, 0.0, p10 * p10, 2.0 * p10 * p11, p11 * p11],
    ]


def normalised_shape_jacobian(
    moments: Moments | Sequence[float], k_inv: Matrix | Sequence[Sequence[float]]
) -> Matrix:
    """``d(x, y, F00, F01, F11) / d(m00, m10, m01, m20, m11, m02)``, 5 x 6.

    ``(x, y)`` the normalised centroid and ``F = A E A^T`` the normalised shape
    matrix (``A`` the top-left 2 x 2 of ``k_inv``): ``normalise_ellipse``'s
    centre and shape, which stay defined for a round blob.
    """
    return np.array(_normalise_rows(k_inv)) @ np.array(_moment_rows(moments))


def _eigen_rows(e: Ellipse) -> list[list[float]] | None:
    """``d(x, y, a, b, theta) / d(x, y, F00, F01, F11)`` at the normalised ellipse ``e`` (rows), or None.

    None when the derivative does not exist: a round ellipse (``theta`` undefined)
    or a line (``b = 0``).
    """
    if not e.oriented or not e.b > 0.0:
        return None
    c, s = math.cos(e.theta), math.sin(e.theta)
    a2, b2 = e.a * e.a, e.b * e.b
    half_diff = 0.5 * (a2 - b2) * (c * c - s * s)  # (F00 - F11) / 2
    f01 = (a2 - b2) * c * s
    r = 0.5 * (a2 - b2)  # hypot(half_diff, f01)
    dr = (0.5 * half_diff / r, f01 / r, -0.5 * half_diff / r)
    ka, kb = 0.5 / e.a, 0.5 / e.b
    kt = 0.5 / (r * r)
    return [
        [1.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, ka * (0.5 + dr[0]), ka * dr[1], ka * (0.5 + dr[2])],
        [0.0, 0.0, kb * (0.5 - dr[0]), -kb * dr[1], kb * (0.5 - dr[2])],
        [0.0, 0.0, -0.5 * kt * f01, kt * half_diff, 0.5 * kt * f01],
    ]


def ellipse_jacobian(
    moments: Moments | Sequence[float], k_inv: Matrix | Sequence[Sequence[float]]
) -> Matrix | None:
    """``d(x, y, a, b, theta) / d(moments)`` of the normalised ellipse, 5 x 6; None if round or a line."""
    raw = ellipse_from_moments(moments)
    if raw is None:
        return None
    eig = _eigen_rows(normalise_ellipse(raw, k_inv))
    return None if eig is None else np.array(eig) @ normalised_shape_jacobian(moments, k_inv)


def _spheroid_jacobian(
    e1: Ellipse, e2: Ellipse, r_b: Sequence[Sequence[float]], t_b: Sequence[float], est: SpheroidEstimate
) -> Matrix:
    """``d(PARAMETERS) / d(x1, y1, a1, b1, theta1, x2, y2, a2, b2, theta2)``, 11 x 10.

    Both ellipses oriented (so ``theta_z_i = theta_i``); the intermediates are
    those of ``estimate_spheroid``, recomputed.  Plain floats: most entries are
    structurally zero (the depths see only the centroids, ``theta_y`` only the angles).
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r_b
    tx, ty, tz = t_b
    u1, v1, u2, v2 = e1.u, e1.v, e2.u, e2.v
    tz1, tz2 = est.depths
    jac = np.zeros((11, 10))

    # --- depths and position: inputs u1 (0), v1 (1), u2 (5), v2 (6) ---
    # Least squares A z = -t, A = [p, -q2]: N dz = -dA^T g - A^T dA z, N = A^T A, g = A z + t.
    p0, p1, p2 = r00 * u1 + r01 * v1 + r02, r10 * u1 + r11 * v1 + r12, r20 * u1 + r21 * v1 + r22
    pp = p0 * p0 + p1 * p1 + p2 * p2
    qq = u2 * u2 + v2 * v2 + 1.0
    pq = p0 * u2 + p1 * v2 + p2
    inv_det = 1.0 / (pp * qq - pq * pq)
    g0, g1, g2 = p0 * tz1 + tx - u2 * tz2, p1 * tz1 + ty - v2 * tz2, p2 * tz1 + tz - tz2
    # (input, d p = the column of R_b, d q1)
    for index, c0, c1, c2, dq_x, dq_y in ((0, r00, r10, r20, 1.0, 0.0), (1, r01, r11, r21, 0.0, 1.0)):
        rhs1 = -(c0 * g0 + c1 * g1 + c2 * g2) - tz1 * (p0 * c0 + p1 * c1 + p2 * c2)
        rhs2 = tz1 * (u2 * c0 + v2 * c1 + c2)
        dz1 = (qq * rhs1 + pq * rhs2) * inv_det
        dz2 = (pq * rhs1 + pp * rhs2) * inv_det
        dg0 = c0 * tz1 + p0 * dz1 - u2 * dz2
        dg1 = c1 * tz1 + p1 * dz1 - v2 * dz2
        dg2 = c2 * tz1 + p2 * dz1 - dz2
        jac[3, index], jac[4, index] = dz1, dz2
        # X = Tz1 q1 - R_b^T g / 2
        jac[0, index] = dz1 * u1 + tz1 * dq_x - 0.5 * (r00 * dg0 + r10 * dg1 + r20 * dg2)
        jac[1, index] = dz1 * v1 + tz1 * dq_y - 0.5 * (r01 * dg0 + r11 * dg1 + r21 * dg2)
        jac[2, index] = dz1 - 0.5 * (r02 * dg0 + r12 * dg1 + r22 * dg2)
    for index, pk, gk, qk, ex, ey in ((5, p0, g0, u2, 1.0, 0.0), (6, p1, g1, v2, 0.0, 1.0)):
        rhs1, rhs2 = pk * tz2, gk - qk * tz2
        dz1 = (qq * rhs1 + pq * rhs2) * inv_det
        dz2 = (pq * rhs1 + pp * rhs2) * inv_det
        dg0 = p0 * dz1 - u2 * dz2 - ex * tz2
        dg1 = p1 * dz1 - v2 * dz2 - ey * tz2
        dg2 = p2 * dz1 - dz2
        jac[3, index], jac[4, index] = dz1, dz2
        jac[0, index] = dz1 * u1 - 0.5 * (r00 * dg0 + r10 * dg1 + r20 * dg2)
        jac[1, index] = dz1 * v1 - 0.5 * (r01 * dg0 + r11 * dg1 + r21 * dg2)
        jac[2, index] = dz1 - 0.5 * (r02 * dg0 + r12 * dg1 + r22 * dg2)

    # --- theta_z = theta (oriented), theta_y: inputs theta1 (4), theta2 (9) ---
    jac[5, 4] = jac[6, 9] = 1.0
    th_z1, th_z2 = est.theta_z
    cz1, sz1 = math.cos(th_z1), math.sin(th_z1)
    cz2, sz2 = math.cos(th_z2), math.sin(th_z2)
    w0, w1, w2 = r00 * cz1 + r01 * sz1, r10 * cz1 + r11 * sz1, r20 * cz1 + r21 * sz1  # R_b Rz(th_z1) e_x
    wd0, wd1, wd2 = -r00 * sz1 + r01 * cz1, -r10 * sz1 + r11 * cz1, -r20 * sz1 + r21 * cz1  # its d/d theta1
    n0, n1, n2 = cz2 * w0 + sz2 * w1, -sz2 * w0 + cz2 * w1, w2
    a0, a1, a2 = cz2 * r02 + sz2 * r12, -sz2 * r02 + cz2 * r12, r22
    th_y1, th_y2 = est.theta_y
    cy1, sy1 = math.cos(th_y1), math.sin(th_y1)
    cy2, sy2 = math.cos(th_y2), math.sin(th_y2)
    vx = n0 * cy1 - a0 * sy1
    vz = n2 * cy1 - a2 * sy1
    inv_na = 1.0 / (n1 * n1 + a1 * a1)
    inv_v = 1.0 / (vx * vx + vz * vz)
    # (d n, d a) / d theta1 (a does not depend on it) and / d theta2 (rotation of both about z).
    for index, dn0, dn1, dn2, da0, da1 in (
        (4, cz2 * wd0 + sz2 * wd1, -sz2 * wd0 + cz2 * wd1, wd2, 0.0, 0.0),
        (9, n1, -n0, 0.0, a1, -a0),
    ):
        dty1 = (a1 * dn1 - n1 * da1) * inv_na  # theta_y1 = atan2(n1, a1)
        dvx = dn0 * cy1 - da0 * sy1 - (n0 * sy1 + a0 * cy1) * dty1
        dvz = dn2 * cy1 - (n2 * sy1 + a2 * cy1) * dty1  # a2 = r22 is constant
        jac[7, index] = dty1
        jac[8, index] = (vz * dvx - vx * dvz) * inv_v  # theta_y2 = atan2(-vz, vx)

    # --- semi-axes: bs = (b1 Tz1 + b2 Tz2) / 2, as^2 = (ae1^2 + ae2^2 - bs^2 S) / W ---
    a_s, bs = est.semi_axes
    b1, b2, ea1, ea2 = e1.b, e2.b, e1.a, e2.a
    ae1, ae2 = ea1 * tz1, ea2 * tz2
    s_sum = sy1 * sy1 + sy2 * sy2
    w_sum = cy1 * cy1 + cy2 * cy2
    as2 = (ae1 * ae1 + ae2 * ae2 - bs * bs * s_sum) / w_sum
    d_tz1, d_tz2 = jac[3].tolist(), jac[4].tolist()
    d_ty1, d_ty2 = jac[7].tolist(), jac[8].tolist()
    d_bs = [0.5 * (b1 * x1 + b2 * x2) for x1, x2 in zip(d_tz1, d_tz2, strict=True)]
    d_bs[3] += 0.5 * tz1
    d_bs[8] += 0.5 * tz2
    # W d(as^2) = 2 ae1 d ae1 + 2 ae2 d ae2 - 2 bs S d bs + (as^2 - bs^2) d S, with d W = -d S.
    k1, k2, kb = 2.0 * ae1 * ea1, 2.0 * ae2 * ea2, 2.0 * bs * s_sum
    ky1, ky2 = 2.0 * (as2 - bs * bs) * sy1 * cy1, 2.0 * (as2 - bs * bs) * sy2 * cy2
    d_as2 = [
        k1 * x1 + k2 * x2 - kb * xb + ky1 * y1 + ky2 * y2
        for x1, x2, xb, y1, y2 in zip(d_tz1, d_tz2, d_bs, d_ty1, d_ty2, strict=True)
    ]
    d_as2[2] += 2.0 * ae1 * tz1
    d_as2[7] += 2.0 * ae2 * tz2
    # a_s = sqrt(max(as2, 0)): no derivative where the estimator clamps it.
    jac[9] = d_as2
    jac[9] *= 0.5 / (a_s * w_sum) if a_s > 0.0 else math.nan
    jac[10] = d_bs
    return jac


def estimate_covariance(
    m1: Moments | Sequence[float],
    m2: Moments | Sequence[float],
    cov1: Matrix,
    cov2: Matrix,
    k_inv1: Matrix | Sequence[Sequence[float]],
    k_inv2: Matrix | Sequence[Sequence[float]],
    r_b: Matrix | Sequence[Sequence[float]],
    t_b: Matrix | Sequence[float],
    pose1: Pose,
) -> EstimateCovariance | None:
    """The covariance of the two-view estimate from the raw moments of both views.

    ``m1``, ``m2``: raw moments (pixels) of view 1 and 2, ``cov1``, ``cov2`` their
    6 x 6 covariances (:func:`moment_covariance`); ``k_inv1``, ``k_inv2``: the
    inverse intrinsic matrices; ``(r_b, t_b)``: camera 1 -> camera 2 at the frames'
    exposure (as for ``estimate_spheroid``); ``pose1``: ``T_rig<-cam1``, which turns
    the position covariance into the rig frame (``R1 Sigma R1^T``; the rig poses
    are taken as exact).  The estimate is recomputed with ``estimate_spheroid``
    and returned with the covariance.

    Returns None where ``estimate_spheroid`` does, and where first order has no
    answer: a round image (``theta`` undefined) or a line-like blob in either
    view.  Where the estimator clamps ``a_s`` to 0 its row and column are NaN.
    """
    raw1, raw2 = ellipse_from_moments(m1), ellipse_from_moments(m2)
    if raw1 is None or raw2 is None:
        return None
    e1, e2 = normalise_ellipse(raw1, k_inv1), normalise_ellipse(raw2, k_inv2)
    est = estimate_spheroid(e1, e2, r_b, t_b)
    eig1, eig2 = _eigen_rows(e1), _eigen_rows(e2)
    if est is None or eig1 is None or eig2 is None:
        return None
    r_rows = r_b.tolist() if hasattr(r_b, "tolist") else r_b
    t_list = t_b.tolist() if hasattr(t_b, "tolist") else t_b
    sph = _spheroid_jacobian(e1, e2, r_rows, t_list, est)
    # Both views at once, block-diagonal: (eigen 10 x 10) (normalise 10 x 10) (moments 10 x 12).
    z5, z6 = [0.0] * 5, [0.0] * 6
    eig = [row + z5 for row in eig1] + [z5 + row for row in eig2]
    norm = [row + z5 for row in _normalise_rows(k_inv1)] + [z5 + row for row in _normalise_rows(k_inv2)]
    mom = [row + z6 for row in _moment_rows(m1)] + [z6 + row for row in _moment_rows(m2)]
    jac = sph @ (np.array(eig) @ (np.array(norm) @ np.array(mom)))
    cov_in = np.zeros((12, 12))
    cov_in[:6, :6] = cov1
    cov_in[6:, 6:] = cov2
    params = jac @ cov_in @ jac.T
    rot = pose1.rotation
    position = rot @ params[:3, :3] @ rot.T
    return EstimateCovariance(position, params, jac, est)


def error_ellipsoid(cov: Matrix, sigma: float = 3.0) -> tuple[Matrix, Matrix]:
    """``(semi_axes, axes)`` of the ``sigma``-ellipsoid ``x^T cov^-1 x = sigma^2``.

    ``semi_axes`` descending (``sigma sqrt(eigenvalue)``), ``axes`` the unit
    directions as columns in the same order.  ``ValueError`` for a covariance
    that is not symmetric positive semi-definite (to rounding).
    """
    cov = np.asarray(cov, dtype=float)
    # Symmetric to rounding of the matrix's own scale: R P R^T is not bit-symmetric, and an entry
    # that nearly cancels (2.5e-12 beside 4.7e-6) differs from its mirror by more than 1e-9 of
    # itself (a pty-rig run's summary once failed on exactly that).
    if (
        cov.ndim != 2
        or cov.shape[0] != cov.shape[1]
        or not np.allclose(cov, cov.T, rtol=0.0, atol=1e-9 * float(np.abs(cov).max(initial=0.0)))
    ):
        raise ValueError("a covariance must be a symmetric square matrix")
    values, vectors = np.linalg.eigh(cov)
    if values[0] < -1e-9 * max(values[-1], 0.0):
        raise ValueError(f"covariance not positive semi-definite (eigenvalue {values[0]:.3g})")
    order = slice(None, None, -1)
    return sigma * np.sqrt(np.clip(values[order], 0.0, None)), vectors[:, order]


def ellipsoid_volume(cov: Matrix, sigma: float = 3.0) -> float:
    """Volume of the ``sigma``-ellipsoid of ``cov`` (n-dimensional; m^3 for a 3 x 3 position covariance).

    ``pi^(n/2) / Gamma(n/2 + 1) * prod(semi_axes)``.
    """
    semi_axes, _ = error_ellipsoid(cov, sigma)
    n = len(semi_axes)
    return math.pi ** (0.5 * n) / math.gamma(0.5 * n + 1.0) * float(np.prod(semi_axes))


def _warm_up() -> None:
    """Call the compiled raster once at import: a dispatcher's first call fills its type caches
    (~0.3 ms, ``drivers.kernels``), which must not land in a cycle's covariance slice."""
    _flip_sums((100.0, 10.0, 10.0, 20.0, 1.0, 10.0), PixelNoise(1e-3, 1e-3), 1, 32, 32)


_warm_up()
