"""The ``gazeloop`` command line.

    gazeloop run RIG.toml | --mock  [--duration S] [--clock virtual|realtime]
                                    [--seed N] [--scenario NAME] [--self-window none|2d|3d] [--json]
                                    [--record FILE.mcap] [--live [HOST:PORT]] [--publish zenoh]
    gazeloop replay FILE.mcap [--rig RIG.toml] [--json]
    gazeloop record info FILE.mcap [--json] | recover FILE.mcap -o FIXED.mcap
    gazeloop config --mock | RIG.toml
    gazeloop sim cpv --pty | --tcp HOST:PORT [--priority N] [key=value ...]
    gazeloop sim pantilt --slcan-pty [--nodes 1,2,3,4] [fault options]
    gazeloop conformance DEVICE [--junit FILE] [--duration S]   (a CPV board, or can://... a drive)
    gazeloop devices [--no-probe] | --backends
    gazeloop study STUDY.toml [-o TABLE.csv|.parquet] [--workers N] [--scheduler tcp://HOST:8786]
    gazeloop protocol c-header [-o FILE]
    gazeloop report accuracy [--seeds N] [--duration S] [--json]
    gazeloop report run FILE.mcap -o REPORT.html
    gazeloop calibrate intrinsics|stereo|hand-eye|pivot ... [-o FILE] | --mock
    gazeloop next-view --mock [--seed N] [--grid-deg STEP] [--span-deg SPAN] [--move both|each]

Exit status (``runtime.exit_status``): 0 success; 1 a device failed or the
result failed its checks (the summary says why); 2 the input can never work
(rig file, device address, arguments); 128 + N stopped by signal N (130
SIGINT, 143 SIGTERM, 129 SIGHUP: the devices are stopped and the summary
printed first, ``runtime.stop``).  Errors are one line on stderr, never a
traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drivers.errors import ConfigurationError, GazeloopError
from drivers.types import SELF_WINDOW_MODES
from runtime import stop
from runtime.calibration.cli_arguments import add_calibrate_parser
from runtime.cli_types import (
    OneLineParser,
    duration_s,
    host_port,
    integer_at_least,
    output_file,
    positive_float_at_most,
    seed,
)
from runtime.config import RigConfig, address_scheme, dump_rig, load_rig, mock_rig, with_overrides
from runtime.exit_status import EXIT_FAILED, EXIT_OK, one_line, report_errors
from runtime.tracking.next_view_arguments import add_next_view_parser


def _parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="gazeloop", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="run a rig (or the mock rig) and print a summary")
    source = run.add_mutually_exclusive_group(required=True)
    source.add_argument("rig", nargs="?", help="rig file (TOML)")
    source.add_argument("--mock", action="store_true", help="the embedded mock rig (simulated devices)")
    run.add_argument(
        "--duration", type=duration_s, default=10.0, metavar="S", help="seconds (10; at most 1e8)"
    )
    run.add_argument("--clock", choices=("virtual", "realtime"), help="override the rig file's clock")
    run.add_argument("--seed", type=seed, default=0, help="seed of every simulated noise source (0)")
    run.add_argument("--scenario", help="simulated target motion (mock and sim:// devices)")
    run.add_argument(
        "--self-window", choices=SELF_WINDOW_MODES, help="override the rig's tracking.self_window"
    )
    run.add_argument("--json", action="store_true", help="print exactly one JSON object")
    run.add_argument(
        "--record", type=output_file, metavar="FILE.mcap", help="record the run (docs/recording.md)"
    )
    run.add_argument(
        "--live",
        nargs="?",
        const="127.0.0.1:8765",
        type=host_port,
        metavar="HOST:PORT",
        help="serve a live Foxglove view (127.0.0.1:8765; docs/live.md)",
    )
    run.add_argument(
        "--publish",
        choices=("zenoh",),
        help="publish the estimate, joints and diagnostics on ROS 2 over Zenoh ([publish]; docs/ros2.md)",
    )

    play = sub.add_parser("replay", help="play a recording back through the loop (docs/recording.md)")
    play.add_argument("recording", help="a recording of `gazeloop run --record` (MCAP)")
    play.add_argument("--rig", help="replay with this rig file instead of the recorded one (re-tuning)")
    play.add_argument("--json", action="store_true", help="print exactly one JSON object")

    record = sub.add_parser("record", help="look into or repair a recording")
    record_sub = record.add_subparsers(dest="record_command", required=True, metavar="WHAT")
    info = record_sub.add_parser("info", help="duration, channels, message counts, drops, digest")
    info.add_argument("recording", help="a recording (MCAP)")
    info.add_argument("--json", action="store_true", help="print exactly one JSON object")
    fix = record_sub.add_parser("recover", help="a finished, indexed copy of an unfinished recording")
    fix.add_argument("recording", help="an unfinished recording (its run was killed)")
    fix.add_argument("-o", "--output", type=output_file, required=True, help="the finished copy")

    config = sub.add_parser("config", help="print the mock rig as a rig file, or check a rig file")
    what = config.add_mutually_exclusive_group(required=True)
    what.add_argument("rig", nargs="?", help="rig file to check")
    what.add_argument("--mock", action="store_true", help="print the embedded mock rig")

    sim = sub.add_parser("sim", help="serve a simulated device for another process to use")
    simulated = sim.add_subparsers(dest="device", required=True, metavar="DEVICE")
    cpv = simulated.add_parser(
        "cpv", help="a simulated CPV board on a pty or TCP port (see --help)", add_help=False
    )
    cpv.set_defaults(takes_own_arguments=True)
    pantilt = simulated.add_parser(
        "pantilt", help="simulated CiA 402 drives behind an slcan pty (see --help)", add_help=False
    )
    pantilt.set_defaults(takes_own_arguments=True)

    conformance = sub.add_parser(
        "conformance",
        help="check a board against SPEC.md's clauses, or a CAN drive (can://...) (see --help)",
        add_help=False,
    )
    conformance.set_defaults(takes_own_arguments=True)

    devices = sub.add_parser("devices", help="list the serial ports, USB devices and CAN interfaces seen")
    devices.add_argument(
        "--no-probe", action="store_true", help="list only; do not try a CPV handshake on each candidate"
    )
    devices.add_argument(
        "--backends",
        action="store_true",
        help="list the board and head backends installed, built in or plugged in",
    )

    protocol = sub.add_parser("protocol", help="artefacts of the CPV wire protocol")
    artefact = protocol.add_subparsers(dest="artefact", required=True, metavar="ARTEFACT")
    header = artefact.add_parser("c-header", help="print the C header (message structs, CRC-32, COBS)")
    header.add_argument("-o", "--output", type=output_file, help="write it to this file instead of stdout")

    add_calibrate_parser(sub)
    add_next_view_parser(sub)

    study = sub.add_parser(
        "study", help="a sweep of rig parameters x scenarios x seeds, in parallel (runtime/study.py)"
    )
    study.add_argument("study", help="a study file (TOML)")
    study.add_argument(
        "-o",
        "--output",
        type=output_file,
        metavar="TABLE",
        help="the table: .csv, or .parquet (default: CSV on stdout)",
    )
    study.add_argument("--workers", type=integer_at_least(1), default=1, help="local worker processes (1)")
    study.add_argument("--scheduler", metavar="tcp://HOST:8786", help="run on this Dask cluster instead")

    report = sub.add_parser("report", help="measured reports: accuracy on the mock rig, a recorded run")
    kind = report.add_subparsers(dest="report", required=True, metavar="REPORT")
    accuracy = kind.add_parser(
        "accuracy", help="the reference paper's Table 2, the occlusion scenario, uncertainty and sensitivity"
    )
    accuracy.add_argument(
        "--rig", metavar="RIG.toml", help="a simulated rig file instead of the mock rig (e.g. calibrated)"
    )
    accuracy.add_argument(
        "--seeds", type=integer_at_least(1, 1000), help="seeded runs per scenario (3; at most 1000)"
    )
    accuracy.add_argument(
        "--duration",
        type=positive_float_at_most(3600.0, " s"),
        metavar="S",
        help="seconds per run (2; at most 3600)",
    )
    accuracy.add_argument("--json", action="store_true", help="print exactly one JSON object")
    page = kind.add_parser("run", help="one HTML page of plots of a recorded run (docs/run-report.md)")
    page.add_argument("recording", help="a recording of `gazeloop run --record` (MCAP)")
    page.add_argument("-o", "--output", type=output_file, required=True, help="the HTML file to write")
    return parser


def _load(args: argparse.Namespace) -> RigConfig:
    return mock_rig() if args.mock else load_rig(args.rig)


def _cmd_run(args: argparse.Namespace) -> int:
    # Here, not at the top: the session loads the pipeline's compiled kernels, which only `run` needs.
    from runtime.session import RunOptions, progress_stream, run_rig

    try:
        rig = with_overrides(
            _load(args), scenario=args.scenario, clock=args.clock, self_window=args.self_window
        )
        record = None if args.record is None else Path(args.record)
        options = RunOptions(args.duration, args.seed, progress_stream(), record, args.live, args.publish)
        result = run_rig(rig, options)
    except (GazeloopError, stop.StopRequested) as err:
        if args.json:  # still exactly one JSON object; main() prints the line and picks the status
            interrupted = err.signal.name if isinstance(err, stop.StopRequested) else None
            _emit(json.dumps({"ok": False, "error": one_line(str(err)), "interrupted": interrupted}))
        raise
    # Printed whole even if a stop signal arrives now: it is what the stop is for.
    with stop.deferred():
        _emit(json.dumps(result.summary) if args.json else _summary_text(result.summary))
        interrupted = stop.requested()
    if interrupted is not None:
        stop.print_to_stderr(f"gazeloop: stopped by {interrupted.name}; devices stopped")
        return stop.exit_status_of(interrupted)
    return EXIT_OK if result.ok else EXIT_FAILED


def _cmd_replay(args: argparse.Namespace) -> int:
    from runtime.replay import replay
    from runtime.session import progress_stream

    result = replay(Path(args.recording), None if args.rig is None else Path(args.rig), progress_stream())
    _emit(json.dumps(result.summary) if args.json else _replay_text(result.summary))
    return EXIT_OK if result.ok else EXIT_FAILED


def _cmd_record(args: argparse.Namespace) -> int:
    if args.record_command == "info":
        from runtime.recording.info import format_info, recording_info

        found = recording_info(Path(args.recording))
        _emit(json.dumps(found) if args.json else format_info(found))
        return EXIT_OK
    from runtime.recording.recover import recover

    kept = recover(Path(args.recording), Path(args.output))
    stopped = f"; the damaged end: {kept['stopped_at']}" if kept["stopped_at"] else ""
    _emit(
        f"{args.output}: {kept['messages']} messages on {kept['channels']} channels up to"
        f" {kept['last_log_time_s']:.3f} s, {kept['attachments']} files, {kept['metadata']} metadata{stopped}"
    )
    return EXIT_OK


def _replay_text(s: dict[str, Any]) -> str:
    r = s["replay"]
    e = r["estimates"]
    lines = [
        _summary_text(s),
        f"recorded digest   {r['recorded_digest']} ({'the same' if r['digest_matches'] else 'differs'})",
    ]
    for change in r["changed_settings"]:
        lines.append(f"changed           {change}")
    if r["changed_settings"] or not r["digest_matches"]:

        def fmt(key: str, scale: float, unit: str) -> str:
            value = e[f"{key}_rms"]
            return (
                "n/a"
                if value is None
                else f"{value * scale:.4g} {unit} RMS, {e[f'{key}_max'] * scale:.4g} max"
            )

        lines += [
            f"estimates against the recording: {e['compared']} cycles compared,"
            f" {e['only_recorded']} only recorded, {e['only_replayed']} only replayed",
            f"  position        {fmt('position_m', 1e3, 'mm')}",
            f"  semi-axes       {fmt('semi_axes_m', 1e3, 'mm')}",
            f"  axis            {fmt('axis_deg', 1.0, 'deg')}",
        ]
    return "\n".join(lines)


def _emit(text: str) -> None:
    """``text`` on stdout; nothing if stdout is gone (SIGHUP: the terminal closed)."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        raise
    except (OSError, ValueError):
        pass


def _summary_text(s: dict[str, Any]) -> str:
    """The human form of a run's summary (``--json`` prints the dict itself)."""

    def fmt(value: Any, unit: str = "") -> str:
        return "n/a" if value is None else f"{value:.4g}{unit}"

    lines = [
        f"cycles            {s['cycles']} at {s['rate_hz']:g} Hz ({s['clock']} clock), seed {s['seed']}",
        f"missed deadlines  {s['missed_deadlines']} (skipped cycles {s['skipped_cycles']})",
        "lateness          p50 {p50} us  p99 {p99} us  max {max} us".format(**s["lateness_us"]),
        "compute           p50 {p50} us  p99 {p99} us  max {max} us".format(**s["compute_us"]),
        f"realtime factor   {s['realtime_factor']}",
        f"position error    {fmt(s['position_rms_error_m'], ' m')} RMS"
        f" ({fmt(s['position_rms_error_pct'], ' %')} of range)",
        f"gaze error        {fmt(s['gaze_rms_error_px'], ' px')} RMS",
    ]
    if s.get("position_3sigma_mm"):
        axes = ", ".join(f"{x:.2f}" for x in s["position_3sigma_mm"])
        lines.append(
            f"3-sigma ellipsoid {axes} mm (semi-axes); NEES {s['position_nees']:.2f} (3 expected),"
            f" {s['within_3sigma_pct']:.1f} % of errors inside"
            f" ({s['within_3sigma_expected_pct']:.1f} expected)"
        )
    lines.append(f"digest            {s['digest']}")
    if s.get("error"):
        lines.append(f"run failed: {s['error']}")
    return "\n".join(lines)


def _cmd_config(args: argparse.Namespace) -> int:
    rig = _load(args)
    if args.mock:
        sys.stdout.write(dump_rig(rig))
    else:
        print(f"{args.rig}: ok ({', '.join(v.name for v in rig.view)})")
    return EXIT_OK


def _cmd_sim(args: argparse.Namespace) -> int:
    if args.device == "pantilt":
        from sim_backends.pantilt_server import serve as serve_pantilt

        return serve_pantilt(args.device_args)
    from sim_backends.cpv_firmware import serve

    return serve(args.device_args)


def _cmd_conformance(args: argparse.Namespace) -> int:
    # A can:// address is a drive; anything else a CPV board.
    if any(a.lower().startswith("can://") for a in args.device_args):
        from runtime.conformance.cia402 import main as drive_conformance_main

        return drive_conformance_main(args.device_args)
    from runtime.conformance.cpv import main as conformance_main

    return conformance_main(args.device_args)


def _cmd_devices(args: argparse.Namespace) -> int:
    if args.backends:
        from drivers.registry import format_backends

        print(format_backends())
        return EXIT_OK
    from drivers.device_scan import format_table, scan

    # python-can warns once per vendor library it cannot load while it looks for
    # interfaces; a missing vendor library is not news to someone listing devices.
    logging.getLogger("can").setLevel(logging.ERROR)
    print(format_table(scan(probe=not args.no_probe)))
    return EXIT_OK


def _cmd_study(args: argparse.Namespace) -> int:
    from runtime.session import progress_stream
    from runtime.study import load_study, run_study, summary_line, table_csv, write_parquet

    study = load_study(args.study)
    stream = progress_stream()

    def progress(done: int, total: int) -> None:
        if stream is not None:
            stream.write(f"\rstudy: {done}/{total} runs")
            stream.flush()

    rows = run_study(study, workers=args.workers, scheduler=args.scheduler, progress=progress)
    if stream is not None:
        stream.write("\n")
    if args.output and Path(args.output).suffix == ".parquet":
        write_parquet(rows, Path(args.output))
    elif args.output:
        Path(args.output).write_text(table_csv(rows), encoding="utf-8")
    else:
        sys.stdout.write(table_csv(rows))
    print(f"gazeloop study: {summary_line(rows)}", file=sys.stderr)
    return EXIT_OK


def _cmd_protocol(args: argparse.Namespace) -> int:
    from firmware_protocol.c_header import generate

    text = generate()
    if args.output:
        try:
            with open(args.output, "w", encoding="utf-8") as f:
                f.write(text)
        except OSError as err:
            raise ConfigurationError(f"cannot write {args.output}: {err.strerror}") from None
    else:
        sys.stdout.write(text)
    return EXIT_OK


def _cmd_report(args: argparse.Namespace) -> int:
    if args.report == "run":
        from runtime.run_report import write_run_report
        from runtime.session import progress_stream

        made = write_run_report(Path(args.recording), Path(args.output), progress_stream())
        _emit(
            f"{made['output']}: {made['cycles_recorded']} cycles, {len(made['plots'])} plots,"
            f" {made['bytes']} bytes"
        )
        return EXIT_OK
    from runtime.accuracy_report import ReportSettings, accuracy_report, format_report, settings_with

    rig = mock_rig() if args.rig is None else load_rig(args.rig)
    if not all(address_scheme(v.board) == "sim" and address_scheme(v.head) == "sim" for v in rig.view):
        raise ConfigurationError(f"{args.rig}: the accuracy report needs sim:// boards and heads")
    settings = settings_with(
        ReportSettings(rig=rig, rig_name=args.rig or "mock rig"), seeds=args.seeds, duration_s=args.duration
    )
    report = accuracy_report(settings)
    print(json.dumps(report) if args.json else format_report(report))
    return EXIT_OK


def _cmd_calibrate(args: argparse.Namespace) -> int:
    # Here, not at the top: the calibration commands load OpenCV, which only `calibrate` needs.
    from runtime.calibration.cli import run_calibrate

    return run_calibrate(args)


def _cmd_next_view(args: argparse.Namespace) -> int:
    # Here, not at the top: the estimator's compiled kernels and the simulator only `next-view` needs.
    from runtime.tracking.next_view_cli import run_next_view

    return run_next_view(args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status (``runtime.exit_status``)."""
    logging.basicConfig(level=logging.WARNING, format="gazeloop: %(levelname)s: %(message)s")
    for handler in logging.getLogger().handlers:  # a recording takes INFO records too; stderr stays WARNING
        handler.setLevel(logging.WARNING)
    parser = _parser()
    # `sim cpv` and `conformance` take their own options (their --help included), parsed by them.
    args, extra = parser.parse_known_args(argv)
    if extra and not getattr(args, "takes_own_arguments", False):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    args.device_args = extra
    commands = {
        "run": _cmd_run,
        "replay": _cmd_replay,
        "record": _cmd_record,
        "config": _cmd_config,
        "sim": _cmd_sim,
        "conformance": _cmd_conformance,
        "devices": _cmd_devices,
        "protocol": _cmd_protocol,
        "report": _cmd_report,
        "calibrate": _cmd_calibrate,
        "next-view": _cmd_next_view,
        "study": _cmd_study,
    }
    with stop.handling_stop_signals():
        try:
            return report_errors("gazeloop", lambda: commands[args.command](args))
        except BrokenPipeError:  # the reader went away (`gazeloop ... | head`): nothing left to tell it
            sys.stderr.close()
            return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
