"""drivers.cia402.units: rad <-> counts with gear, direction and offset; rounding and clamping."""

from __future__ import annotations

import math

import pytest

from drivers.cia402.settings import Cia402AxisSettings
from drivers.cia402.units import INT32_MAX, INT32_MIN, UINT32_MAX, AxisScale

# 4096 counts per motor revolution, 2.5 motor revolutions per head revolution: 10240 counts per
# head revolution, 10240 / (2 pi) = 1629.74661... counts/rad.
GEARED = Cia402AxisSettings(counts_per_rev=4096, gear_ratio=2.5)
PER_RAD = 10240 / (2 * math.pi)


def test_a_quarter_turn_of_the_head_is_a_quarter_of_the_counts_per_head_revolution() -> None:
    scale = AxisScale.from_settings(GEARED)
    assert scale.to_counts(math.pi / 2) == 2560
    assert scale.to_rad(2560) == pytest.approx(math.pi / 2, abs=1e-15)
    assert scale.to_counts(-math.pi) == -5120


def test_direction_and_zero_offset() -> None:
    scale = AxisScale.from_settings(
        Cia402AxisSettings(counts_per_rev=4096, gear_ratio=2.5, direction=-1, zero_offset_rad=0.25)
    )
    assert scale.to_counts(0.25) == 0  # the zero offset is the angle at 0 counts
    assert scale.to_counts(0.25 + math.pi / 2) == -2560
    assert scale.to_rad(-2560) == pytest.approx(0.25 + math.pi / 2, abs=1e-15)
    assert scale.velocity_to_counts(1.0) == round(-PER_RAD)  # no offset in a velocity
    assert scale.velocity_to_rad(-1630) == pytest.approx(1630 / PER_RAD)


def test_positions_round_to_the_nearest_count_ties_to_even() -> None:
    scale = AxisScale(1.0, 0.0)  # one count per radian: the rounding shows directly
    assert [scale.to_counts(x) for x in (0.4, 0.6, 1.5, 2.5, -1.5, -0.5)] == [0, 1, 2, 2, -2, 0]


def test_counts_clamp_to_integer32() -> None:
    scale = AxisScale(1e9, 0.0)
    assert scale.to_counts(10.0) == INT32_MAX
    assert scale.to_counts(-10.0) == INT32_MIN
    assert scale.velocity_to_counts(-10.0) == INT32_MIN


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_raises(bad: float) -> None:
    scale = AxisScale.from_settings(GEARED)
    with pytest.raises(ValueError, match="non-finite"):
        scale.to_counts(bad)
    with pytest.raises(ValueError, match="non-finite"):
        scale.velocity_to_counts(bad)


def test_limits_round_outward_and_swap_with_direction() -> None:
    scale = AxisScale.from_settings(GEARED)
    # +-0.5 rad = +-814.87 counts: outward is -815 .. 815
    assert scale.limits_to_counts(-0.5, 0.5) == (-815, 815)
    reverse = AxisScale.from_settings(Cia402AxisSettings(counts_per_rev=4096, gear_ratio=2.5, direction=-1))
    # -0.2 rad -> +325.9 counts, 0.6 rad -> -977.8 counts: the low count is the high angle
    assert reverse.limits_to_counts(-0.2, 0.6) == (-978, 326)
    low, high = reverse.limits_to_counts(-0.2, 0.6)
    assert all(low <= reverse.to_counts(a) <= high for a in (-0.2, 0.0, 0.6))


def test_magnitudes_round_up_ignore_direction_and_clamp_to_unsigned32() -> None:
    reverse = AxisScale.from_settings(Cia402AxisSettings(counts_per_rev=4096, gear_ratio=2.5, direction=-1))
    assert reverse.magnitude_to_counts(1.0) == 1630  # 1629.75 up
    assert reverse.magnitude_to_counts(0.0) == 0
    assert AxisScale(1e9, 0.0).magnitude_to_counts(1e3) == UINT32_MAX
    with pytest.raises(ValueError, match="magnitude"):
        reverse.magnitude_to_counts(-1.0)
