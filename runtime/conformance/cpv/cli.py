"""``gazeloop conformance`` for a CPV board: the command line over ``run_cpv_conformance``."""

from __future__ import annotations

from collections.abc import Sequence

from runtime.cli_types import OneLineParser, output_file, positive_float_at_most
from runtime.conformance.cpv.runner import run_cpv_conformance
from runtime.conformance.report import format_table
from runtime.exit_status import EXIT_FAILED, EXIT_OK, report_errors

MAX_DURATION_S = 600.0
"""Longest streaming window: the suite's other phases take seconds; ten minutes is a soak."""


def main(argv: Sequence[str] | None = None) -> int:
    """``gazeloop conformance DEVICE [--junit FILE] [--duration S]``.

    Prints the table; exit status (``runtime.exit_status``) 0 when every clause passes, 1 when
    any fails or the device does not answer, 2 for a bad argument or an address that cannot be a
    board (one line on stderr).
    """
    parser = OneLineParser(
        prog="gazeloop conformance",
        description="Test a CPV vision board against firmware_protocol/SPEC.md, clause by clause.",
    )
    parser.add_argument("device", help="serial://<pyserial URL> or usb://VID:PID[/SERIAL]")
    parser.add_argument(
        "--junit", metavar="FILE", type=output_file, help="write JUnit XML (one testcase per clause)"
    )
    parser.add_argument(
        "--duration",
        metavar="S",
        type=positive_float_at_most(MAX_DURATION_S, " s"),
        default=2.0,
        help=f"streaming window, s (2; at most {MAX_DURATION_S:g})",
    )
    args = parser.parse_args(list(argv) if argv is not None else None)

    def run() -> int:
        report = run_cpv_conformance(args.device, duration_s=args.duration, junit=args.junit)
        print(format_table(report))
        return EXIT_OK if report.passed else EXIT_FAILED

    return report_errors("gazeloop conformance", run)
