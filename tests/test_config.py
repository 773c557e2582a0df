"""Rig files: parsed once, validated, errors that name the file, line, key and the fix."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from drivers.errors import ConfigurationError
from runtime.config import dump_rig, load_rig, mock_rig, parse_rig, with_overrides


def test_mock_rig_dumps_to_a_rig_file_that_reads_back_equal() -> None:
    rig = mock_rig()
    text = dump_rig(rig)
    assert parse_rig(text) == rig
    assert "# focal length along u, px" in text  # the docs travel as comments
    assert all(v.board.startswith("sim://") for v in rig.view)


def test_load_rig_reads_a_file(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(dump_rig(mock_rig()))
    assert load_rig(path) == mock_rig()


def _mock_text_with(old: str, new: str) -> str:
    text = dump_rig(mock_rig())
    assert old in text
    return text.replace(old, new, 1)


def test_misspelt_key_names_file_line_and_nearest_valid_name() -> None:
    text = _mock_text_with("fx = 200.0", "fxx = 200.0")
    line = next(i for i, s in enumerate(text.splitlines(), 1) if s.startswith("fxx"))
    with pytest.raises(ConfigurationError) as err:
        parse_rig(text, "lab.toml")
    message = str(err.value)
    assert f"lab.toml:{line}:" in message
    assert "unknown key 'view[0].camera.fxx' (did you mean 'view[0].camera.fx'?)" in message
    assert "\n" not in message


def _line_of(text: str, needle: str, occurrence: int) -> int:
    lines = [i for i, s in enumerate(text.splitlines(), 1) if s.startswith(needle)]
    return lines[occurrence]


def test_errors_in_the_second_view_name_its_own_line() -> None:
    text = dump_rig(mock_rig())
    second_fx = _line_of(text, "fx = ", 1)
    lines = text.splitlines()
    lines[second_fx - 1] = 'fx = "wide"'
    with pytest.raises(
        ConfigurationError, match=rf"lab.toml:{second_fx}: view\[1\].camera.fx must be a number"
    ):
        parse_rig("\n".join(lines), "lab.toml")


def test_missing_key_points_at_its_table() -> None:
    text = dump_rig(mock_rig())
    second_view = _line_of(text, "[[view]]", 1)
    text = "\n".join(s for s in text.splitlines() if s != 'head = "sim://head/right"')
    with pytest.raises(ConfigurationError, match=rf"lab.toml:{second_view}: missing key 'view\[1\].head'"):
        parse_rig(text, "lab.toml")


def test_misspelt_table_is_rejected() -> None:
    text = _mock_text_with("[loop]", "[lop]")
    with pytest.raises(ConfigurationError, match=r"unknown key 'lop' \(did you mean 'loop'\?\)"):
        parse_rig(text, "lab.toml")


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("rate_hz = 1000.0", 'rate_hz = "fast"', "loop.rate_hz must be a number, got a string"),
        ("rate_hz = 1000.0", "rate_hz = 0.0", "must lie in 1 .. 20000"),
        ('overrun = "skip"', 'overrun = "later"', "choose one of 'skip', 'catch_up'"),
        ("base_position_m = [-0.05, 0.0, 0.0]", "base_position_m = [1.0]", "must have 3 elements"),
        ("min_rad = -0.5", "min_rad = 0.7", "must be below max_rad"),
        ("lock_memory = true", "lock_memory = 1", "must be true or false"),
    ],
)
def test_bad_values_are_one_line_errors(old: str, new: str, expected: str) -> None:
    with pytest.raises(ConfigurationError, match=expected) as err:
        parse_rig(_mock_text_with(old, new), "lab.toml")
    assert "\n" not in str(err.value)


def test_malformed_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="not valid TOML"):
        parse_rig("[loop\nrate_hz = ", "broken.toml")
    with pytest.raises(ConfigurationError, match="no such rig file"):
        load_rig(tmp_path / "absent.toml")


def test_a_rig_needs_two_views_with_distinct_names() -> None:
    table = tomllib.loads(dump_rig(mock_rig()))
    from runtime.config import RigConfig
    from runtime.config_schema import load

    one = dict(table, view=table["view"][:1])
    with pytest.raises(ConfigurationError, match="exactly two"):
        load(RigConfig, one)
    same = dict(table, view=[table["view"][0], table["view"][0]])
    with pytest.raises(ConfigurationError, match="share the name"):
        load(RigConfig, same)


def test_missing_required_key() -> None:
    text = _mock_text_with('head = "sim://head/left"', "")
    with pytest.raises(ConfigurationError, match=r"missing key 'view\[0\].head'"):
        parse_rig(text, "lab.toml")


def test_scenario_override_is_validated() -> None:
    assert with_overrides(mock_rig(), scenario="static").sim.scenario == "static"
    with pytest.raises(ConfigurationError, match="scenario"):
        with_overrides(mock_rig(), scenario="teleport")
