"""A long fuzz campaign over gazeloop's parsers of outside input, seeded and reproducible.

    python -m benchmarks.fuzz [--frames N] [--slcan-lines N] [--rig-files N]
                              [--calibration-files N] [--cia402-frames N] [--seed S]
                              [--targets wire,slcan,rig,calibration,cia402] [--out DIR]
                              [--atheris-runs N]
    python -m benchmarks.fuzz --replay DIR/TARGET/escape-N.EXT

Targets (each module's docstring says what it feeds and the contract it checks):

* ``wire`` (``benchmarks/fuzz_wire.py``): mutated CPV wire frames, re-CRCed and damaged, with
  garbage, in random chunkings, through ``StreamDecoder.feed_events``; every intact frame must
  come out;
* ``slcan`` (``benchmarks/fuzz_slcan.py``): malformed slcan lines through ``BufferedSlcanBus``,
  over a pty and through its ``parse_slcan_line``; every valid frame between them must come out;
* ``rig`` (``benchmarks/fuzz_rig.py``): mutated rig files through ``parse_rig``, ``load_rig`` and
  ``gazeloop config FILE``;
* ``calibration`` (``benchmarks/fuzz_calibration.py``): mutated calibration files through
  ``load_calibration``;
* ``cia402`` (``benchmarks/fuzz_cia402.py``): EMCY payloads, every error code and statusword.

``--atheris-runs N`` then runs the coverage-guided mode (``benchmarks/fuzz_atheris.py``, the
optional ``fuzz`` extra: ``pip install -e '.[fuzz]'``) for N inputs on each of the first four
targets, one child process each; without atheris installed it is skipped, and says so.

An *escape* is an exception the target's contract does not allow, or a broken contract
(``ContractViolation``); a *hang*, an input past its time bound (10 s, where inputs take
milliseconds).  Every input is generated from (seed, target, index) alone, so a run is
reproducible and a reproducer names its input.  The first input of each kind of escape is saved
under ``--out`` (default ``benchmarks/results/fuzz``, git-ignored) with a ``.meta.json`` beside it;
``--replay FILE`` runs it again and prints what happens now, to check a fix.  The report is a
table per target on stdout and ``OUT/fuzz.json``.  Exit status: 0 without escapes and hangs,
1 with any.  Not a test and not a timing benchmark: the rates are for planning a campaign's length.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import fuzz_calibration, fuzz_cia402, fuzz_rig, fuzz_slcan, fuzz_wire
from benchmarks.fuzz_common import DEFAULT_OUT, ROOT, Deadline, InputTimeout, meta_path

#: target -> (its module, the option that sets its count, the default count)
TARGETS: dict[str, tuple[Any, str, int]] = {
    "wire": (fuzz_wire, "frames", 1_000_000),
    "slcan": (fuzz_slcan, "slcan_lines", 100_000),
    "rig": (fuzz_rig, "rig_files", 10_000),
    "calibration": (fuzz_calibration, "calibration_files", 10_000),
    "cia402": (fuzz_cia402, "cia402_frames", 100_000),
}
DEFAULT_SEED = 1


def default_counts() -> dict[str, int]:
    """Every target at its default length: the full campaign."""
    return {target: default for target, (_, _, default) in TARGETS.items()}


_REPLAYERS = {
    "wire": fuzz_wire.replay,
    "slcan-pty": fuzz_slcan.replay,
    "slcan-parse": fuzz_slcan.replay,
    "rig": fuzz_rig.replay,
    "calibration": fuzz_calibration.replay,
    "cia402": fuzz_cia402.replay,
}  # by the target a reproducer names (the coverage-guided mode's name the seeded mode's)


def run_campaign(
    counts: dict[str, int],
    seed: int,
    out: Path | None,
    progress: Callable[[str], None] | None = None,
    atheris_runs: int = 0,
) -> dict[str, Any]:
    """Run each target of ``counts`` (target -> inputs) in order; the JSON report.

    ``out`` receives the reproducers (None: nothing is written).  Per-target results are under
    ``results``, the slcan target's two modes as ``slcan (pty)`` and ``slcan (parse)``.  With
    ``atheris_runs`` (and ``out``), the targets the coverage-guided mode has then run that many
    inputs each, as ``TARGET (atheris)``.
    """
    results: dict[str, Any] = {}
    deadline = Deadline()
    with deadline.installed(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numpy's overflow warnings on fuzzed numbers: noise here
        for target, count in counts.items():
            if progress:
                progress(f"fuzzing {target}: {count} inputs...")
            deadline.slowest_s = 0.0
            result = TARGETS[target][0].run(count, seed, out, deadline)
            if target == "slcan":
                results |= {f"slcan ({mode})": r for mode, r in result.items()}
            else:
                results[target] = result
    skipped = None
    if atheris_runs and out is not None:
        if importlib.util.find_spec("atheris") is None:
            skipped = "atheris is not installed (pip install -e '.[fuzz]')"
        else:
            for target in (t for t in ATHERIS_TARGETS if t in counts):
                if progress:
                    progress(f"fuzzing {target} with atheris: {atheris_runs} inputs...")
                results[f"{target} (atheris)"] = run_atheris(target, atheris_runs, seed, out)
    return {
        "seed": seed,
        "counts": counts,
        "atheris_runs": atheris_runs,
        "atheris_skipped": skipped,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "commit": _commit(),
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "results": results,
        "escapes": sum(r["escapes"] for r in results.values()),
        "hangs": sum(r["hangs"] for r in results.values()),
    }


ATHERIS_TARGETS = ("wire", "slcan", "rig", "calibration")


def run_atheris(target: str, runs: int, seed: int, out: Path) -> dict[str, Any]:
    """``python -m benchmarks.fuzz_atheris TARGET`` in a child (libFuzzer's loop ends its process)."""
    out.mkdir(parents=True, exist_ok=True)
    report = out / f"{target}-atheris.json"
    report.unlink(missing_ok=True)
    argv = [sys.executable, "-m", "benchmarks.fuzz_atheris", target]
    argv += ["--runs", str(runs), "--seed", str(seed), "--out", str(out)]
    with (out / f"{target}-atheris.log").open("w") as log:
        done = subprocess.run(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, check=False)
    if not report.exists():
        raise RuntimeError(f"{' '.join(argv)} exited {done.returncode} without a report: see {log.name}")
    return json.loads(report.read_text())


def _commit() -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() or None


def table(report: dict[str, Any]) -> str:
    """The per-target table, then one row per kind of escape with its reproducer."""
    rows = [("target", "inputs", "escapes", "hangs", "intact recovered/sent", "inputs/s", "slowest ms", "s")]
    for name, r in report["results"].items():
        intact = f"{r['intact_recovered']}/{r['intact_sent']}" if "intact_sent" in r else "-"
        rows.append(
            (
                name,
                f"{r['inputs']} {r['inputs_what'].split(',')[0]}",
                str(r["escapes"]),
                str(r["hangs"]),
                intact,
                str(r["inputs_per_s"]),
                str(r["slowest_input_ms"]),
                str(r["seconds"]),
            )
        )
    lines = [f"Fuzzing, seed {report['seed']}, commit {report['commit']}", *_columns(rows)]
    if report.get("atheris_skipped"):
        lines.append(f"coverage-guided mode skipped: {report['atheris_skipped']}")
    kinds = [
        (
            name,
            str(k["count"]) + (f" ({k['wedged']} wedged)" if k["wedged"] else ""),
            k["exception"],
            k["where"],
            str(len(k["variants"])),
            k["reproducer"] or "-",
        )
        for name, r in report["results"].items()
        for k in r["escape_kinds"]
    ]
    if kinds:
        lines += ["", "Escapes by kind (variants: lines raised at, each with a reproducer in fuzz.json)"]
        lines += _columns([("target", "count", "exception", "where", "variants", "first reproducer"), *kinds])
    hangs = [
        (name, str(r["hangs"]), r["hang_reproducer"] or "-")
        for name, r in report["results"].items()
        if r["hangs"]
    ]
    if hangs:
        lines += ["", "Hangs", *_columns([("target", "count", "reproducer"), *hangs])]
    notes = [
        f"{name}: {r['junk_frames']} garbage lines taken as frames,"
        f" {r['impossible_frames']} of them impossible on CAN"
        for name, r in report["results"].items()
        if "junk_frames" in r
    ]
    return "\n".join([*lines, "", *notes])


def _columns(rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in rows]


def replay(path: Path) -> int:
    """Run a saved reproducer again; prints the escape it raises now, or that it raises none."""
    meta = json.loads(meta_path(path).read_text())
    data = path.read_bytes()
    deadline = Deadline()
    try:
        with deadline.installed(), deadline.bound(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            outcome = _REPLAYERS[meta["target"]](data, meta)
    except InputTimeout as err:
        print(f"{path}: hang: {err}")
        return 1
    except Exception as err:
        print(f"{path}: escape: {type(err).__name__}: {err}")
        return 1
    print(f"{path}: {outcome} (was: {meta.get('exception', 'hang')}: {meta.get('message', '')})")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.fuzz", description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=TARGETS["wire"][2], help="mutated wire frames (10^6)")
    parser.add_argument(
        "--slcan-lines", type=int, default=TARGETS["slcan"][2], help="malformed slcan lines per mode (10^5)"
    )
    parser.add_argument("--rig-files", type=int, default=TARGETS["rig"][2], help="mutated rig files (10^4)")
    parser.add_argument(
        "--calibration-files",
        type=int,
        default=TARGETS["calibration"][2],
        help="mutated calibration files (10^4)",
    )
    parser.add_argument(
        "--cia402-frames", type=int, default=TARGETS["cia402"][2], help="random EMCY payloads (10^5)"
    )
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"campaign seed ({DEFAULT_SEED})")
    parser.add_argument("--targets", default=",".join(TARGETS), help="comma-separated targets (all)")
    parser.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_OUT,
        help=f"reproducers and fuzz.json ({DEFAULT_OUT.relative_to(ROOT)})",
    )
    parser.add_argument(
        "--atheris-runs",
        type=int,
        default=0,
        metavar="N",
        help="then N coverage-guided inputs per target with atheris (0: off; needs the 'fuzz' extra)",
    )
    parser.add_argument("--replay", type=Path, metavar="FILE", help="run one saved reproducer again")
    return parser


def counts_from(args: argparse.Namespace) -> dict[str, int]:
    """Target -> inputs, for the targets asked, in campaign order."""
    asked = [t.strip() for t in args.targets.split(",") if t.strip()]
    unknown = [t for t in asked if t not in TARGETS]
    if unknown:
        raise SystemExit(
            f"python -m benchmarks.fuzz: error: unknown targets {unknown}; choose from {list(TARGETS)}"
        )
    counts = {t: getattr(args, TARGETS[t][1]) for t in TARGETS if t in asked}
    if any(n < 0 for n in counts.values()):
        raise SystemExit("python -m benchmarks.fuzz: error: counts must be >= 0")
    return counts


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.replay:
        return replay(args.replay)
    report = run_campaign(
        counts_from(args),
        args.seed,
        args.out,
        progress=lambda s: print(s, file=sys.stderr),
        atheris_runs=args.atheris_runs,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fuzz.json").write_text(json.dumps(report, indent=2) + "\n")
    print(table(report))
    print(f"\nwrote {args.out / 'fuzz.json'}")
    return 1 if report["escapes"] or report["hangs"] else 0


if __name__ == "__main__":
    sys.exit(main())
