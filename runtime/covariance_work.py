"""The first-order covariance of the 3D estimates, computed a slice a cycle.

For one estimate in every ``tracking.covariance_every`` (when none is running) a job starts:
the two views' moment covariances (``runtime.tracking.uncertainty``, the boards' pixel noise
inside their self-windows), their propagation through the estimator the tracker uses (the
perspective-corrected one: ``runtime.tracking.perspective``), and on a calibrated rig the
calibration files' own sigma (``runtime.tracking.calibration_uncertainty``).  The job is a
generator the loop advances once a cycle (``advance``), a few tens of microseconds each, so
that ~0.5 ms of work never lands in one cycle; the estimates carry the newest result.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import TYPE_CHECKING, NamedTuple

from drivers.geometry import Pose
from runtime.calibration.rig_geometry import calibration_sigma
from runtime.config import RigConfig
from runtime.tracking.calibration_uncertainty import calibration_covariance_steps
from runtime.tracking.perspective import corrected_covariance_steps, self_corrected_estimate
from runtime.tracking.spheroid import estimate_spheroid
from runtime.tracking.uncertainty import (
    EstimateCovariance,
    PixelNoise,
    estimate_covariance,
    moment_covariance,
)

if TYPE_CHECKING:
    from runtime.pipeline import Sighting, ViewTracker


class Uncertainty(NamedTuple):
    """A first-order covariance and the estimate it was computed for (a few cycles earlier)."""

    time: float  # that estimate's time, s
    position: tuple[float, float, float]  # that estimate's position, rig frame, m
    covariance: EstimateCovariance


class CovarianceWork:
    """The running covariance job and its newest result (module docstring)."""

    def __init__(self, rig: RigConfig, views: tuple[ViewTracker, ViewTracker]) -> None:
        tracking = rig.tracking
        self.views = views
        self.every = tracking.covariance_every
        self.perspective_correction = tracking.perspective_correction
        self.moment_noise = PixelNoise.from_flip_prob(tracking.moment_noise_flip_prob)
        self.window_px = tracking.moment_noise_window_px
        # the calibration files' own sigma, added to every covariance (none for the rig file's numbers)
        self.calibration_sigma = calibration_sigma(rig)
        self.latest: Uncertainty | None = None
        self.failures = 0  # first order had no answer (a round or line-like image)
        self._job: Generator[None, None, Uncertainty | None] | None = None

    def offer(
        self,
        estimates: int,
        s1: Sighting,
        s2: Sighting,
        baseline: Pose,
        pose1: Pose,
        time: float,
        xyz: tuple[float, float, float],
    ) -> None:
        """The ``estimates``-th estimate (from ``s1``, ``s2`` at ``baseline``): start its job if it
        is one in ``every`` and none is running."""
        if self.every and self._job is None and (estimates - 1) % self.every == 0:
            self._job = self._job_of(s1, s2, baseline, pose1, time, xyz)

    def advance(self) -> None:
        """One slice of the running job, if there is one."""
        if self._job is None:
            return
        try:
            next(self._job)
        except StopIteration as done:
            self._job = None
            if done.value is None:
                self.failures += 1
            else:
                self.latest = done.value

    def _job_of(
        self,
        s1: Sighting,
        s2: Sighting,
        baseline: Pose,
        pose1: Pose,
        time: float,
        xyz: tuple[float, float, float],
    ) -> Generator[None, None, Uncertainty | None]:
        first, second = self.views
        covariances = []
        for sighting, view in ((s1, first), (s2, second)):
            size = view.intrinsics
            try:
                covariances.append(
                    moment_covariance(
                        sighting.moments,
                        self.moment_noise,
                        dilation_px=max(size.width, size.height) if sighting.whole_frame else self.window_px,
                        width=size.width,
                        height=size.height,
                    )
                )
            except ValueError:
                return None
            yield
        arguments = (s1.moments, s2.moments, *covariances, first.k_inv, second.k_inv)
        geometry = (baseline.rotation, baseline.translation, pose1)
        if self.perspective_correction:
            result = yield from corrected_covariance_steps(*arguments, *geometry)
        else:
            result = estimate_covariance(*arguments, *geometry)
        if result is None:
            return None
        if self.calibration_sigma.any():
            calibration = yield from calibration_covariance_steps(
                (s1.pixel_ellipse, s2.pixel_ellipse),
                (first.intrinsics, second.intrinsics),
                baseline.rotation,
                baseline.translation,
                self.calibration_sigma,
                self_corrected_estimate if self.perspective_correction else estimate_spheroid,
            )
            if calibration is None:
                return None
            parameters = result.parameters + calibration
            rotation = pose1.rotation
            position = rotation @ parameters[:3, :3] @ rotation.T
            result = result._replace(position=position, parameters=parameters)
        return Uncertainty(time, xyz, result)
