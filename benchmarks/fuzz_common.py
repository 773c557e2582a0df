"""What every fuzz target shares: per-input seeds, a hang bound, and the record of what escaped.

An *escape* is an exception a target's contract does not allow (the target says which are
allowed), or a broken contract the harness checks itself (``ContractViolation``).  Escapes are
grouped by kind: the exception's type chain (``CanOperationError <- UnicodeDecodeError`` for an
exception raised from another) and the innermost frame it was raised in, so two different bugs
that raise the same type stay apart.  The first input of each kind is saved as a reproducer:
the raw input (``NAME.bin``, ``.toml``, ``.json``...) beside ``NAME.meta.json`` (the target, the
exception, what the replay needs); ``python -m benchmarks.fuzz --replay FILE`` runs it again.

A *hang* is one input that ran past its time bound (``Deadline``): a SIGALRM interrupts it with
``InputTimeout``, a ``BaseException`` so that no ``except Exception`` in the code under test
swallows it.  The bound is seconds, where an input takes milliseconds.
"""

from __future__ import annotations

import faulthandler
import json
import math
import os
import random
import signal
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "fuzz"
INPUT_BOUND_S = 10.0
"""The time one input may take before it counts as a hang (inputs take milliseconds)."""


class InputTimeout(BaseException):
    """An input ran past its time bound (raised by ``Deadline``'s alarm)."""


class ContractViolation(Exception):
    """A broken contract that raised nothing: the harness's own check failed (message = which)."""


def scratch_dir() -> TemporaryDirectory[str]:
    """A temporary folder for input files, in memory where the machine has one (a file per input)."""
    shm = Path("/dev/shm")
    where = str(shm) if shm.is_dir() and os.access(shm, os.W_OK) else None
    return TemporaryDirectory(prefix="gazeloop-fuzz-", dir=where)


def input_rng(seed: int, target: str, index: int) -> random.Random:
    """The generator of input ``index`` of ``target``: the same input whatever ran before it."""
    return random.Random(f"{seed}/{target}/{index}")


class Deadline:
    """Bounds each input's time with SIGALRM (main thread only); tracks the slowest input.

    SIGALRM interrupts Python code, and C code that checks for signals (``re`` does); a C loop
    that does not (an extension's kernel, say) never sees it.  For that, ``faulthandler``'s
    watchdog thread, re-armed at most once per bound, ends the whole process with a traceback of
    where it hung, between 2 and 3 bounds after the input started.
    """

    def __init__(self, bound_s: float = INPUT_BOUND_S) -> None:
        self.bound_s = bound_s
        self.slowest_s = 0.0
        self._armed_at = -math.inf

    @contextmanager
    def installed(self) -> Iterator[Deadline]:
        """Install the alarm handler for a target's run; restores the previous one after."""

        def alarm(signum: int, frame: object) -> None:
            raise InputTimeout(f"input still running after {self.bound_s:g} s")

        previous = signal.signal(signal.SIGALRM, alarm)
        try:
            yield self
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)
            faulthandler.cancel_dump_traceback_later()
            self._armed_at = -math.inf

    @contextmanager
    def bound(self) -> Iterator[None]:
        """Run the body under the bound (``InputTimeout`` past it)."""
        start = time.perf_counter()
        if start - self._armed_at > self.bound_s:  # re-arming costs ~0.1 ms: not once per input
            self._arm_watchdog()
            self._armed_at = start
        signal.setitimer(signal.ITIMER_REAL, self.bound_s)
        try:
            yield
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            self.slowest_s = max(self.slowest_s, time.perf_counter() - start)

    def _arm_watchdog(self) -> None:
        # the process's own stderr: a test runner's capture of sys.stderr has no file descriptor
        stderr = sys.__stderr__
        if stderr is not None:
            faulthandler.dump_traceback_later(3 * self.bound_s, exit=True, file=stderr)


def _short_path(filename: str) -> str:
    """A source path without the machine's prefix: repo-relative, or from site-packages / lib."""
    text = str(filename)
    for marker in ("site-packages/", f"python{sys.version_info[0]}.{sys.version_info[1]}/"):
        if marker in text:
            return text.split(marker, 1)[1]
    path = Path(filename)
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return path.name


def exception_chain(err: BaseException) -> list[BaseException]:
    """``err`` and the exceptions it was raised from (``__cause__``, else ``__context__``)."""
    chain = [err]
    while True:
        nxt = chain[-1].__cause__ or chain[-1].__context__
        if nxt is None or nxt in chain:
            return chain
        chain.append(nxt)


def where_raised(err: BaseException) -> tuple[str, str]:
    """Where the deepest exception of ``err``'s chain was raised: (``file function``, ``file:line``).

    The first names the kind of escape, the second tells apart variants within it.  For a
    RecursionError only the file names the kind: any function of a recursion may hit the limit.
    """
    root = exception_chain(err)[-1]
    tb = root.__traceback__
    if tb is None:
        return "?", "?"
    while tb.tb_next is not None:  # walked, not extracted: a RecursionError has a thousand frames
        tb = tb.tb_next
    code = tb.tb_frame.f_code
    path = _short_path(code.co_filename)
    place = path if isinstance(root, RecursionError) else f"{path} {code.co_name}"
    return place, f"{path}:{tb.tb_lineno}"


def one_line(text: str, limit: int = 240) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass
class EscapeKind:
    """One kind of escape: how often, and a reproducer of each variant (line it was raised at)."""

    exception: str
    where: str
    message: str  # of the first occurrence
    count: int = 0
    reproducer: str | None = None  # of the first occurrence
    variants: dict[str, str | None] = field(default_factory=dict)  # file:line -> its first reproducer
    wedged: int = 0  # occurrences after which the target refused every later input (slcan)


MAX_VARIANTS = 32
"""Reproducers kept per kind of escape, one per line it was raised at."""


@dataclass
class Findings:
    """What one target's run found.  ``out`` (None: save nothing) is the target's reproducer folder."""

    target: str
    out: Path | None
    escapes: dict[str, EscapeKind] = field(default_factory=dict)
    hangs: int = 0
    hang_reproducer: str | None = None
    _saved: int = 0

    def escape(self, err: BaseException, data: bytes, ext: str, meta: dict[str, Any]) -> EscapeKind:
        """Count ``err`` (raised by ``data``); save ``data`` if it is the first of its kind or variant."""
        if isinstance(err, ContractViolation):  # the message names the contract; the cause, the case
            exception, where = "ContractViolation", one_line(err)
            variant = where
            err = err.__cause__ or err
        else:
            exception = " <- ".join(type(e).__name__ for e in exception_chain(err))
            where, variant = where_raised(err)
        key = f"{exception} @ {where}"
        kind = self.escapes.get(key)
        if kind is None:
            kind = self.escapes[key] = EscapeKind(exception, where, one_line(err))
        if variant not in kind.variants and len(kind.variants) < MAX_VARIANTS:
            self._saved += 1
            record = {"exception": exception, "where": variant, "message": one_line(err)}
            kind.variants[variant] = self._save(f"escape-{self._saved}", data, ext, meta | record)
            kind.reproducer = kind.reproducer or kind.variants[variant]
        kind.count += 1
        return kind

    def hang(self, data: bytes, ext: str, meta: dict[str, Any]) -> None:
        """Count an input that ran past its bound; the first one is saved."""
        self.hangs += 1
        if self.hangs == 1:
            self.hang_reproducer = self._save("hang", data, ext, meta)

    def _save(self, name: str, data: bytes, ext: str, meta: dict[str, Any]) -> str | None:
        if self.out is None:
            return None
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / f"{name}{ext}"
        path.write_bytes(data)
        record = {"target": self.target, **meta}
        record["replay"] = f"python -m benchmarks.fuzz --replay {_display(path)}"
        meta_path(path).write_text(json.dumps(record, indent=2) + "\n")
        return _display(path)

    def as_dict(self) -> dict[str, Any]:
        return {
            "escapes": sum(k.count for k in self.escapes.values()),
            "escape_kinds": [vars(k) for k in self.escapes.values()],
            "hangs": self.hangs,
            "hang_reproducer": self.hang_reproducer,
        }


def meta_path(reproducer: Path) -> Path:
    """The sidecar of a reproducer file: ``x.toml`` -> ``x.meta.json``."""
    return reproducer.with_name(reproducer.name.split(".", 1)[0] + ".meta.json")


def _display(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)
