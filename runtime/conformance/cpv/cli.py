"""``gazeloop conformance`` for a CPV board: the command line over ``run_cpv_conformance``."""

from __future__ import annotations

from collections.abc import Sequence

from runtime.conformance.cpv.runner import run_cpv_conformance
from runtime.conformance.report import format_table


def main(argv: Sequence[str] | None = None) -> int:
    """``gazeloop conformance DEVICE [--junit FILE] [--duration S]``.

    Prints the table; exit status 0 when every clause passes, 1 when any
    fails, 2 for a bad address or no device there (one line on stderr).
    """
    import argparse
    import sys

    from drivers.errors import GazeloopError

    parser = argparse.ArgumentParser(
        prog="gazeloop conformance",
        description="Test a CPV vision board against firmware_protocol/SPEC.md, clause by clause.",
    )
    parser.add_argument("device", help="serial://<pyserial URL> or usb://VID:PID[/SERIAL]")
    parser.add_argument("--junit", metavar="FILE", help="write JUnit XML (one testcase per clause)")
    parser.add_argument("--duration", metavar="S", type=float, default=2.0, help="streaming window, s (2)")
    args = parser.parse_args(list(argv) if argv is not None else None)
    if args.duration <= 0:
        print("gazeloop conformance: --duration must be > 0", file=sys.stderr)
        return 2
    try:
        report = run_cpv_conformance(args.device, duration_s=args.duration, junit=args.junit)
    except (GazeloopError, OSError) as err:
        print(f"gazeloop conformance: {err}", file=sys.stderr)
        return 2
    print(format_table(report))
    return 0 if report.passed else 1
