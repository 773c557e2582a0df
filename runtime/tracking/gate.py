"""The plausibility gate: which two-view estimates a run may believe, and why not the others.

The spheroid step (``runtime.tracking.spheroid``) answers whatever it is asked.  Given a
truncated blob, an ill-conditioned pair or a wrong association it still returns numbers, and
the perspective correction (``runtime.tracking.perspective``) built on a wild shape moves the
position by decimetres: a head held at its pan limit, the target half out of the image, gave
semi-axes of kilometres and 20-50 % position errors in a run that reported no fault.  (Heads
that do not look at the target are the spheroid step's own refusal, ``no_solution``: see
``tracking.min_vergence_ratio``.)  Each check here is a few float comparisons, about 4 us a
cycle in all; the first that fails names the estimate's rejection:

``rejected_border``
    the target touches a view's image border: its blob is truncated, so its moments describe
    a part of it.  A blob's moment ellipse reaches as far as the blob does, and a cut one's
    reaches past the cut, so the test is the box of the ellipse (``u +- 2 sigma_u``,
    ``v +- 2 sigma_v`` from the window's moments) coming within ``border_margin_px`` of the
    image's edge.  The chip reports no border flag (``drivers.types.WindowFlags``), so the
    host tells from the moments.  Checked before solving.
``rejected_shape``
    a semi-axis outside ``[min_semi_axis_m, max_semi_axis_m]``;
``rejected_depth``
    a depth (either camera's) outside ``[min_depth_m, max_depth_m]``;
``rejected_parallel_rays``
    the two centroid rays closer to parallel than ``min_ray_angle_rad``: the depths'
    conditioning (depth error ~ centroid error / ray angle).  ``spheroid.MIN_RAY_SIN2``
    (1 microradian) only keeps its normal equations solvable.
    These three are checked on the pair's first solution, before the perspective
    correction builds on its shape, and again on the corrected one.
``rejected_jump``
    the position is out of reach of the last accepted estimate: further than
    ``max_target_speed_m_s * dt + jump_tolerance_m`` from it (the tolerance covers the pairs'
    noise, which at 1 kHz swamps any speed or acceleration a single step could show: successive
    estimates of the mock rig move 4 mm at most).  The re-acquire rule, so that one bad
    estimate cannot hold out the good ones after it: an estimate within reach of the one
    rejected just before it is accepted (two in a row that agree are believed, whatever came
    before), and a last accepted estimate older than ``vision_timeout_s`` (the target was lost,
    or every pair rejected) is nothing to jump from.  Only the last accepted estimate and the
    last rejected for a jump are remembered.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

from drivers.types import Moments
from runtime.tracking.ellipse import Ellipse
from runtime.tracking.spheroid import SpheroidEstimate

REJECTIONS = {
    "rejected_border": "the target touched an image border (a truncated blob)",
    "rejected_shape": "semi-axes outside tracking.min_semi_axis_m .. max_semi_axis_m",
    "rejected_depth": "a depth outside tracking.min_depth_m .. max_depth_m",
    "rejected_parallel_rays": "the two centroid rays nearer parallel than tracking.min_ray_angle_rad",
    "rejected_jump": "a jump from the last accepted estimate faster than tracking.max_target_speed_m_s",
}
"""The gate's rejections: counter name -> what it means (``TrackingTask.counters``)."""


class Blob(Protocol):
    """What the border check reads of a view's sighting (``runtime.pipeline.Sighting``)."""

    @property
    def pixel_ellipse(self) -> Ellipse: ...

    @property
    def moments(self) -> Moments: ...


class GateLimits(NamedTuple):
    """The bounds of a plausible estimate (the ``[tracking]`` keys of the same names)."""

    min_semi_axis_m: float
    max_semi_axis_m: float
    min_depth_m: float
    max_depth_m: float
    min_ray_angle_rad: float
    max_target_speed_m_s: float
    jump_tolerance_m: float
    border_margin_px: float
    vision_timeout_s: float  # an accepted estimate older than this is no reference for a jump


class PlausibilityGate:
    """The checks of the module docstring, for one run: ``border`` before solving, ``implausible``
    on each solution, ``follow`` last (it remembers the estimates it lets through)."""

    def __init__(self, limits: GateLimits, image_sizes: tuple[tuple[int, int], tuple[int, int]]) -> None:
        """``image_sizes``: (width, height) in pixels of each view's image, in view order."""
        self.limits = limits
        margin = limits.border_margin_px
        # per view: the lowest u or v a blob's box may reach, and the highest u, v (pixel centres at
        # integers: the image spans -0.5 .. width - 0.5)
        self._edges = tuple(
            (margin - 0.5, width - 0.5 - margin, height - 0.5 - margin) for width, height in image_sizes
        )
        self._min_ray_sin2 = math.sin(limits.min_ray_angle_rad) ** 2
        self._last: tuple[float, float, float, float] | None = None  # time, x, y, z of the last accepted
        self._candidate: tuple[float, float, float, float] | None = None  # and of the last jump-rejected

    def border(self, first: Blob, second: Blob) -> str | None:
        """``rejected_border`` if either view's blob (in view order) comes near its image's edge."""
        edges1, edges2 = self._edges
        if _near_edge(first, *edges1) or _near_edge(second, *edges2):
            return "rejected_border"
        return None

    def implausible(self, estimate: SpheroidEstimate) -> str | None:
        """``rejected_shape``, ``rejected_depth`` or ``rejected_parallel_rays``, or None."""
        limits = self.limits
        a_s, b_s = estimate.semi_axes
        if not (
            limits.min_semi_axis_m <= b_s <= limits.max_semi_axis_m
            and limits.min_semi_axis_m <= a_s <= limits.max_semi_axis_m
        ):
            return "rejected_shape"
        depth1, depth2 = estimate.depths
        if not (
            limits.min_depth_m <= depth1 <= limits.max_depth_m
            and limits.min_depth_m <= depth2 <= limits.max_depth_m
        ):
            return "rejected_depth"
        if not estimate.ray_sin2 >= self._min_ray_sin2:
            return "rejected_parallel_rays"
        return None

    def follow(self, time: float, position: tuple[float, float, float]) -> str | None:
        """``rejected_jump`` if ``position`` (rig frame, m) at ``time`` (s) is out of reach of the last
        accepted estimate and of the one rejected just before it (module docstring); else None,
        and the estimate is the one the next are measured from (the last check: it is accepted)."""
        last = self._last
        if (
            last is not None
            and 0.0 <= time - last[0] <= self.limits.vision_timeout_s
            and not self._reaches(last, time, position)
            and not self._reaches(self._candidate, time, position)
        ):
            self._candidate = (time, position[0], position[1], position[2])
            return "rejected_jump"
        self._last = (time, position[0], position[1], position[2])
        self._candidate = None
        return None

    def _reaches(
        self,
        origin: tuple[float, float, float, float] | None,
        time: float,
        position: tuple[float, float, float],
    ) -> bool:
        """``position`` at ``time`` lies within ``max_target_speed_m_s * dt + jump_tolerance_m`` of
        ``origin``."""
        if origin is None:
            return False
        t0, x0, y0, z0 = origin
        reach = self.limits.max_target_speed_m_s * abs(time - t0) + self.limits.jump_tolerance_m
        dx, dy, dz = position[0] - x0, position[1] - y0, position[2] - z0
        return dx * dx + dy * dy + dz * dz <= reach * reach


def _near_edge(blob: Blob, low: float, high_u: float, high_v: float) -> bool:
    """The box of ``blob``'s ellipse (half-sizes 2 sigma_u, 2 sigma_v) reaches below ``low`` or
    above ``high_u``, ``high_v`` (pixels)."""
    moments, ellipse = blob.moments, blob.pixel_ellipse
    u, v, inv = ellipse.u, ellipse.v, 1.0 / moments.m00
    # the room to the nearer edge, against the half-size (squared: no sqrt)
    du = u - low if u - low < high_u - u else high_u - u
    dv = v - low if v - low < high_v - v else high_v - v
    if du < 0.0 or dv < 0.0:
        return True
    return du * du < 4.0 * (moments.m20 * inv - u * u) or dv * dv < 4.0 * (moments.m02 * inv - v * v)
