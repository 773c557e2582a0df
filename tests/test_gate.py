"""The plausibility gate's checks, each on its own: border, shape, depth, rays, jumps."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest

from drivers.types import Moments
from runtime.config import mock_rig
from runtime.tracking.ellipse import Ellipse, ellipse_from_moments
from runtime.tracking.gate import REJECTIONS, GateLimits, PlausibilityGate
from runtime.tracking.spheroid import SpheroidEstimate

SIZE = (128, 128)


def _limits(**changes: float) -> GateLimits:
    tracking = mock_rig().tracking
    limits = GateLimits(*(getattr(tracking, name) for name in GateLimits._fields))
    return limits._replace(**changes)


def _gate(**changes: float) -> PlausibilityGate:
    return PlausibilityGate(_limits(**changes), (SIZE, SIZE))


class Blob(NamedTuple):
    pixel_ellipse: Ellipse
    moments: Moments


def _disk(u0: float, v0: float, radius: float) -> Blob:
    """The blob of a disk's pixels that lie inside the 128 x 128 image (cut by its edges)."""
    us, vs = np.meshgrid(np.arange(SIZE[0]), np.arange(SIZE[1]))
    inside = (us - u0) ** 2 + (vs - v0) ** 2 <= radius**2
    u, v = us[inside].astype(np.int64), vs[inside].astype(np.int64)
    m = Moments(
        int(inside.sum()),
        int(u.sum()),
        int(v.sum()),
        int((u * u).sum()),
        int((u * v).sum()),
        int((v * v).sum()),
    )
    ellipse = ellipse_from_moments(m)
    assert ellipse is not None
    return Blob(ellipse, m)


def _estimate(
    semi_axes: tuple[float, float] = (0.1, 0.05),
    depths: tuple[float, float] = (0.8, 0.8),
    ray_angle: float = 0.12,
) -> SpheroidEstimate:
    return SpheroidEstimate(
        np.array((0.0, 0.0, depths[0])),
        depths,
        0.0,
        (0.5, 0.5),
        (0.3, 0.3),
        semi_axes,
        np.array((1.0, 0.0, 0.0)),
        math.sin(ray_angle) ** 2,
    )


def test_every_rejection_is_described() -> None:
    assert all(name.startswith("rejected_") and text for name, text in REJECTIONS.items())


def test_a_blob_inside_the_image_passes_the_border_check() -> None:
    gate = _gate()
    centre = _disk(63.5, 63.5, 25.0)
    assert gate.border(centre, centre) is None
    assert gate.border(centre, _disk(27.0, 63.5, 25.0)) is None  # 1.5 px clear of the left edge


@pytest.mark.parametrize(
    ("u0", "v0"),
    [
        (20.0, 63.5),  # cut by the left edge
        (110.0, 63.5),  # the right
        (63.5, 5.0),  # the top
        (63.5, 127.0),  # the bottom, half out
        (25.0, 63.5),  # touching it, not cut
    ],
)
def test_a_blob_cut_by_or_touching_an_edge_is_rejected(u0: float, v0: float) -> None:
    gate = _gate()
    centre = _disk(63.5, 63.5, 25.0)
    assert gate.border(centre, _disk(u0, v0, 25.0)) == "rejected_border"
    assert gate.border(_disk(u0, v0, 25.0), centre) == "rejected_border"


def test_the_border_margin_is_the_rigs() -> None:
    near = _disk(30.0, 63.5, 25.0)  # 4.5 px clear of the left edge
    assert _gate().border(near, near) is None
    assert _gate(border_margin_px=6.0).border(near, near) == "rejected_border"


def test_a_plausible_estimate_passes() -> None:
    assert _gate().implausible(_estimate()) is None


@pytest.mark.parametrize(
    ("estimate", "reason"),
    [
        (_estimate(semi_axes=(4e4, 0.05)), "rejected_shape"),  # the kilometres of a bad pair
        (_estimate(semi_axes=(0.1, 0.001)), "rejected_shape"),
        (_estimate(semi_axes=(0.0, 0.05)), "rejected_shape"),  # a_s clamped at 0 by noise
        (_estimate(semi_axes=(math.nan, 0.05)), "rejected_shape"),
        (_estimate(depths=(0.1, 0.8)), "rejected_depth"),
        (_estimate(depths=(0.8, 7.0)), "rejected_depth"),
        (_estimate(depths=(0.8, math.nan)), "rejected_depth"),
        (_estimate(ray_angle=0.005), "rejected_parallel_rays"),
    ],
)
def test_an_implausible_estimate_is_rejected_for_its_first_failing_check(
    estimate: SpheroidEstimate, reason: str
) -> None:
    assert _gate().implausible(estimate) == reason


def test_the_bounds_are_the_rigs() -> None:
    big = _estimate(semi_axes=(0.6, 0.05))
    assert _gate().implausible(big) == "rejected_shape"
    assert _gate(max_semi_axis_m=1.0).implausible(big) is None
    assert _gate(max_semi_axis_m=math.inf).implausible(_estimate(semi_axes=(4e4, 0.05))) is None


def _following(time: float, position: tuple[float, float, float], **changes: float) -> PlausibilityGate:
    """A gate whose last accepted estimate is ``position`` at ``time``."""
    gate = _gate(**changes)
    assert gate.follow(time, position) is None  # the first: nothing to jump from
    return gate


@pytest.mark.parametrize(
    ("time", "position", "reason"),
    [
        (0.001, (0.0199, 0.0, 0.8), None),  # 10 m/s * 1 ms + 10 mm
        (0.001, (0.0201, 0.0, 0.8), "rejected_jump"),
        (0.003, (0.0, 0.0399, 0.8), None),  # the reach grows with the time since
        (0.003, (0.0, 0.0, 0.8401), "rejected_jump"),
    ],
)
def test_a_jump_is_what_no_target_can_make(
    time: float, position: tuple[float, float, float], reason: str | None
) -> None:
    gate = _following(0.0, (0.0, 0.0, 0.8), max_target_speed_m_s=10.0, jump_tolerance_m=0.01)
    assert gate.follow(time, position) == reason


def test_one_bad_estimate_costs_no_good_one() -> None:
    gate = _following(0.0, (0.0, 0.0, 0.8))
    assert gate.follow(0.001, (0.001, 0.0, 0.8)) is None
    assert gate.follow(0.0015, (0.0, 0.0, 0.4)) == "rejected_jump"  # a pair 40 cm off
    for k in range(2, 6):
        assert gate.follow(0.001 * k, (0.001 * k, 0.0, 0.8)) is None  # within reach of the last kept


def test_after_a_bad_first_estimate_two_agreeing_good_ones_take_over() -> None:
    """The re-acquire rule: a wrong first estimate cannot hold out the good ones after it."""
    gate = _following(0.0, (0.0, 0.0, 0.4))  # accepted, nothing to compare it with: 40 cm off
    assert gate.follow(0.001, (0.0, 0.0, 0.8)) == "rejected_jump"
    assert gate.follow(0.002, (0.001, 0.0, 0.8)) is None  # agrees with the one just rejected
    assert gate.follow(0.003, (0.002, 0.0, 0.8)) is None  # and is the reference now


def test_noisy_estimates_that_disagree_with_each_other_are_all_rejected() -> None:
    gate = _following(0.0, (0.0, 0.0, 0.8))
    for k, z in enumerate((0.6, 0.65, 0.7, 0.75), start=1):  # 5 cm apart, 1 ms apart
        assert gate.follow(0.001 * k, (0.0, 0.0, z)) == "rejected_jump"


def test_an_old_estimate_is_nothing_to_jump_from() -> None:
    gate = _following(0.0, (0.0, 0.0, 0.8), vision_timeout_s=0.05)
    assert gate.follow(0.04, (1.0, 0.0, 0.8)) == "rejected_jump"  # 1 m in 40 ms
    assert gate.follow(0.06, (2.0, 0.0, 0.8)) is None  # the target was lost for longer than the timeout
