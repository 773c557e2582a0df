"""Fixed-memory statistics of per-cycle durations: a log-linear histogram of nanoseconds.

A run records three durations every cycle (lateness, compute, the whole cycle).  Keeping
every sample would cost 24 bytes a cycle, 2 GB a day at 1 kHz, allocated as the run goes
(page faults inside a real-time loop whose memory is locked) or up front for the longest
run anyone asks for.  A histogram costs the same few tens of kilobytes for a second or a
month, is allocated before the loop starts, and answers what the summary reports: the
count, the exact maximum, and percentiles.

Buckets (after HdrHistogram): values below ``2**SUB_BITS`` ns have a bucket each (exact);
above, each power-of-two range is split into ``2**(SUB_BITS - 1)`` equal buckets, so a
bucket is at most ``2**-(SUB_BITS - 1)`` (0.2 %) of its values wide.  A percentile is the
middle of the bucket holding it, so it is within 0.1 % of the sample it stands for.
Values are clamped to ``[0, MAX_NS]``.
"""

from __future__ import annotations

import math

SUB_BITS = 10
"""Values below ``2**SUB_BITS`` ns are exact; above, buckets are 2**-(SUB_BITS-1) wide relative."""
MAX_NS = (1 << 41) - 1
"""Largest value kept apart (~37 min); longer durations count as this."""

_HALF = 1 << (SUB_BITS - 1)
_EXACT = 1 << SUB_BITS


def _bucket(value_ns: int) -> int:
    """Index of the bucket holding ``value_ns`` (``0 <= value_ns <= MAX_NS``)."""
    shift = value_ns.bit_length() - SUB_BITS
    if shift <= 0:
        return value_ns
    return (shift << (SUB_BITS - 1)) + (value_ns >> shift)


def _bounds(index: int) -> tuple[int, int]:
    """The values ``[low, high)`` of bucket ``index``."""
    if index < _EXACT:
        return index, index + 1
    shift = (index >> (SUB_BITS - 1)) - 1
    top = index - (shift << (SUB_BITS - 1))
    return top << shift, (top + 1) << shift


class DurationHistogram:
    """Counts of durations in nanoseconds, with the exact maximum; ``add`` is O(1) and allocates nothing."""

    __slots__ = ("count", "counts", "max_ns")

    def __init__(self) -> None:
        self.counts = [0] * (_bucket(MAX_NS) + 1)
        self.count = 0
        self.max_ns = 0

    def add(self, value_ns: int) -> None:
        """Count one duration; negative values count as 0, values above ``MAX_NS`` as ``MAX_NS``."""
        value_ns = min(max(value_ns, 0), MAX_NS)
        self.counts[_bucket(value_ns)] += 1
        self.count += 1
        if value_ns > self.max_ns:
            self.max_ns = value_ns

    def percentile_ns(self, q: float) -> float:
        """The ``q``-th percentile (0..100): the sample of nearest rank ``ceil(q / 100 * count)``
        (at least 1), as the middle of its bucket; the largest sample exactly.  0.0 with no samples."""
        if not 0.0 <= q <= 100.0:
            raise ValueError(f"percentile {q} is outside 0..100")
        if self.count == 0:
            return 0.0
        rank = max(1, math.ceil(q / 100.0 * self.count))
        if rank == self.count:
            return float(self.max_ns)
        seen = 0
        for index, n in enumerate(self.counts):
            seen += n
            if seen >= rank:
                low, high = _bounds(index)
                return min(0.5 * (low + high - 1), float(self.max_ns))
        raise AssertionError("unreachable: the counts sum to count")

    def count_above(self, threshold_ns: int) -> int:
        """How many durations exceed ``threshold_ns``, to the bucket containing it (a lower bound)."""
        first = _bucket(min(max(threshold_ns, 0), MAX_NS)) + 1
        return sum(self.counts[first:])
