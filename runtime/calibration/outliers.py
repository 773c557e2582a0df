"""Which views a fit drops as outliers, and the refit loop that drops them.

One wrong corner (a detector that locked onto the sheet's edge: seen on the
mock rig about once in 50 views) moves the focal length by ~2 %, while the
overall RMS hardly shows it.  So after each fit the views whose own RMS
reprojection error exceeds ``OUTLIER_FACTOR`` x the median are dropped and the
fit is repeated, at most ``MAX_ROUNDS`` times, never below the caller's
minimum number of views.  ``FLOOR_PX`` keeps a uniformly excellent set (a
median of a few hundredths of a pixel) from losing views to noise.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np

OUTLIER_FACTOR = 3.0
FLOOR_PX = 0.25
MAX_ROUNDS = 3

R = TypeVar("R")


def inliers(per_view_rms: Sequence[float]) -> np.ndarray:
    """Boolean mask of the views to keep."""
    rms = np.asarray(per_view_rms, dtype=float)
    return rms <= max(OUTLIER_FACTOR * float(np.median(rms)), FLOOR_PX)


def fit_dropping_outliers(
    fit: Callable[[list[int]], tuple[R, Sequence[float]]], count: int, minimum: int
) -> tuple[R, list[int]]:
    """``(result, views used)`` of ``fit`` on views ``0..count-1`` less the outliers.

    ``fit(indices)`` returns its result and the per-view RMS of those views, in order.
    """
    used = list(range(count))
    result, rms = fit(used)
    for _ in range(MAX_ROUNDS):
        keep = inliers(rms)
        if keep.all() or keep.sum() < minimum:
            break
        used = [i for i, k in zip(used, keep, strict=True) if k]
        result, rms = fit(used)
    return result, used
