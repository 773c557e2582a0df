"""benchmarks/conformance_timing.py runs the CPV suite over both transports and tallies every timing
clause; its figures (and whether the simulator met them) are never asserted."""

from __future__ import annotations

from benchmarks import conformance_timing
from runtime.conformance.cpv import TIMING_CLAUSES


def test_conformance_timing_benchmark_tallies_every_timing_clause_per_transport() -> None:
    results = conformance_timing.run(runs=1, duration_s=0.3)
    for transport in ("pty", "usb"):
        summary = results[transport]
        assert isinstance(summary, dict) and summary["runs"] == 1 and not summary["fatal"], summary
        assert set(summary["clauses"]) == TIMING_CLAUSES
        for cid, row in summary["clauses"].items():
            assert row["pass"] + row["fail"] + row["not run"] + row["error"] == 1, (cid, row)
        assert "period_error_pct" in summary["clauses"]["C7.4"]["worst"]  # figures, not their values
    table = conformance_timing.table(results)
    assert "pty: 1 runs" in table and "usb: 1 runs" in table and "C9.2" in table
