"""argparse ``type=`` parsers shared by the command line's subcommands: one clear message each.

Every argument is checked when the command line is parsed, before any work starts: a bad
value is exit status 2 and one line, never a traceback or a run that cannot end.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr (exit status 2), pointing at
    ``--help`` instead of printing the usage."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def integer_at_least(lowest: int, highest: int | None = None) -> Callable[[str], int]:
    """A parser of integers ``>= lowest`` (and ``<= highest``, when given)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"{text!r} must be >= {lowest}")
        if highest is not None and value > highest:
            raise argparse.ArgumentTypeError(f"{text!r} must be <= {highest}")
        return value

    return parse


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def finite_float(text: str) -> float:
    """Any finite number."""
    return _number(text)


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number")
    return value


def positive_float_at_most(highest: float, unit: str = "") -> Callable[[str], float]:
    """A parser of numbers in ``(0, highest]``."""

    def parse(text: str) -> float:
        value = positive_float(text)
        if value > highest:
            raise argparse.ArgumentTypeError(f"{text!r} must be at most {highest:g}{unit}")
        return value

    return parse


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a number >= 0")
    return value


def output_file(text: str) -> str:
    """A path a file can be written to: not a directory, in a folder that exists and is writable.

    Checked when the command line is parsed, so a bad path fails before the work, not after it.
    """
    try:
        return _writable_file(text)
    except OSError as err:  # e.g. a name too long for the file system
        raise argparse.ArgumentTypeError(f"{text[:80]!r}...: {err.strerror}") from None


def _writable_file(text: str) -> str:
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file")
    if path.exists() and not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a regular file")
    folder = path.parent
    if not folder.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: no folder {str(folder)!r} to write it in")
    if not os.access(path if path.exists() else folder, os.W_OK):
        raise argparse.ArgumentTypeError(f"{text!r} cannot be written (permission denied)")
    return text


MAX_DURATION_S = 1e8
"""Longest run (about three years): the loop's memory does not grow with it (runtime.timing_stats)."""

seed = integer_at_least(0, 2**64 - 1)
positive_int = integer_at_least(1)
duration_s = positive_float_at_most(MAX_DURATION_S, " s")


def host_port(text: str) -> str:
    """``HOST:PORT`` with a port in 0..65535 (0: any free one)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT (a port 0..65535)")
    return text
