"""Frozen dataclasses <-> TOML tables, with errors a user can act on.

``load(cls, table, source=...)`` builds a dataclass tree from a parsed TOML
table, checking every value's type against the field's annotation and
rejecting unknown keys with the file, the line (when it can be found) and
the nearest valid name.  The dataclasses check their values themselves when
constructed (``drivers.fields``): their ``FieldError`` gets the table's path
and the line, ``file:line: view[0].pan.drive.node_id = 0: must lie in 1..127``.
``dump(obj)`` writes the tree back as TOML, each field preceded by the
one-line ``doc`` from its metadata, so a dumped file is a commented template.
Supported field types: ``bool``, ``int``, ``float`` (ints accepted), ``str``,
``Literal[...]`` of strings, fixed-length ``tuple[float, ...]``-style tuples,
nested dataclasses, and ``tuple[Dataclass, ...]`` (a TOML array of tables).
A field whose metadata says ``"file": False`` is not part of the file
(neither read nor written).  A field whose metadata has a ``"table_class"``
holds a table whose dataclass the fields before it decide: ``table_class(built)``
(``built``: those fields' values) returns it when the file has the table.  A
field whose value is None is not written.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from drivers.errors import ConfigurationError
from drivers.fields import FieldError, field_error, spell

T = TypeVar("T")


class Source:
    """Where each table and key of a TOML text starts, for error messages.

    Paths are written as the loader writes them: ``view[1].camera.fx`` is the
    key ``fx`` of the ``[view.camera]`` table under the second ``[[view]]``.
    A line scan, not a TOML parser: it only has to find lines in a file that
    ``tomllib`` has already accepted.
    """

    _HEADER = re.compile(r"^\s*(\[\[?)\s*([\w.-]+)\s*\]\]?")
    _KEY = re.compile(r"^\s*([\w-]+)\s*=")

    def __init__(self, name: str, text: str) -> None:
        self.name = name
        self.text = text  # the file as written (a recording keeps it)
        self.lines: dict[str, int] = {}  # path of a table or key -> its 1-based line
        arrays: dict[str, int] = {}  # array-of-tables path -> index of its latest element
        table = ""
        for number, line in enumerate(text.splitlines(), start=1):
            header = self._HEADER.match(line)
            if header:
                parent, _, last = header.group(2).rpartition(".")
                table = _join(self._resolve(parent, arrays), last)
                if header.group(1) == "[[":  # a new element of an array of tables
                    arrays[table] = arrays.get(table, -1) + 1
                    table = f"{table}[{arrays[table]}]"
                self.lines.setdefault(table, number)
                continue
            key = self._KEY.match(line)
            if key:
                self.lines.setdefault(_join(table, key.group(1)), number)

    @staticmethod
    def _resolve(dotted: str, arrays: dict[str, int]) -> str:
        """``view.camera`` -> ``view[1].camera`` when ``view`` is an array of tables."""
        path = ""
        for part in filter(None, dotted.split(".")):
            path = _join(path, part)
            if path in arrays:
                path = f"{path}[{arrays[path]}]"
        return path

    def locate(self, path: str) -> str:
        """``file:line`` of ``path``, or of the nearest enclosing table found, or ``file``."""
        while True:
            if path in self.lines:
                return f"{self.name}:{self.lines[path]}"
            if "." not in path and "[" not in path:
                return self.name
            path = path[: max(path.rfind("."), path.rfind("["))]

    def error(self, err: FieldError) -> ConfigurationError:
        """``err`` (its key a path from the top level) as one line that starts with ``file:line``."""
        return ConfigurationError(f"{self.locate(err.key)}: {err}")


def load(
    cls: type[T],
    table: Mapping[str, Any],
    *,
    source: Source | None = None,
    given: Mapping[str, Any] | None = None,
) -> T:
    """Build ``cls`` from ``table``; raise ``ConfigurationError`` naming the first problem.

    ``source`` (default: none known) is the text ``table`` was parsed from, for the lines;
    ``given`` holds the values of ``cls``'s fields that are not part of the file."""
    src = source if source is not None else Source("<config>", "")
    try:
        return _build(cls, table, "", src, given or {})
    except FieldError as err:
        raise src.error(err) from None


def _build(cls: type[T], table: Any, path: str, src: Source, given: Mapping[str, Any]) -> T:
    if not isinstance(table, Mapping):
        raise ConfigurationError(f"{src.locate(path)}: {path or 'top level'} must be a table")
    fields = {f.name: f for f in file_fields(cls)}
    hints = typing.get_type_hints(cls)
    for key in table:
        if key not in fields:
            close = difflib.get_close_matches(key, fields, n=1)
            hint = f" (did you mean {_join(path, close[0])!r}?)" if close else ""
            valid = ", ".join(fields)
            raise ConfigurationError(
                f"{src.locate(_join(path, key))}: unknown key {_join(path, key)!r}{hint}; valid here: {valid}"
            )
    values = dict(given)
    for name, f in fields.items():
        if name in table:
            kind = f.metadata["table_class"](values) if "table_class" in f.metadata else hints[name]
            if "entries" in f.metadata and isinstance(table[name], list):
                # An array of tables of the wrong length is refused before its entries are built.
                error = field_error(f, table[name])
                if error is not None:
                    raise error.under(path)
            values[name] = _convert(kind, table[name], _join(path, name), src)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigurationError(f"{src.locate(path)}: missing key {_join(path, name)!r}")
    try:
        return cls(**values)
    except FieldError as err:  # its key is relative to this table
        raise err.under(path) from None


def _convert(hint: Any, value: Any, path: str, src: Source) -> Any:
    origin = typing.get_origin(hint)
    where = src.locate(path)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, path, src, {})  # type: ignore[arg-type]
    if origin is typing.Literal:
        choices = typing.get_args(hint)
        if value not in choices:
            raise ConfigurationError(
                f"{where}: {path} = {value!r}; choose one of {', '.join(map(repr, choices))}"
            )
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigurationError(f"{where}: {path} must be an array, got {_tname(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]", src) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigurationError(f"{where}: {path} must have {len(args)} elements, got {len(value)}")
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(_convert(a, v, f"{path}[{i}]", src) for i, (a, v) in pairs)
    if origin in (typing.Union, types.UnionType):
        raise TypeError(f"config field {path}: union types are not supported")  # a schema bug, not user input
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigurationError(f"{where}: {path} must be true or false, got {_tname(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigurationError(f"{where}: {path} must be an integer, got {_tname(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigurationError(f"{where}: {path} must be a number, got {_tname(value)}")
        if not math.isfinite(value):
            raise ConfigurationError(f"{where}: {path} must be finite, got {value}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigurationError(f"{where}: {path} must be a string, got {_tname(value)}")
        return value
    raise TypeError(f"config field {path}: unsupported type {hint!r}")


def file_fields(cls: Any) -> list[dataclasses.Field[Any]]:
    """The fields of the dataclass (or dataclass instance) ``cls`` that the file holds."""
    return [f for f in dataclasses.fields(cls) if f.metadata.get("file", True)]


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _tname(value: Any) -> str:
    return {list: "an array", dict: "a table", str: "a string", bool: "a boolean"}.get(
        type(value), f"{type(value).__name__} {value!r}"
    )


def dump(obj: Any) -> str:
    """The TOML text of a dataclass tree, with each field's doc as a comment above it."""
    out: list[str] = []
    _dump_table(obj, "", out, array=False)
    return "\n".join(out).strip() + "\n"


def _dump_table(obj: Any, path: str, out: list[str], *, array: bool) -> None:
    if path:
        out.append("")
        out.append(f"[[{path}]]" if array else f"[{path}]")
    nested: list[tuple[dataclasses.Field[Any], Any]] = []
    for f in file_fields(obj):
        value = getattr(obj, f.name)
        if value is None:  # a table the object does not have
            continue
        if dataclasses.is_dataclass(value) or _is_table_array(value):
            nested.append((f, value))
            continue
        if "doc" in f.metadata:
            out.append(f"# {f.metadata['doc']}")
        out.append(f"{f.name} = {_scalar(value)}")
    for f, value in nested:
        child = _join(path, f.name)
        if "doc" in f.metadata:
            out.append("")
            out.append(f"# {f.metadata['doc']}")
        if dataclasses.is_dataclass(value):
            _dump_table(value, child, out, array=False)
        else:
            for item in value:
                _dump_table(item, child, out, array=True)


def _is_table_array(value: Any) -> bool:
    return isinstance(value, tuple) and bool(value) and all(dataclasses.is_dataclass(v) for v in value)


def _scalar(value: Any) -> str:
    if isinstance(value, bool | int | float | str | tuple):
        return spell(value)
    raise TypeError(f"cannot write {value!r} to TOML")
