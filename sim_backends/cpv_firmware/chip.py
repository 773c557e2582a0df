"""The simulated board's chip: what its windows make of a frame.

``window_fields`` runs the chip's per-window self-windowing (``drivers.cpv_chip.WindowTracker``, with
each window's 3D mask from ``WindowMasks``) on one binary frame and returns the FEATURE_FRAME window
fields.  The frame itself is ``sim_backends.sensor.Sensor``'s, thresholded by the device.

Nothing here reads a clock or knows the protocol's states: the device passes the frame ids in and
queues what comes out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.cpv_chip import WindowTracker
from drivers.types import EpipolarMask
from firmware_protocol import SelfWindowMode


@dataclass
class WindowMasks:
    """The 3D masks of one window: the one in force, and those received but not yet due."""

    in_force: EpipolarMask | None = None
    epipole: tuple[float, float] | None = None
    pending: list[tuple[int, EpipolarMask]] = field(
        default_factory=list
    )  # (applies_from_frame, wedge), by receipt

    def for_frame(self, frame_id: int) -> EpipolarMask | None:
        """The mask for ``frame_id``: the newest received one that is due replaces every older one."""
        due = [i for i, (first, _) in enumerate(self.pending) if first <= frame_id]
        if due:
            last = due[-1]
            self.in_force = self.pending[last][1]
            self.epipole = self.in_force.epipole
            del self.pending[: last + 1]
        return self.in_force


def window_fields(
    trackers: Sequence[WindowTracker], masks: Sequence[WindowMasks], binary: NDArray[np.uint8], frame_id: int
) -> list[dict[str, Any]]:
    """Each window's FEATURE_FRAME fields for frame ``frame_id`` (advances the trackers' self-windows)."""
    windows = []
    for tracker, window_masks in zip(trackers, masks, strict=True):
        wedge = window_masks.for_frame(frame_id) if tracker.mode == SelfWindowMode.MODE_3D else None
        flags, m, f = tracker.process(binary, wedge, window_masks.epipole)
        windows.append(
            {
                "flags": int(flags),
                "m00": m[0],
                "m10": m[1],
                "m01": m[2],
                "m20": m[3],
                "m11": m[4],
                "m02": m[5],
                "f_max_u": f[0],
                "f_max_v": f[1],
                "f_min_u": f[2],
                "f_min_v": f[3],
            }
        )
    return windows
