"""The virtual clock's speed on the full mock rig: simulated seconds per wall second.

Runs the mock rig exactly as ``gazeloop run --mock --json`` does and reports
its own figures (``realtime_factor``, ``cycle_us``, ``compute_us``), so the
number here is the one a user sees.
"""

from __future__ import annotations

from runtime.config import mock_rig
from runtime.session import RunOptions, run_rig


def run(duration_s: float = 5.0, repeats: int = 3) -> dict[str, object]:
    runs = [run_rig(mock_rig(), RunOptions(duration_s, seed=0)).summary for _ in range(repeats)]
    factors = sorted(r["realtime_factor"] for r in runs)
    median = runs[[r["realtime_factor"] for r in runs].index(factors[len(factors) // 2])]
    return {
        "duration_s": duration_s,
        "realtime_factor_runs": factors,
        "realtime_factor_median": factors[len(factors) // 2],
        "cycle_us": median["cycle_us"],
        "compute_us": median["compute_us"],
        "digests_equal": len({r["digest"] for r in runs}) == 1,
    }


def table(r: dict) -> str:
    return "\n".join(
        [
            f"virtual clock, mock rig, {r['duration_s']:g} s x {len(r['realtime_factor_runs'])} runs",
            f"  realtime factor (median)  {r['realtime_factor_median']:.2f}",
            f"  realtime factor (runs)    {r['realtime_factor_runs']}",
            "  whole cycle us            p50 {p50}  p99 {p99}  max {max}".format(**r["cycle_us"]),
            "  tracking compute us       p50 {p50}  p99 {p99}  max {max}".format(**r["compute_us"]),
            f"  same digest every run     {r['digests_equal']}",
        ]
    )
