"""runtime.text_file: user-named files are read only when regular and small, and TOML and JSON
nested too deeply (or, TOML, with keys of too many parts) are refused before a parser sees them."""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.errors import ConfigurationError
from runtime.text_file import (
    MAX_KEY_PARTS,
    MAX_NESTING,
    MAX_TEXT_BYTES,
    parse_json,
    parse_toml,
    read_text_file,
)


def _refused(path: str | Path, match: str) -> str:
    with pytest.raises(ConfigurationError, match=match) as info:
        read_text_file(path, "rig")
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    return message


def test_a_regular_file_is_read_as_utf8(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_bytes('name = "gaze \u00e9"\r\n'.encode())
    assert read_text_file(path, "rig") == 'name = "gaze \u00e9"\r\n'


def test_a_fifo_is_refused_without_waiting_for_a_writer(tmp_path: Path) -> None:
    fifo = tmp_path / "rig.toml"
    os.mkfifo(fifo)
    _refused(fifo, "a FIFO, not a rig file")


def test_devices_and_directories_are_refused(tmp_path: Path) -> None:
    _refused("/dev/zero", "a character device, not a rig file")
    _refused(tmp_path, "a directory, not a rig file")


def test_stdin_as_a_pipe_is_refused(tmp_path: Path) -> None:
    read_end, write_end = os.pipe()
    try:
        _refused(f"/proc/self/fd/{read_end}", "a FIFO, not a rig file")
    finally:
        os.close(read_end)
        os.close(write_end)


def test_a_file_over_the_cap_is_refused_unread(tmp_path: Path) -> None:
    path = tmp_path / "huge.toml"
    with path.open("wb") as f:
        f.truncate(2 * MAX_TEXT_BYTES)  # sparse: nothing is written, the size is there
    _refused(path, "larger than 1 MiB, too large for a rig file")
    exact = tmp_path / "exact.toml"
    exact.write_bytes(b"#" * MAX_TEXT_BYTES)
    assert len(read_text_file(exact, "rig")) == MAX_TEXT_BYTES


def test_a_path_with_a_newline_is_quoted_so_the_message_stays_one_line(tmp_path: Path) -> None:
    path = tmp_path / "two\nlines.toml"
    with pytest.raises(ConfigurationError) as info:
        read_text_file(path, "rig")
    assert str(info.value) == f"{str(path)!r}: no such rig file"


def test_missing_unreadable_and_non_utf8_files(tmp_path: Path) -> None:
    _refused(tmp_path / "absent.toml", "no such rig file$")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    _refused(binary, r"cannot read rig file \(not UTF-8")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("x = " + "[" * 100_000 + "]" * 100_000, "nested deeper than 32 levels"),
        ("x = " + "[\n" * 40_000 + "]\n" * 40_000, "nested deeper than 32 levels"),
        ("x = " + "{a = " * 5_000 + "1" + "}" * 5_000, "nested deeper than 32 levels"),
        ("x = " + "[" * 100_000, "nested deeper than 32 levels"),  # never closed
        ("a" + ".a" * 100_000 + " = 1", "a key of more than 4 parts"),
        ("[" + ".".join(["t"] * 50) + "]", "a key of more than 4 parts"),
        ('a."b".c . d.e = 1', "a key of more than 4 parts"),
        ("x = " + "1" * 5_000, "Exceeds the limit"),  # an integer Python will not convert
        ("[loop\nrate_hz = ", r"not valid TOML: .*line 1"),
    ],
)
def test_hostile_toml_is_one_line(text: str, match: str) -> None:
    with pytest.raises(ConfigurationError, match=match) as info:
        parse_toml(text, "rig.toml")
    message = str(info.value)
    assert message.startswith("rig.toml: not valid TOML: ") and "\n" not in message


def test_brackets_dots_and_quotes_inside_strings_and_comments_are_not_structure() -> None:
    text = (
        'a = "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[ \\" a.b.c.d.e.f"\n'
        "b = '{{{{{{{{{{{{{{{{{{{{{{{{{{{{{{{{{{{{{{ x.y.z.w.v.u'\n"
        'c = """\n' + "[" * 40 + '\n"" a.b.c.d.e.f\n"""\n'
        "d = '''\n" + "{" * 40 + "\n'''\n"
        "# " + "[" * 40 + " k.k.k.k.k.k\n"
        "e = [1.5, 2.25e-3, 1979-05-27T07:32:00.999]\n"
        '"f.g.h.i.j.k" = 1\n'
    )
    assert parse_toml(text, "rig.toml") == tomllib.loads(text)


def test_the_limits_themselves_are_accepted() -> None:
    deepest = "x = " + "[" * MAX_NESTING + "]" * MAX_NESTING
    assert parse_toml(deepest, "rig.toml") == tomllib.loads(deepest)
    longest = ".".join(["k"] * MAX_KEY_PARTS) + " = 1"
    assert parse_toml(longest, "rig.toml") == tomllib.loads(longest)


# TOML strings written as JSON strings: valid but for surrogates and DEL, which TOML wants escaped.
toml_text = st.text(
    st.characters(blacklist_categories=("Cs",), blacklist_characters="\x7f") | st.sampled_from("[]{}.#'\"\\"),
    max_size=8,
)
toml_values = st.recursive(
    st.integers(-1000, 1000) | st.floats(allow_nan=False, allow_infinity=False) | toml_text,
    lambda inner: (
        st.lists(inner, max_size=3)
        | st.dictionaries(st.from_regex(r"[a-z]{1,4}", fullmatch=True), inner, max_size=3)
    ),
    max_leaves=12,
)


def _toml(value: object) -> str:
    """``value`` as a TOML inline value."""
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"
    return json.dumps(value, ensure_ascii=False)


@given(toml_values)
def test_any_shallow_toml_value_parses_as_tomllib_parses_it(value: object) -> None:
    text = f"x = {_toml(value)}\n"
    assert parse_toml(text, "rig.toml") == tomllib.loads(text)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[" * 100_000 + "]" * 100_000, r"not a calibration file \(JSON nested deeper than 32 levels\)"),
        ('{"a": ' * 100_000, r"not a calibration file \(JSON nested deeper than 32 levels\)"),
        ('{"a": ' + "[" * 900 + "]" * 900 + "}", r"JSON nested deeper than 32 levels"),  # below json's limit
        ("1" * 5_000, r"not a calibration file \(Exceeds the limit"),
        ('{"a": }', r"not a calibration file \(invalid JSON at line 1 column 7\)"),
    ],
)
def test_hostile_json_is_one_line(text: str, match: str) -> None:
    with pytest.raises(ConfigurationError, match=match) as info:
        parse_json(text, "cal.json", "calibration")
    message = str(info.value)
    assert message.startswith("cal.json: ") and "\n" not in message


def test_brackets_in_json_strings_are_not_structure() -> None:
    text = json.dumps({"a": "[" * 100 + '\\"{' * 50, "b": [[1, 2], [3]]})
    assert parse_json(text, "cal.json", "calibration") == json.loads(text)
