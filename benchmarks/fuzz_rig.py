"""Fuzz target ``rig``: mutated rig files through ``runtime.config.parse_rig`` (and ``load_rig``,
and ``gazeloop config FILE`` in process, for every ``CLI_EVERY``-th file).

Bases: the output of ``gazeloop config --mock`` and ``examples/lab-rig.toml``.  Mutations are
textual, one to four per file: lines deleted, duplicated or swapped; a value replaced by a random
TOML value (another type, huge, negative, NaN, infinite, 5000-digit integers, long strings,
arrays, inline tables, dates); values nested thousands deep; unknown keys and tables; a
``[[view]]`` block copied or dropped; quotes broken; the file cut short; characters changed;
calibration paths pointing at an empty file, a folder, a file that is not JSON or not UTF-8, or a
valid calibration of each kind.  The contract: a ``RigConfig`` (which ``dump_rig`` writes back
to an equal one) or a one-line ``ConfigurationError``; nothing else, no hang, no
``MemoryError``.  ``gazeloop config FILE`` must exit 0 (``FILE: ok``) or 2 with exactly one
line on stderr.
"""

from __future__ import annotations

import io
import random
import re
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Any

from benchmarks.fuzz_calibration import write_samples
from benchmarks.fuzz_common import (
    ROOT,
    ContractViolation,
    Deadline,
    Findings,
    InputTimeout,
    input_rng,
    scratch_dir,
)
from drivers.errors import ConfigurationError
from runtime import cli
from runtime.config import dump_rig, load_rig, mock_rig, parse_rig

TARGET = "rig"
CLI_EVERY = 25
LAB_RIG = ROOT / "examples" / "lab-rig.toml"

_KEY = re.compile(r"^(\s*)([\w-]+)(\s*=\s*)(.*)$")
_HEADER = re.compile(r"^\s*\[")
_WORDS = ("skip", "catch_up", "virtual", "realtime", "none", "2d", "3d", "static", "Skip", "3D", " skip")
_PATHS = ("empty.json", "folder", "not-json.json", "not-utf8.json", "missing.json", "/", "/dev/null", "..")
_PATHS_KINDS = ("intrinsics.json", "stereo.json", "hand-eye.json", "pivot.json")


def bases() -> list[str]:
    """The rig files mutations start from."""
    return [dump_rig(mock_rig()), LAB_RIG.read_text(encoding="utf-8")]


def write_calibration_pool(folder: Path) -> None:
    """The files the fuzzed calibration paths point at (relative to the rig file's folder)."""
    write_samples(folder)
    (folder / "empty.json").write_bytes(b"")
    (folder / "folder").mkdir(exist_ok=True)
    (folder / "not-json.json").write_text("this is not JSON\n")
    (folder / "not-utf8.json").write_bytes(b'{"format": "\xff\xfe"}')


def toml_value(rng: random.Random, depth: int = 0) -> str:
    """A random TOML value, as text (of any type, valid TOML or nearly)."""
    op = rng.randrange(14 if depth < 2 else 11)
    if op == 0:
        return rng.choice(
            ("0", "1", "-1", "9223372036854775807", "-9223372036854775808", "18446744073709551616")
        )
    if op == 1:
        return rng.choice(
            ("10" + "0" * 30, "1" * 5000, "-" + "9" * 4400, "0xDEADBEEF", "0o777", "0b1011", "1_000")
        )
    if op == 2:
        return rng.choice(
            ("nan", "+nan", "-nan", "inf", "+inf", "-inf", "1e308", "1e309", "-1e309", "5e-324")
        )
    if op == 3:
        return rng.choice(("-0.0", "1e-400", "3.14", "-1e6", "1e300", "-273.15", "0.5", "2.5e-3", "1e15"))
    if op == 4:
        return rng.choice(("true", "false"))
    if op == 5:
        return (
            '"'
            + rng.choice(("", "x", "sim://board/left", "can://slcan//dev/null", "\\u0000", "é", "\\t"))
            + '"'
        )
    if op == 6:
        return '"' + rng.choice(_WORDS) + '"'
    if op == 7:
        return '"' + "x" * rng.choice((1000, 100_000)) + '"'
    if op == 8:
        return rng.choice(
            ("1979-05-27T07:32:00Z", "07:32:00", "1979-05-27", "1979-05-27T00:32:00.999999-07:00")
        )
    if op == 9:
        return rng.choice(
            ("[]", "{}", "[1, 2]", "[0.0, 0.0]", '["a", 1]', "[[1, 2], [3, 4]]", "[1.0, 2.0, 3.0, 4.0]")
        )
    if op == 10:
        return "'" + rng.choice(("literal", "C:\\path", "")) + "'"
    if op == 11:
        return "[" + ", ".join(toml_value(rng, depth + 1) for _ in range(rng.randrange(1, 5))) + "]"
    if op == 12:
        return (
            "{ "
            + ", ".join(f"k{i} = {toml_value(rng, depth + 1)}" for i in range(rng.randrange(1, 4)))
            + " }"
        )
    return rng.choice(('"""multi\nline"""', "'''raw\nlines'''", '"\\q"', '"unterminated'))


def _deep(rng: random.Random) -> str:
    depth = rng.choice((10, 100, 1000, 5000, 100_000))
    if rng.random() < 0.5:
        return "[" * depth + "1" + "]" * depth
    return "{ a = " * depth + "1" + " }" * depth


def _key_lines(lines: list[str]) -> list[int]:
    return [i for i, line in enumerate(lines) if _KEY.match(line) and not line.lstrip().startswith("#")]


def _replace_value(lines: list[str], at: int, value: str) -> None:
    m = _KEY.match(lines[at])
    if m:
        lines[at] = m.group(1) + m.group(2) + m.group(3) + value


def _view_block(lines: list[str]) -> tuple[int, int]:
    """Line range of the first ``[[view]]`` block (up to the next top-level table); empty if none."""
    start = next((i for i, line in enumerate(lines) if line.strip() == "[[view]]"), len(lines))
    end = next(
        (
            i
            for i in range(start + 1, len(lines))
            if _HEADER.match(lines[i]) and not lines[i].strip().startswith("[view")
        ),
        len(lines),
    )
    return start, end


def mutate(rng: random.Random, text: str) -> str:
    """One text mutation of a rig file (see the module docstring for the kinds)."""
    lines = text.splitlines() or [""]
    keys = _key_lines(lines) or [0]
    at = rng.choice(keys)
    op = rng.randrange(15)
    if op == 0:
        del lines[rng.choice((at, rng.randrange(len(lines))))]
    elif op == 1:
        lines.insert(at, lines[at])
    elif op == 2:
        other = rng.randrange(len(lines))
        lines[at], lines[other] = lines[other], lines[at]
    elif op in (3, 4, 5):
        _replace_value(lines, at, toml_value(rng))
    elif op == 6:
        lines.insert(
            rng.randrange(len(lines) + 1),
            rng.choice(("unknown_knob", "fx", "rate_hz", "view")) + " = " + toml_value(rng),
        )
    elif op == 7:
        lines.insert(
            rng.randrange(len(lines) + 1),
            rng.choice(("[unknown]", "[[view]]", "[loop]", "[view.camera]", "[sim.x]", "[[loop]]")),
        )
    elif op == 8:
        _replace_value(lines, at, _deep(rng))
    elif op == 9:  # quoting broken
        line = lines[at]
        quote = line.find('"')
        lines[at] = line[:quote] + line[quote + 1 :] if quote >= 0 else line + rng.choice(('"', "'", '"""'))
    elif op == 10:  # a [[view]] block copied (three views) or dropped (one)
        start, end = _view_block(lines)
        block = lines[start:end]
        if rng.random() < 0.5:
            lines[end:end] = block
        else:
            del lines[start:end]
    elif op == 11:  # a table header misspelt
        headers = [i for i, line in enumerate(lines) if _HEADER.match(line)] or [at]
        h = rng.choice(headers)
        lines[h] = (
            lines[h].replace("view", rng.choice(("veiw", "View", "view.view", ""))).replace("loop", "lop")
        )
    elif op == 12:
        text = "\n".join(lines)
        return text[: rng.randrange(len(text) + 1)]
    elif op == 13:  # characters changed: control, non-ASCII, NUL, lone surrogate
        text = "\n".join(lines)
        p = rng.randrange(len(text) + 1)
        return (
            text[:p]
            + rng.choice(("\x00", "\x07", "\r", "\u00e9", "\ud800", "\ufeff", "=", "[", "#", "\\"))
            + text[p:]
        )
    else:  # a calibration path
        names = [i for i in _key_lines(lines) if _KEY.match(lines[i])[2].endswith("calibration")]  # type: ignore[index]
        if names:
            _replace_value(lines, rng.choice(names), '"' + rng.choice(_PATHS + _PATHS_KINDS) + '"')
    return "\n".join(lines) + "\n"


def rig_input(rng: random.Random, texts: list[str]) -> str:
    text = rng.choice(texts)
    for _ in range(rng.choice((1, 1, 1, 2, 3, 4))):
        text = mutate(rng, text)
    return text


# ---------------------------------------------------------------- the contract


def _one_line(err: ConfigurationError) -> None:
    if "\n" in str(err):
        raise ContractViolation("ConfigurationError message spans lines") from err


def check_text(text: str, base_dir: Path) -> bool:
    """``parse_rig``; True if it is a rig, False if it was refused as the contract says.

    A rig accepted must also come back equal through ``dump_rig`` and ``parse_rig`` (what
    ``gazeloop config --mock`` promises of the file it writes).
    """
    try:
        rig = parse_rig(text, "fuzz.toml", base_dir=base_dir)
    except ConfigurationError as err:
        _one_line(err)
        return False
    try:
        again = parse_rig(dump_rig(rig), "dumped.toml", base_dir=base_dir)
    except ConfigurationError as err:
        raise ContractViolation("an accepted rig, dumped, is refused") from err
    if again != rig:
        raise ContractViolation("an accepted rig, dumped and read back, differs")
    return True


def check_file(path: Path) -> None:
    """``load_rig(path)``, then ``gazeloop config PATH`` in process: exit 0 or 2, one line on stderr."""
    try:
        load_rig(path)
    except ConfigurationError as err:
        _one_line(err)
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        status = cli.main(["config", str(path)])
    lines = err.getvalue().splitlines()
    if status == 0 and not lines and out.getvalue().startswith(f"{path}: ok"):
        return
    if status == 2 and len(lines) == 1 and lines[0].startswith("gazeloop: error:"):
        return
    raise ContractViolation(f"gazeloop config exited {status} with {len(lines)} stderr lines")


def run(files: int, seed: int, out: Path | None, deadline: Deadline) -> dict[str, Any]:
    """Fuzz ``files`` rig files; the report (see ``benchmarks.fuzz``)."""
    findings = Findings(TARGET, out / TARGET if out else None)
    texts = bases()
    accepted = cli_runs = 0
    start = time.perf_counter()
    with scratch_dir() as tmp:
        folder = Path(tmp)
        write_calibration_pool(folder)
        rig_path = folder / "rig.toml"
        for index in range(files):
            rng = input_rng(seed, TARGET, index)
            text = rig_input(rng, texts)
            data = text.encode("utf-8", "surrogatepass")
            meta = {"seed": seed, "index": index}
            try:
                with deadline.bound():
                    accepted += check_text(text, folder)
                    if index % CLI_EVERY == 0:
                        cli_runs += 1
                        rig_path.write_bytes(data)
                        check_file(rig_path)
            except InputTimeout:
                findings.hang(data, ".toml", meta)
            except Exception as err:
                findings.escape(err, data, ".toml", meta)
    seconds = time.perf_counter() - start
    return {
        "inputs": files,
        "inputs_what": "rig files",
        "accepted": accepted,
        "cli_runs": cli_runs,
        "seconds": round(seconds, 2),
        "inputs_per_s": round(files / seconds) if seconds else None,
        "slowest_input_ms": round(deadline.slowest_s * 1e3, 2),
        **findings.as_dict(),
    }


def replay(data: bytes, meta: dict[str, Any]) -> str:
    """``parse_rig`` on the saved text, then ``load_rig`` and ``gazeloop config`` on the file."""
    with scratch_dir() as tmp:
        folder = Path(tmp)
        write_calibration_pool(folder)
        path = folder / "rig.toml"
        path.write_bytes(data)
        # the seeded mode wrote its text with surrogatepass; libFuzzer's bytes are read as the mode read them
        accepted = check_text(
            data.decode("utf-8", "replace" if meta.get("atheris") else "surrogatepass"), folder
        )
        check_file(path)
    return "no escape; " + ("accepted" if accepted else "refused with a one-line error")
