"""A run's verdict: did it do its job, and if not, the one line that says why.

``verdict`` decides from what the run counted, in this order:

1. A device still down at the end of the run (``Device.outage``, e.g. a board whose link broke
   and did not come back) fails it, naming the device and why: nothing else the run says can
   be trusted to describe the rig.
2. A run with a 3D estimate in fewer than ``MIN_ESTIMATE_SHARE`` of its cycles failed; the line
   names the most common reason of the cycles without one (the tracking task counts every such
   cycle once, by cause: ``runtime.pipeline.NO_ESTIMATE_CAUSES``), with its count.
3. Otherwise it is ok.  Estimates the plausibility gate rejected (``runtime.tracking.gate``)
   are among those causes, so the figures of an ok run are those of the estimates it kept.

A device fault that stops the run is not judged here: the session reports that error instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

from runtime.pipeline import NO_ESTIMATE_CAUSES

MIN_ESTIMATE_SHARE = 0.5
"""A run with a 3D estimate in fewer than this share of its cycles failed."""


class Verdict(NamedTuple):
    ok: bool
    error: str | None  # one line, None when ok


def verdict(cycles: int, tracking: Mapping[str, int], outages: Mapping[str, str | None]) -> Verdict:
    """The verdict on a run of ``cycles`` cycles.

    ``tracking``: the tracking task's counters (``estimates`` and the cycles without one, by
    cause; other keys are ignored).  ``outages``: each device's ``outage()`` at the end of the
    run, by the name the line should use for it (``board left``).
    """
    down = [f"{device}: {why}, not back by the end of the run" for device, why in outages.items() if why]
    if down:
        return Verdict(False, "; ".join(down))
    estimates = tracking.get("estimates", 0)
    if estimates >= MIN_ESTIMATE_SHARE * cycles:
        return Verdict(True, None)
    error = f"3D estimates in only {estimates} of {cycles} cycles"
    counts = {cause: tracking.get(cause, 0) for cause in NO_ESTIMATE_CAUSES}
    cause = max(counts, key=counts.__getitem__)  # the first of equals, in the table's order
    if counts[cause] > 0:
        error += f", most often {cause} ({counts[cause]} cycles): {NO_ESTIMATE_CAUSES[cause]}"
    return Verdict(False, error)
