"""The coverage-guided mode of the fuzz campaign: libFuzzer (through atheris) drives one target.

    pip install -e '.[fuzz]'
    python -m benchmarks.fuzz_atheris TARGET [--runs N] [--seed S] [--out DIR]

TARGET is ``wire``, ``slcan``, ``rig`` or ``calibration``.  The target's packages are instrumented
for coverage (not the harness); libFuzzer starts from a corpus of the seeded campaign's own
inputs and mutates toward new coverage.  Each input goes through the same contract check as in
the seeded mode (``benchmarks.fuzz``), under the same 10 s bound (libFuzzer's own timeout is
off: the harness's alarm bounds inputs); escapes are saved the same way, under
``OUT/TARGET-atheris`` (``--replay`` runs them), and the campaign goes on.  After ``--runs``
inputs the report is written to ``OUT/TARGET-atheris.json`` and the process exits.  libFuzzer
is seeded by ``--seed``, but which inputs it reaches also depends on timing (it is reproducible
only roughly): the seeded mode is the reproducible one.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.fuzz_common import DEFAULT_OUT, Deadline, Findings, InputTimeout, input_rng, scratch_dir

CORPUS_SIZE = 64
"""Seeded inputs libFuzzer starts from."""
#: the packages each target instruments for coverage (atheris instruments whole top-level packages)
INSTRUMENT: dict[str, list[str]] = {
    "wire": ["firmware_protocol"],
    "slcan": ["drivers", "can"],
    "rig": ["tomllib", "runtime", "sim_backends", "drivers"],
    "calibration": ["runtime"],
}
#: modules never instrumented: numba compiles them, and instrumented bytecode is no longer numba's to type
NUMBA_MODULES = [
    "drivers.kernels",
    "runtime.tracking.uncertainty",
    "sim_backends.cia402.motion",
    "sim_backends.cia402.physics",
    "sim_backends.render",
]
WIRE_MAX_LEN = 2048
"""The longest wire input: a few frames (at most 274 bytes each, encoded)."""


def _wire_input(data: bytes) -> tuple[bytes, dict[str, Any]]:
    """The stream and its reads: the first byte chooses the read size, as the seeded chunkings do."""
    step = 1 + (data[0] if data else 0) * 17
    body = data[1:]
    return body, {"cuts": [*range(step, len(body), step), len(body)]}


def _plain_input(data: bytes) -> tuple[bytes, dict[str, Any]]:
    return data, {}


def _wire_check(data: bytes, meta: dict[str, Any], folder: Path) -> None:
    from benchmarks import fuzz_wire

    fuzz_wire.check_stream(data, meta["cuts"], {})


def _slcan_check(data: bytes, meta: dict[str, Any], folder: Path) -> None:
    from benchmarks import fuzz_slcan

    fuzz_slcan.check_line(data)


def _rig_check(data: bytes, meta: dict[str, Any], folder: Path) -> None:
    from benchmarks import fuzz_rig

    fuzz_rig.check_text(data.decode("utf-8", "replace"), folder)


def _calibration_check(data: bytes, meta: dict[str, Any], folder: Path) -> None:
    from benchmarks import fuzz_calibration

    path = folder / "input.json"
    path.write_bytes(data)
    fuzz_calibration.check_file(path, None)


def _wire_corpus(seed: int) -> list[bytes]:
    from benchmarks import fuzz_wire

    pool = fuzz_wire.Pool(seed)
    segments = (fuzz_wire.build_segment(input_rng(seed, "wire", k), pool, 4) for k in range(CORPUS_SIZE))
    return [b"\x03" + seg.stream[: WIRE_MAX_LEN - 1] for seg in segments]


def _slcan_corpus(seed: int) -> list[bytes]:
    from benchmarks import fuzz_slcan

    # one line each: parse_slcan_line's input (half valid frames, half malformed)
    rngs = [input_rng(seed, "slcan-parse", k) for k in range(CORPUS_SIZE)]
    return [
        fuzz_slcan.valid_line(r).encode() + b"\r" if k % 2 else fuzz_slcan.malformed_line(r)
        for k, r in enumerate(rngs)
    ]


def _rig_corpus(seed: int) -> list[bytes]:
    from benchmarks import fuzz_rig

    texts = fuzz_rig.bases()
    return [
        fuzz_rig.rig_input(input_rng(seed, "rig", k), texts).encode("utf-8", "replace")
        for k in range(CORPUS_SIZE)
    ]


def _calibration_corpus(seed: int) -> list[bytes]:
    from benchmarks import fuzz_calibration

    with scratch_dir() as tmp:
        bases = {kind: path.read_text() for kind, path in fuzz_calibration.write_samples(Path(tmp)).items()}
    return [
        fuzz_calibration.calibration_input(input_rng(seed, "calibration", k), bases)
        for k in range(CORPUS_SIZE)
    ]


Check = Callable[[bytes, dict[str, Any], Path], None]
Split = Callable[[bytes], tuple[bytes, dict[str, Any]]]
#: target -> (libFuzzer's bytes -> the input and its meta, the contract check, the seed corpus,
#: libFuzzer's -max_len, the reproducers' extension)
TARGETS: dict[str, tuple[Split, Check, Callable[[int], list[bytes]], int, str]] = {
    "wire": (_wire_input, _wire_check, _wire_corpus, WIRE_MAX_LEN, ".bin"),
    "slcan": (_plain_input, _slcan_check, _slcan_corpus, 512, ".bin"),
    "rig": (_plain_input, _rig_check, _rig_corpus, 64 * 1024, ".toml"),
    "calibration": (_plain_input, _calibration_check, _calibration_corpus, 16 * 1024, ".json"),
}
#: the seeded mode's replayer of each target's reproducers
REPLAY_AS = {"wire": "wire", "slcan": "slcan-parse", "rig": "rig", "calibration": "calibration"}


class Campaign:
    """Counts inputs, checks each, records escapes and hangs; writes the report after ``runs``."""

    def __init__(self, target: str, runs: int, out: Path, folder: Path) -> None:
        self.target, self.runs, self.out, self.folder = target, runs, out, folder
        self.split, self.check, _, _, self.ext = TARGETS[target]
        self.findings = Findings(REPLAY_AS[target], out / f"{target}-atheris")
        self.deadline = Deadline()
        self.inputs = 0
        self.start = time.perf_counter()

    def one_input(self, raw: bytes) -> None:
        data, meta = self.split(raw)
        meta["atheris"] = True
        try:
            with self.deadline.bound():
                self.check(data, meta, self.folder)
        except InputTimeout:
            self.findings.hang(data, self.ext, meta)
        except Exception as err:
            self.findings.escape(err, data, self.ext, meta)
        self.inputs += 1
        if self.inputs >= self.runs:
            self.finish()

    def report(self) -> dict[str, Any]:
        seconds = time.perf_counter() - self.start
        return {
            "inputs": self.inputs,
            "inputs_what": f"{self.target} inputs (coverage-guided)",
            "seconds": round(seconds, 2),
            "inputs_per_s": round(self.inputs / seconds) if seconds else None,
            "slowest_input_ms": round(self.deadline.slowest_s * 1e3, 2),
            **self.findings.as_dict(),
        }

    def finish(self) -> None:
        """Write the report and leave: libFuzzer's loop never returns."""
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / f"{self.target}-atheris.json").write_text(json.dumps(self.report(), indent=2) + "\n")
        sys.stdout.flush()
        os._exit(0)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.fuzz_atheris", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("target", choices=sorted(TARGETS))
    parser.add_argument("--runs", type=int, default=100_000, help="inputs to run (100000)")
    parser.add_argument("--seed", type=int, default=1, help="libFuzzer's seed and the corpus's (1)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    with atheris.instrument_imports(include=INSTRUMENT[args.target], exclude=NUMBA_MODULES):
        from benchmarks import fuzz_calibration, fuzz_rig, fuzz_slcan, fuzz_wire  # noqa: F401
    _, _, corpus_of, max_len, _ = TARGETS[args.target]
    with scratch_dir() as tmp:
        folder = Path(tmp)
        corpus = folder / "corpus"
        corpus.mkdir()
        for k, data in enumerate(corpus_of(args.seed)):
            (corpus / f"seed-{k}").write_bytes(data)
        if args.target == "rig":
            fuzz_rig.write_calibration_pool(folder)  # what the fuzzed calibration paths point at
        campaign = Campaign(args.target, args.runs, args.out, folder)
        libfuzzer = [
            sys.argv[0],
            f"-seed={args.seed}",
            f"-max_len={max_len}",
            "-timeout=0",
            "-rss_limit_mb=4096",
        ]
        atheris.Setup([*libfuzzer, str(corpus)], campaign.one_input)
        with campaign.deadline.installed():
            atheris.Fuzz()
    return 0


if __name__ == "__main__":
    sys.exit(main())
