"""How often the simulated CPV board meets each timing clause of SPEC.md, and by how much.

The conformance suite (``runtime.conformance.cpv``) runs ``runs`` times against the simulated
board at 250 Hz (the rate the tests use) on two transports: ``gazeloop sim cpv --pty`` in a child
process, and the simulated USB device in this process.  The tests only require the timing clauses
(``TIMING_CLAUSES``: SPEC.md section 7 and C9.1/C9.2) to be judged, because a busy machine really
makes the simulator late; here that it meets them is measured: for each transport and timing clause,
the runs it passed, failed and could not judge, and the worst of each figure its checks report
(``Check.values``, named so that the larger is the worse) over the runs.  Any other clause that
failed is listed as well; none should.  Run it on a quiet machine, and beside a load to compare.
Benchmarks are not tests: nothing here asserts a time.

    python benchmarks/conformance_timing.py [--runs N] [--duration S] [--transport pty usb]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from firmware_protocol import CLAUSES
from runtime.conformance import ConformanceReport, Status, run_cpv_conformance
from runtime.conformance.cpv import TIMING_CLAUSES
from sim_backends.cpv_firmware import make_device
from sim_backends.links.pty_server import spawn_device_process
from sim_backends.links.usb import SimUsbBackend, SimUsbDevice

ROOT = Path(__file__).resolve().parent.parent
SIM_OPTIONS = ("frame_rate=250",)
TIMING = [c.id for c in CLAUSES if c.id in TIMING_CLAUSES]  # in catalogue order


def _over_pty(seed: int, duration_s: float) -> ConformanceReport:
    argv = [sys.executable, "-m", "runtime.cli", "sim", "cpv", "--pty", *SIM_OPTIONS, f"seed={seed}"]
    with spawn_device_process([*argv, "--stdin-eof-stops"], cwd=ROOT) as sim:
        return run_cpv_conformance(f"serial://{sim.path}", duration_s=duration_s)


def _over_usb(seed: int, duration_s: float) -> ConformanceReport:
    device = SimUsbDevice(
        lambda: make_device(*SIM_OPTIONS, f"seed={seed}"), vid=0x1209, pid=0x0001, serial="B"
    )
    try:
        return run_cpv_conformance(
            "usb://1209:0001/B", usb_backend=SimUsbBackend([device]), duration_s=duration_s
        )
    finally:
        device.close()


TRANSPORTS: dict[str, Callable[[int, float], ConformanceReport]] = {
    "pty": _over_pty,  # gazeloop sim cpv --pty, a child process
    "usb": _over_usb,  # the simulated USB device, in this process
}


def summarise(reports: Sequence[ConformanceReport]) -> dict[str, object]:
    """Per timing clause: runs by verdict and the worst of each figure; the other clauses that failed."""
    clauses: dict[str, dict[str, object]] = {}
    for cid in TIMING:
        counts = dict.fromkeys(("pass", "fail", "not run", "error"), 0)
        worst: dict[str, float] = {}
        for report in reports:
            verdict = report.verdict(cid)
            key = verdict.status.value if verdict.status is not Status.NOT_TESTABLE else "not run"
            counts[key] += 1
            for check in verdict.checks:
                for name, value in check.values.items():
                    worst[name] = max(worst.get(name, value), value)
        clauses[cid] = {**counts, "worst": worst}
    others: dict[str, int] = {}
    for report in reports:
        for cid in report.failed_clauses():
            if cid not in TIMING_CLAUSES:
                others[cid] = others.get(cid, 0) + 1
    return {
        "runs": len(reports),
        "fatal": [r.fatal for r in reports if r.fatal],
        "clauses": clauses,
        "other_clauses_failed": others,
    }


def run(
    runs: int = 10, duration_s: float = 1.0, transports: Sequence[str] = tuple(TRANSPORTS)
) -> dict[str, object]:
    """``runs`` suite runs of ``duration_s`` s streaming per transport (seeds 1..runs), summarised."""
    results: dict[str, object] = {"duration_s": duration_s, "sim": " ".join(SIM_OPTIONS)}
    for name in transports:
        t0 = time.monotonic()
        reports = [TRANSPORTS[name](seed, duration_s) for seed in range(1, runs + 1)]
        results[name] = {**summarise(reports), "seconds": round(time.monotonic() - t0, 1)}
    return results


def table(results: dict[str, object]) -> str:
    lines = [f"CPV timing clauses, simulated board ({results['sim']}), {results['duration_s']:g} s runs"]
    for name in TRANSPORTS:
        summary = results.get(name)
        if not isinstance(summary, dict):
            continue
        others = summary["other_clauses_failed"] or "none"
        lines.append(
            f"  {name}: {summary['runs']} runs in {summary['seconds']} s, {len(summary['fatal'])} cut short; "
            f"other clauses failed: {others}"
        )
        lines.append(
            f"    {'clause':<6}  {'pass':>5}  {'fail':>4}  {'n/r':>3}  {'err':>3}  worst over the runs"
        )
        for cid, row in summary["clauses"].items():
            worst = ", ".join(f"{k} {v:.4g}" for k, v in row["worst"].items())
            lines.append(
                f"    {cid:<6}  {row['pass']:>2}/{summary['runs']:<2}  {row['fail']:>4}  "
                f"{row['not run']:>3}  {row['error']:>3}  {worst}"
            )
    lines.append(
        "  n/r: not run (its evidence missing); figures: the larger the worse, limits in SPEC.md section 7"
        " (*_over_limit: 1 is the limit; *_lateness_frames: 2 allowed, < 0 before the latest reception)"
    )
    return "\n".join(lines)


def _positive(kind: Callable[[str], float]) -> Callable[[str], float]:
    def parse(text: str) -> float:
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=_positive(int), default=10, help="suite runs per transport (10)")
    parser.add_argument(
        "--duration", type=_positive(float), default=1.0, help="streaming window of each run, s (1)"
    )
    parser.add_argument("--transport", nargs="+", choices=list(TRANSPORTS), default=list(TRANSPORTS))
    parser.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = parser.parse_args()
    results = run(args.runs, args.duration, args.transport)
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
