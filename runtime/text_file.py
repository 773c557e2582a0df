"""Reading the text files a user names (rig files, calibration files, calibration inputs) and
parsing them as TOML or JSON; a hostile file is refused with one line, quickly.

``read_text_file`` reads only a regular file (a FIFO, a device or a terminal could block
forever or never end) of at most ``MAX_TEXT_BYTES`` (the parsers' time and memory grow with
the size; the largest of these files is a few kB), as UTF-8.

``parse_toml`` and ``parse_json`` are the one place each format is parsed.  Both parsers
recurse into nested arrays and tables, and ``tomllib`` takes time quadratic in the parts of a
dotted key, so a text nested deeper than ``MAX_NESTING`` levels, or (TOML) with a key of more
than ``MAX_KEY_PARTS`` parts, is refused before the parser sees it.  The files gazeloop reads
nest at most four levels.
"""

from __future__ import annotations

import json
import os
import re
import stat
import tomllib
from pathlib import Path
from typing import Any

from drivers.errors import ConfigurationError

MAX_TEXT_BYTES = 1 << 20
"""Largest file read, bytes (1 MiB)."""
MAX_NESTING = 32
"""Deepest nesting of arrays and tables (inline or, in TOML, a table header's brackets) parsed."""
MAX_KEY_PARTS = 4
"""Most parts of a TOML key (a rig file's have at most three: ``pan.drive.node_id`` in a ``[[view]]``)."""

_FILE_KINDS = {
    stat.S_IFDIR: "a directory",
    stat.S_IFIFO: "a FIFO",
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
    stat.S_IFSOCK: "a socket",
}

# What a TOML text holds that is not structure: the four kinds of string, and comments.
_TOML_STRING_OR_COMMENT = re.compile(
    r'"""(?:[^\\]|\\.)*?"""' r"|'''.*?'''" r'|"(?:[^"\\\n]|\\.)*"' r"|'[^'\n]*'" r"|#[^\n]*",
    re.DOTALL,
)
# A dotted key of more than MAX_KEY_PARTS parts (strings already replaced by a bare "s").
_LONG_KEY = re.compile(rf"(?<![\w.-])[\w-]+(?:[ \t]*\.[ \t]*[\w-]+){{{MAX_KEY_PARTS},}}")
_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_BRACKET = re.compile(r"[\[\]{}]")


def _shown(path: str | Path) -> str:
    """``path`` as an error message shows it: quoted when it holds a character that is not
    printable (a newline would split the one-line message)."""
    text = str(path)
    return text if text.isprintable() else repr(text)


def read_text_file(path: str | Path, what: str) -> str:
    """The UTF-8 text of the regular file ``path`` (at most ``MAX_TEXT_BYTES``); anything else is a
    one-line ``ConfigurationError`` that starts with the path and names it a ``what`` file
    (``"rig"``, ``"calibration"``...)."""
    shown = _shown(path)
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer (it is refused just below).
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ConfigurationError(f"{shown}: no such {what} file") from None
    except OSError as err:
        raise ConfigurationError(f"{shown}: cannot read {what} file ({err.strerror or err})") from None
    try:
        kind = stat.S_IFMT(os.fstat(fd).st_mode)
        if kind != stat.S_IFREG:
            what_it_is = _FILE_KINDS.get(kind, "not a regular file")
            raise ConfigurationError(
                f"{shown}: {what_it_is}, not a {what} file (only a regular file is read)"
            )
        with open(fd, "rb", closefd=False) as f:
            data = f.read(MAX_TEXT_BYTES + 1)
    except OSError as err:
        raise ConfigurationError(f"{shown}: cannot read {what} file ({err.strerror or err})") from None
    finally:
        os.close(fd)
    if len(data) > MAX_TEXT_BYTES:
        raise ConfigurationError(
            f"{shown}: larger than {MAX_TEXT_BYTES >> 20} MiB, too large for a {what} file"
        )
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigurationError(f"{shown}: cannot read {what} file (not UTF-8: {err.reason})") from None


def _nesting(structure: str) -> int:
    """The deepest nesting of ``[``/``{`` in ``structure`` (strings and comments removed)."""
    depth = deepest = 0
    for bracket in _BRACKET.findall(structure):
        depth = depth + 1 if bracket in "[{" else max(0, depth - 1)
        deepest = max(deepest, depth)
    return deepest


def parse_toml(text: str, name: str) -> dict[str, Any]:
    """The table of TOML ``text``; ``name`` (the file) starts every error's one line."""
    structure = _TOML_STRING_OR_COMMENT.sub(lambda m: "" if m.group().startswith("#") else "s", text)
    if _nesting(structure) > MAX_NESTING:
        raise ConfigurationError(f"{name}: not valid TOML: nested deeper than {MAX_NESTING} levels")
    if _LONG_KEY.search(structure):
        raise ConfigurationError(f"{name}: not valid TOML: a key of more than {MAX_KEY_PARTS} parts")
    try:
        return tomllib.loads(text)
    except ValueError as err:  # a TOMLDecodeError, or an integer too long to convert
        raise ConfigurationError(f"{name}: not valid TOML: {err}") from None


def parse_json(text: str, name: str, what: str) -> Any:
    """The value of JSON ``text``; ``name`` (the file) starts every error's one line, which says
    it is not a ``what`` file."""
    if _nesting(_JSON_STRING.sub("", text)) > MAX_NESTING:
        raise ConfigurationError(f"{name}: not a {what} file (JSON nested deeper than {MAX_NESTING} levels)")
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigurationError(
            f"{name}: not a {what} file (invalid JSON at line {err.lineno} column {err.colno})"
        ) from None
    except ValueError as err:  # an integer too long to convert
        raise ConfigurationError(f"{name}: not a {what} file ({err})") from None


def read_json_file(path: str | Path, what: str) -> Any:
    """``parse_json`` of the text of ``path`` (``read_text_file``)."""
    return parse_json(read_text_file(path, what), str(path), what)
