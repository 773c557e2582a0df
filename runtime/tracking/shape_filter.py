"""A low-pass filter of the target's shape: its symmetry axis and semi-axes, over successive estimates.

Why: one stereo pair fixes the axis' tilt out of the image plane (theta_y) only through the
small angle between the two cameras' interpretation planes (about the vergence, ~7 degrees in
the mock rig; ``runtime.tracking.spheroid``), so a single estimate's theta_y scatters by
degrees with pixel noise.  The target's shape changes slowly compared with 1 kHz, so
averaging over a time constant ``tau`` of estimates trades a lag of ``tau`` in shape for
about ``sqrt(2 tau / dt)`` less scatter (white noise; less when successive estimates share
their errors, as quantisation of a slow target makes them).  The position is not filtered: it
is what the gaze loop tracks, and a lag there would be an error.

The filter is a first-order exponential average, ``x += alpha (x_new - x)`` with
``alpha = 1 - exp(-dt / tau)`` and ``dt`` the time since the previous estimate:

* the axis is averaged in the rig frame (the cameras move; the target need not), each new axis
  first flipped onto the filtered one's side (an axis is a line), then renormalised;
* ``a_s`` and ``b_s`` are averaged as they are;
* a gap of more than ``reset_after_s`` without estimates restarts the filter from the next one.

``tau = 0`` passes every estimate through unfiltered.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray


class FilteredShape(NamedTuple):
    """The filtered shape at the time of the last estimate."""

    axis_rig: tuple[float, float, float]  # unit vector along the symmetry axis, rig frame (sign meaningless)
    semi_axes: tuple[float, float]  # (a_s, b_s), m
    samples: int  # estimates averaged since the last restart


class ShapeFilter:
    """Exponential average of axis and semi-axes; ``update`` once per estimate, in time order."""

    def __init__(self, tau_s: float, reset_after_s: float) -> None:
        if tau_s < 0 or reset_after_s <= 0:
            raise ValueError("tau_s must be >= 0 and reset_after_s > 0")
        self.tau_s = tau_s
        self.reset_after_s = reset_after_s
        self._time = -math.inf
        self._axis = (0.0, 0.0, 0.0)
        self._semi_axes = (0.0, 0.0)
        self._samples = 0

    def update(
        self, time: float, axis_rig: NDArray[np.float64], semi_axes: tuple[float, float]
    ) -> FilteredShape:
        """Take in one estimate (``axis_rig`` a unit vector); return the filtered shape."""
        ax, ay, az = (float(v) for v in axis_rig)
        dt = time - self._time
        if self._samples == 0 or dt > self.reset_after_s or self.tau_s == 0.0:
            self._axis, self._semi_axes, self._samples = (ax, ay, az), semi_axes, 1
        else:
            alpha = 1.0 - math.exp(-dt / self.tau_s)
            fx, fy, fz = self._axis
            if ax * fx + ay * fy + az * fz < 0.0:
                ax, ay, az = -ax, -ay, -az
            fx, fy, fz = fx + alpha * (ax - fx), fy + alpha * (ay - fy), fz + alpha * (az - fz)
            norm = math.sqrt(fx * fx + fy * fy + fz * fz)
            self._axis = (fx / norm, fy / norm, fz / norm)
            (fa, fb), (na, nb) = self._semi_axes, semi_axes
            self._semi_axes = (fa + alpha * (na - fa), fb + alpha * (nb - fb))
            self._samples += 1
        self._time = time
        return FilteredShape(self._axis, self._semi_axes, self._samples)
