"""The fixed-memory duration histogram: what the run summary's percentiles are made of."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from runtime.timing_stats import MAX_NS, SUB_BITS, DurationHistogram, _bounds, _bucket

RELATIVE_WIDTH = 2.0 ** -(SUB_BITS - 1)


def _nearest_rank(values: list[int], q: float) -> int:
    ordered = sorted(values)
    return ordered[max(1, math.ceil(q / 100.0 * len(ordered))) - 1]


@given(st.integers(min_value=0, max_value=MAX_NS))
def test_every_value_lies_in_its_bucket_and_buckets_are_narrow(value: int) -> None:
    low, high = _bounds(_bucket(value))
    assert low <= value < high
    assert high - low == 1 or (high - low) / low <= RELATIVE_WIDTH


def test_buckets_tile_the_range_without_gaps() -> None:
    previous_high = 0
    for index in range(_bucket(MAX_NS) + 1):
        low, high = _bounds(index)
        assert low == previous_high
        previous_high = high
    assert previous_high > MAX_NS


@given(
    st.lists(st.integers(min_value=0, max_value=10**10), min_size=1, max_size=300),
    st.sampled_from([0.0, 1.0, 50.0, 90.0, 99.0, 99.9, 100.0]),
)
def test_percentiles_are_the_nearest_rank_sample_to_a_bucket(values: list[int], q: float) -> None:
    h = DurationHistogram()
    for v in values:
        h.add(v)
    assert h.count == len(values) and h.max_ns == max(values)
    exact = _nearest_rank(values, q)
    assert h.percentile_ns(q) == pytest.approx(exact, rel=RELATIVE_WIDTH, abs=0.5)
    assert h.percentile_ns(100.0) == max(values)


def test_small_values_are_exact_and_out_of_range_values_clamped() -> None:
    h = DurationHistogram()
    for v in (-5, 0, 3, 700, MAX_NS + 10**9):
        h.add(v)
    assert h.count == 5 and h.max_ns == MAX_NS
    assert h.percentile_ns(50) == 3.0
    assert h.percentile_ns(20) == 0.0  # the negative value counted as 0
    assert h.count_above(700) == 1 and h.count_above(2) == 3


def test_an_empty_histogram_reports_zero_and_refuses_bad_percentiles() -> None:
    h = DurationHistogram()
    assert h.percentile_ns(99) == 0.0 and h.max_ns == 0 and h.count == 0
    with pytest.raises(ValueError, match=r"outside 0\.\.100"):
        h.percentile_ns(101)
