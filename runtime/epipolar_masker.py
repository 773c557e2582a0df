"""3D self-windowing, the host's part (``docs/tracking-math.md`` section 9 steps 3-4): each board's mask.

Plain arithmetic on the values of the cycle (``runtime.pipeline``'s view trackers and their
sightings): no I/O, no clock.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from drivers.geometry import Pose, relative_pose
from drivers.types import BoardRequest
from runtime.tracking.epipolar import (
    ellipse_tangent_points,
    epipoles,
    finite_epipole,
    fundamental_matrix,
    mask_from_frontier,
)

if TYPE_CHECKING:
    from runtime.pipeline import ViewTracker


class EpipolarMasker:
    """3D self-windowing, the host's part (``docs/tracking-math.md`` section 9 steps 3-4).

    Each cycle in which a view has a new sighting, the other view's board gets a mask: the
    epipolar lines, in its image, of the sighting's frontier points, through its epipole.
    ``F`` and the epipoles come from the two cameras' poses at the exposure times of their
    newest sightings (head encoders interpolated, ``docs/tracking-math.md`` section 6), once per
    cycle; the board applies the mask from its next frame on.  Until a board knows its epipole (it reports no
    frontier points before its first mask) the frontier points are the tangent points of the
    sighting's ellipse from the epipole (``epipolar.ellipse_tangent_points``).  A board
    asked to re-acquire gets no mask that cycle (REACQUIRE drops the mask on the board).
    """

    def __init__(self, views: tuple[ViewTracker, ViewTracker], dilation_px: int) -> None:
        self.views = views
        self.dilation_px = dilation_px
        self._k = tuple(v.intrinsics.matrix() for v in views)
        self._k_inv = tuple(np.asarray(v.k_inv) for v in views)
        self._centre = tuple(((v.intrinsics.width - 1) / 2, (v.intrinsics.height - 1) / 2) for v in views)
        self.masks_sent = 0
        self.masks_from_ellipse = 0  # the source board had sent no frontier points
        self.masks_skipped = 0  # no tangent (the epipole inside the target), or a non-finite mask

    def update(self, requests: dict[str, BoardRequest], cam1: Pose, cam2: Pose) -> None:
        """Add this cycle's masks to ``requests`` (by view name); ``cam1``, ``cam2``: ``T_rig<-cam``
        of the two views at their newest sightings' exposure times."""
        rb = relative_pose(cam1, cam2)
        f = fundamental_matrix(self._k_inv[0], self._k_inv[1], rb.rotation, rb.translation)
        e1, e2 = epipoles(self._k[0], self._k[1], rb.rotation, rb.translation)
        epipole = (finite_epipole(e1, self._centre[0]), finite_epipole(e2, self._centre[1]))
        for i in (0, 1):
            source, target = self.views[i], self.views[1 - i]
            if not source.fresh or requests[target.name].reacquire:
                continue
            sighting = source.sightings[-1]
            frontier: tuple[tuple[float, float], tuple[float, float]] | None
            if sighting.frontier is not None:
                fu1, fv1, fu2, fv2 = sighting.frontier
                frontier = ((fu1, fv1), (fu2, fv2))
            else:
                frontier = ellipse_tangent_points(sighting.pixel_ellipse, epipole[i])
                self.masks_from_ellipse += frontier is not None
            mask = None
            if frontier is not None:
                to_target = f if i == 0 else f.T
                mask = mask_from_frontier(
                    frontier, to_target, epipole[1 - i], self._centre[1 - i], self.dilation_px
                )
            if mask is None or not all(math.isfinite(x) for x in (*mask.epipole, *mask.line1, *mask.line2)):
                self.masks_skipped += 1  # no tangent, or a degenerate pose upstream: send nothing
                continue
            self.masks_sent += 1
            requests[target.name] = BoardRequest(mask=mask)

    def counters(self) -> dict[str, int]:
        return {
            "masks_sent": self.masks_sent,
            "masks_from_ellipse": self.masks_from_ellipse,
            "masks_skipped": self.masks_skipped,
        }
