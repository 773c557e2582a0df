"""``gazeloop conformance`` for ``can://`` addresses: the command line over ``run_cia402_conformance``."""

from __future__ import annotations

from collections.abc import Sequence

from runtime.cli_types import OneLineParser, finite_float, integer_at_least, output_file
from runtime.conformance.cia402.options import SuiteOptions
from runtime.conformance.cia402.runner import run_cia402_conformance
from runtime.conformance.report import format_table
from runtime.exit_status import EXIT_FAILED, EXIT_OK, report_errors


def main(argv: Sequence[str] | None = None) -> int:
    """``gazeloop conformance can://INTERFACE/CHANNEL?node=N[&node=M...] [options]``.

    Prints one table per node; exit status (``runtime.exit_status``) 0 when every clause of every
    node passes, 1 when any fails, a node is silent or the bus cannot be opened, 2 for a bad
    address or option (one line on stderr).
    """
    parser = OneLineParser(
        prog="gazeloop conformance",
        description="Test CiA 402 servo drives on a CAN bus, clause by clause"
        " (the catalogue: runtime/conformance/cia402_clauses.py).",
    )
    parser.add_argument("device", help="can://INTERFACE/CHANNEL?node=N[&node=M...][&bitrate=...]")
    parser.add_argument(
        "--junit", metavar="FILE", type=output_file, help="write JUnit XML (one testcase per clause)"
    )
    d = SuiteOptions()
    parser.add_argument(
        "--period",
        metavar="S",
        type=finite_float,
        default=d.period_s,
        help=f"loop period, s ({d.period_s:g})",
    )
    parser.add_argument(
        "--duration",
        metavar="S",
        type=finite_float,
        default=d.duration_s,
        help=f"test trajectory, s ({d.duration_s:g})",
    )
    parser.add_argument(
        "--amplitude",
        metavar="COUNTS",
        type=integer_at_least(1),
        default=d.amplitude_counts,
        help=f"trajectory travel ({d.amplitude_counts})",
    )
    parser.add_argument(
        "--heartbeat-ms",
        metavar="MS",
        type=integer_at_least(1),
        default=d.heartbeat_ms,
        help=f"0x1017 ({d.heartbeat_ms})",
    )
    parser.add_argument(
        "--max-following-error",
        metavar="COUNTS",
        type=integer_at_least(0),
        default=d.max_following_error_counts,
        help=f"CSP following error limit ({d.max_following_error_counts})",
    )
    parser.add_argument(
        "--max-delay",
        metavar="CYCLES",
        type=integer_at_least(0),
        default=d.max_delay_cycles,
        help=f"setpoint delay limit ({d.max_delay_cycles})",
    )
    args = parser.parse_args(list(argv) if argv is not None else None)

    def run() -> int:
        options = SuiteOptions(
            period_s=args.period,
            duration_s=args.duration,
            amplitude_counts=args.amplitude,
            heartbeat_ms=args.heartbeat_ms,
            max_following_error_counts=args.max_following_error,
            max_delay_cycles=args.max_delay,
        )
        reports = run_cia402_conformance(args.device, options=options, junit=args.junit)
        print("\n\n".join(format_table(r) for r in reports))
        return EXIT_OK if all(r.passed for r in reports) else EXIT_FAILED

    return report_errors("gazeloop conformance", run)
