"""Settings fields: a one-line doc, a range for every number, and errors that name the field.

The settings dataclasses (the rig file's tables: ``runtime.config``, ``drivers.cia402.settings``,
``sim_backends.settings``) declare each field's metadata with ``doc(text, lo, hi)``: the text
is the comment ``gazeloop config --mock`` writes above the key, and a number's closed range
``lo..hi`` (a range no lab needs to leave) is appended to it unless the text already says
``lo..hi``, so the comment always states it.
A tuple of numbers has the range per element; a tuple of tables may declare how many entries
it has.

They derive from ``Settings``, which validates on construction: every field within its range,
then the class's own rules between fields (``check``).  So a settings object is valid however
it was made, from a rig file, in code or by ``dataclasses.replace``.

A bad value raises ``FieldError``, a ``ConfigurationError`` that knows its key relative to the
object checked (``node_id``); the rig-file loader puts the table's path before it
(``view[0].pan.drive.node_id``) and finds the line.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Self

from drivers.errors import ConfigurationError

_NO_VALUE = object()


class FieldError(ConfigurationError):
    """A bad value of the settings field ``key``: ``key = value: rule`` (without a value ``key: rule``)."""

    def __init__(self, key: str, rule: str, value: Any = _NO_VALUE) -> None:
        self.key, self.rule, self.value = key, rule, value
        shown = "" if value is _NO_VALUE else f" = {spell(value)}"
        super().__init__(f"{key}{shown}: {rule}")

    def under(self, prefix: str) -> FieldError:
        """This error with ``prefix``, the path of the table holding the object checked, before its key."""
        if not prefix:
            return self
        key = f"{prefix}{self.key}" if self.key.startswith("[") else f"{prefix}.{self.key}"
        return FieldError(key, self.rule, self.value)


def spell(value: Any) -> str:
    """``value`` as a TOML file spells it: ``true``, ``"text"``, ``[1.0, 2.0]``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        # A JSON string is a TOML basic string, but for the characters TOML wants escaped and JSON
        # does not (DEL), and those JSON escapes as surrogate pairs (kept raw here).
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, tuple | list):
        return "[" + ", ".join(spell(v) for v in value) + "]"
    return repr(value)


def _bound(value: float) -> str:
    """A range's end as people write it: ``127``, ``1000000``, ``0.001``, ``1e-06``."""
    if isinstance(value, int) or (value.is_integer() and abs(value) < 1e15):
        return str(int(value))
    return f"{value:g}"


def range_text(lo: float, hi: float) -> str:
    """The range ``lo..hi`` as docs and errors state it: ``1..127``, ``0.001..1000000``."""
    return f"{_bound(lo)}..{_bound(hi)}"


def doc(
    text: str, lo: float | None = None, hi: float | None = None, *, entries: tuple[int, int] | None = None
) -> dict[str, Any]:
    """Field metadata: the one-line description and, for a number, its closed range ``lo..hi``,
    appended to the text unless the text states it already; for a tuple of tables, how many
    ``entries`` (least, most) it has."""
    metadata: dict[str, Any] = {"doc": text}
    if entries is not None:
        metadata["entries"] = entries
    if lo is not None and hi is not None:
        stated = range_text(lo, hi)
        metadata.update(doc=text if stated in text else f"{text} ({stated})", range=(lo, hi))
    return metadata


def field_error(f: dataclasses.Field[Any], value: Any) -> FieldError | None:
    """The ``FieldError`` of ``value`` for the field ``f``: outside its range, or with another
    number of entries than it declares; None if neither."""
    if "entries" in f.metadata:
        least, most = f.metadata["entries"]
        if not least <= len(value) <= most:
            wanted = str(least) if least == most else f"{least}..{most}"
            return FieldError(f.name, f"must have {wanted} entries, this one has {len(value)}")
    if "range" in f.metadata:
        lo, hi = f.metadata["range"]
        values = value if isinstance(value, tuple) else (value,)
        if not all(lo <= v <= hi for v in values):  # NaN compares false: refused too
            return FieldError(f.name, f"must lie in {range_text(lo, hi)}", value)
    return None


def check_ranges(obj: Any) -> None:
    """``FieldError`` for the first field of the dataclass ``obj`` outside what it declares."""
    for f in dataclasses.fields(obj):
        error = field_error(f, getattr(obj, f.name))
        if error is not None:
            raise error


class Settings:
    """Base of the settings dataclasses: ``validate()`` runs when one is constructed."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> Self:
        """Check every field's range, then ``check()``; raise ``FieldError`` for the first bad one."""
        check_ranges(self)
        self.check()
        return self

    def check(self) -> None:
        """The rules between fields, each a ``FieldError``; classes with such rules override this."""
