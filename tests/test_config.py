"""Rig files: parsed once, validated, errors that name the file, line, key and the fix.

One validation path: what ``gazeloop config RIG`` accepts ``gazeloop run RIG`` can start, and
what it refuses ``run`` refuses with the same line, the command line's overrides included.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tomllib
import typing
from pathlib import Path

import pytest

from drivers import registry
from drivers.errors import BackendUnavailableError, ConfigurationError
from runtime.cli import main
from runtime.config import RigConfig, dump_rig, load_rig, mock_rig, parse_rig, with_overrides
from runtime.config_schema import file_fields
from sim_backends.settings import NoiseSettings, SimSettings

LAB_RIG = Path(__file__).resolve().parents[1] / "examples" / "lab-rig.toml"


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
        ("rate_hz = 1000.0", "rate_hz = 0.0", r"loop.rate_hz = 0.0: must lie in 1\.\.20000"),
        ('overrun = "skip"', 'overrun = "later"', "choose one of 'skip', 'catch_up'"),
        ("base_position_m = [-0.05, 0.0, 0.0]", "base_position_m = [1.0]", "must have 3 elements"),
        ("min_rad = -0.5", "min_rad = 0.7", r"view\[0\].pan.max_rad = 0.5: must be above min_rad = 0.7"),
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
    with pytest.raises(ConfigurationError, match=r"^<config>: view: must have 2 entries, this one has 1$"):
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
    with pytest.raises(ConfigurationError, match=r'^sim\.scenario = "teleport": unknown scenario'):
        with_overrides(mock_rig(), scenario="teleport")


# ---- every number has a documented range ------------------------------------------------------


def _settings_classes(cls: type, seen: set[type]) -> set[type]:
    """``cls`` and every settings dataclass it nests, however deep."""
    seen.add(cls)
    for hint in typing.get_type_hints(cls).values():
        for inner in (hint, *typing.get_args(hint)):
            if dataclasses.is_dataclass(inner) and inner not in seen:
                _settings_classes(inner, seen)  # type: ignore[arg-type]
    return seen


def _is_number(hint: object) -> bool:
    return hint in (int, float) or any(a in (int, float) for a in typing.get_args(hint))


def test_every_number_of_the_rig_file_has_a_range_its_comment_states() -> None:
    classes = _settings_classes(SimSettings, _settings_classes(RigConfig, set()))  # [sim]: the simulator's
    assert len(classes) >= 19
    numbers = 0
    for cls in classes:
        hints = typing.get_type_hints(cls)
        for f in file_fields(cls):
            if not _is_number(hints[f.name]):
                assert "range" not in f.metadata, f"{cls.__name__}.{f.name}"
                continue
            numbers += 1
            lo, hi = f.metadata.get("range", (None, None))
            assert lo is not None and lo <= hi, f"{cls.__name__}.{f.name} has no range"
            assert ".." in f.metadata["doc"], f"{cls.__name__}.{f.name}: its doc does not state the range"
            default = f.default if f.default is not dataclasses.MISSING else None
            values = default if isinstance(default, tuple) else (default,)
            assert all(lo <= v <= hi for v in values if v is not None), f"{cls.__name__}.{f.name} default"
    assert numbers > 90


def test_the_upper_bounds_of_the_costly_knobs_still_run_a_short_run(capsys) -> None:
    """``[sim.heads] substeps = 1e9`` hung a 0.5 s run; at the largest values allowed it finishes."""
    text = _mock_text_with("substeps = 1", "substeps = 64")
    text = text.replace("random_walk_components = 2", "random_walk_components = 64")
    text = text.replace('scenario = "circular"', 'scenario = "random_walk"')
    text = text.replace("history_s = 0.1", "history_s = 2.0")
    rig = parse_rig(text)
    assert rig.sim.heads.substeps == 64
    from runtime.session import RunOptions, run_rig

    result = run_rig(rig, RunOptions(duration_s=0.1))
    assert result.summary["cycles"] == 100


# ---- one validation path: config, run and the overrides refuse alike -----------------------------


def _line(text: str, needle: str, occurrence: int = 0) -> int:
    """The 1-based line of the ``occurrence``-th line of ``text`` that starts with ``needle``."""
    return [i for i, s in enumerate(text.splitlines(), 1) if s.startswith(needle)][occurrence]


def _edit(text: str, needle: str, new: str, occurrence: int = 0) -> str:
    """``text`` with its ``occurrence``-th line that starts with ``needle`` replaced by ``new``."""
    lines = text.splitlines()
    lines[_line(text, needle, occurrence) - 1] = new
    return "\n".join(lines) + "\n"


MOCK = dump_rig(mock_rig())
LAB = LAB_RIG.read_text(encoding="utf-8")
LAB_ONE_BUS = _edit(LAB, "head = ", 'head = "can://socketcan/can0"', 1)

# name -> (rig text, the needle of the line the error names, its occurrence, the error after "file:line: ")
BAD_RIGS: dict[str, tuple[str, str, int, str]] = {
    "node id 0": (
        _edit(LAB, "node_id = ", "node_id = 0"),
        "node_id = ",
        0,
        "view[0].pan.drive.node_id = 0: must lie in 1..127",
    ),
    "node id 200": (
        _edit(LAB, "node_id = ", "node_id = 200", 3),
        "node_id = ",
        3,
        "view[1].tilt.drive.node_id = 200: must lie in 1..127",
    ),
    "counts per rev 0": (
        _edit(LAB, "counts_per_rev = ", "counts_per_rev = 0", 1),
        "counts_per_rev = ",
        1,
        "view[0].tilt.drive.counts_per_rev = 0: must lie in 1..2147483647",
    ),
    "gear ratio 0": (
        _edit(LAB, "gear_ratio = ", "gear_ratio = 0.0"),
        "gear_ratio = ",
        0,
        "view[0].pan.drive.gear_ratio = 0.0: must lie in 0.001..10000",
    ),
    "heartbeat 0": (
        _edit(LAB, "heartbeat_producer_ms = ", "heartbeat_producer_ms = 0"),
        "heartbeat_producer_ms = ",
        0,
        "can.heartbeat_producer_ms = 0: must lie in 1..65535",
    ),
    "bus load -1": (
        _edit(LAB, "max_bus_load = ", "max_bus_load = -1.0"),
        "max_bus_load = ",
        0,
        "can.max_bus_load = -1.0: must lie in 0.01..1",
    ),
    "one node id twice on one bus": (
        _edit(LAB_ONE_BUS, "node_id = ", "node_id = 1", 2),
        "node_id = ",
        2,
        "view[1].pan.drive.node_id = 1: view[0].pan.drive.node_id has it too, on the bus socketcan/can0",
    ),
    "two heads of 1 kHz on one bus": (
        LAB_ONE_BUS,
        "head = ",
        1,
        'view[1].head = "can://socketcan/can0": worst-case CAN bus load 97.8% of 1000 kbit/s',
    ),
    "one bus with two bit rates": (
        _edit(LAB_ONE_BUS, "head = ", 'head = "can://socketcan/can0?bitrate=500000"', 1),
        "head = ",
        1,
        'view[1].head = "can://socketcan/can0?bitrate=500000": names the bus of view[0].head'
        " (socketcan/can0) with other options",
    ),
    "drive slower than its axis": (
        _edit(LAB, "max_velocity_rad_s = 10.0", "max_velocity_rad_s = 5.0"),
        "max_velocity_rad_s = 5.0",
        0,
        "view[0].pan.drive.max_velocity_rad_s = 5.0: below view[0].pan.max_velocity_rad_s = 6:"
        " the drive would lag setpoints the runtime considers feasible",
    ),
    "a period the drives cannot take": (
        _edit(LAB, "rate_hz = ", "rate_hz = 3000.0"),
        "rate_hz = ",
        0,
        "loop.rate_hz = 3000.0: the loop period 0.333333 ms cannot be written as the drives'",
    ),
    "unknown scheme": (
        _edit(MOCK, "board = ", 'board = "warp://board/left"'),
        "board = ",
        0,
        "view[0].board = \"warp://board/left\": no vision board backend for 'warp://board/left':"
        " unknown scheme 'warp' (known: opencv://, replay://, serial://, sim://, sim+pty://, usb://)",
    ),
    "a baud that is no number": (
        _edit(LAB, "board = ", 'board = "serial:///dev/x?baud=abc"'),
        "board = ",
        0,
        "view[0].board = \"serial:///dev/x?baud=abc\": baud must be an integer, got 'abc'",
    ),
    "an option no one takes": (
        _edit(LAB, "board = ", 'board = "serial:///dev/x?bogus=1"'),
        "board = ",
        0,
        'view[0].board = "serial:///dev/x?bogus=1": unknown option bogus'
        " (known: baud, dilation, mode, rate, reply_timeout, threshold, windows)",
    ),
    "a usb board with a baud": (
        _edit(LAB, "board = ", 'board = "usb://1209:c0de?baud=9600"', 1),
        "board = ",
        1,
        'view[1].board = "usb://1209:c0de?baud=9600": unknown option baud',
    ),
    "a board option out of range": (
        _edit(LAB, "board = ", 'board = "serial:///dev/x?threshold=300"'),
        "board = ",
        0,
        'view[0].board = "serial:///dev/x?threshold=300": threshold=300 is outside 0..255',
    ),
    "a CAN bit rate that is no number": (
        _edit(LAB, "head = ", 'head = "can://slcan//dev/ttyACM1?bitrate=x"'),
        "head = ",
        0,
        "view[0].head = \"can://slcan//dev/ttyACM1?bitrate=x\": bitrate must be an integer, got 'x'",
    ),
    "a CAN option the interface does not take": (
        _edit(LAB, "head = ", 'head = "can://socketcan/can0?bogus=1"'),
        "head = ",
        0,
        'view[0].head = "can://socketcan/can0?bogus=1": python-can\'s socketcan interface takes no option'
        " 'bogus'",
    ),
    "an unknown CAN interface": (
        _edit(LAB, "head = ", 'head = "can://sockcan/can0"'),
        "head = ",
        0,
        "view[0].head = \"can://sockcan/can0\": unknown CAN interface 'sockcan'",
    ),
    "sim options": (
        _edit(MOCK, "board = ", 'board = "sim://board/left?fps=10"'),
        "board = ",
        0,
        'view[0].board = "sim://board/left?fps=10": sim:// addresses take no options',
    ),
    "a sim device of another view": (
        _edit(MOCK, "head = ", 'head = "sim://head/right"'),
        "head = ",
        0,
        "view[0].head = \"sim://head/right\": names view 'right' but is configured for 'left'",
    ),
    "sim+pty on the virtual clock": (
        _edit(MOCK, "board = ", 'board = "sim+pty://board/left"'),
        "board = ",
        0,
        'view[0].board = "sim+pty://board/left": the simulated firmware streams its frames in real time:'
        " run this rig with --clock realtime",
    ),
    "sim+pty with settings the firmware cannot take": (
        _edit(
            _edit(
                _edit(MOCK, "board = ", 'board = "sim+pty://board/left"'), "clock = ", 'clock = "realtime"'
            ),
            "drop_prob = ",
            "drop_prob = 0.5",
        ),
        "board = ",
        0,
        'view[0].board = "sim+pty://board/left": left: sim+pty boards take only [sim] scenario',
    ),
    "sim+can on the virtual clock": (
        _edit(MOCK, "head = ", 'head = "sim+can://head/left"'),
        "head = ",
        0,
        'view[0].head = "sim+can://head/left": simulated CAN drives send their heartbeats in real time:'
        " run this rig with --clock realtime",
    ),
    "can on the virtual clock": (
        _edit(LAB, "clock = ", 'clock = "virtual"'),
        "board = ",
        0,
        'view[0].board = "serial:///dev/ttyACM0": a CPV board streams its frames in real time:'
        " run this rig with --clock realtime",
    ),
    "a camera on the virtual clock": (
        _edit(MOCK, "board = ", 'board = "opencv://0"'),
        "board = ",
        0,
        'view[0].board = "opencv://0": a camera or video delivers its frames in real time:'
        " run this rig with --clock realtime",
    ),
    "substeps 1e9": (
        _edit(MOCK, "substeps = ", "substeps = 1000000000"),
        "substeps = ",
        0,
        "sim.heads.substeps = 1000000000: must lie in 1..64",
    ),
    "a sensor too large": (
        _edit(MOCK, "width = ", "width = 100000"),
        "width = ",
        0,
        "view[0].camera.width = 100000: must lie in 1..4096",
    ),
}


def _error_of(text: str, tmp_path: Path) -> tuple[Path, str]:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigurationError) as info:
        load_rig(path)
    return path, str(info.value)


@pytest.mark.parametrize("case", sorted(BAD_RIGS))
def test_a_bad_rig_is_refused_at_load_naming_file_line_and_key(case: str, tmp_path: Path) -> None:
    text, needle, occurrence, error = BAD_RIGS[case]
    path, message = _error_of(text, tmp_path)
    assert message.startswith(f"{path}:{_line(text, needle, occurrence)}: {error}"), message
    assert "\n" not in message


def test_can_heads_on_the_virtual_clock_are_refused_too(tmp_path: Path) -> None:
    text = _edit(
        _edit(_edit(LAB, "clock = ", 'clock = "virtual"'), "board = ", 'board = "sim://board/left"'),
        "board = ",
        'board = "sim://board/right"',
        1,
    )
    path, message = _error_of(text, tmp_path)
    assert message == (
        f'{path}:{_line(text, "head = ")}: view[0].head = "can://socketcan/can0": CAN drives keep their'
        " heartbeats and watchdogs in real time: run this rig with --clock realtime"
    )


def _cli_error(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    status = main(list(argv))
    captured = capsys.readouterr()
    assert captured.out == ""
    return status, captured.err


@pytest.mark.parametrize("case", sorted(BAD_RIGS))
def test_config_and_run_refuse_a_bad_rig_alike(case: str, tmp_path: Path, capsys) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(BAD_RIGS[case][0])
    config = _cli_error(capsys, "config", str(path))
    run = _cli_error(capsys, "run", str(path), "--duration", "0.5")
    assert config == run
    status, err = config
    assert status == 2 and err.startswith(f"gazeloop: error: {path}:") and err.count("\n") == 1


def _hostile_files(tmp_path: Path) -> dict[str, tuple[str, str]]:
    """name -> (a rig path, what its error says)."""
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    huge = tmp_path / "huge.toml"
    with huge.open("wb") as f:
        f.truncate(64 << 20)
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    keys = tmp_path / "keys.toml"
    keys.write_text("a" + ".a" * 100_000 + " = 1\n")
    calibrated = tmp_path / "calibrated.toml"
    calibrated.write_text(MOCK.replace('calibration = ""', 'calibration = "cal.json"', 1))
    (tmp_path / "cal.json").write_text('{"a": ' * 100_000)
    views = tmp_path / "views.toml"
    views.write_text(
        "".join(f'[[view]]\nname = "v{i}"\nboard = "x://"\nhead = "x://"\n' for i in range(10_000))
    )
    piped = tmp_path / "piped.toml"
    piped.write_text(MOCK.replace('calibration = ""', 'calibration = "cal.fifo"', 1))
    os.mkfifo(tmp_path / "cal.fifo")
    return {
        "a FIFO": (str(fifo), f"{fifo}: a FIFO, not a rig file (only a regular file is read)"),
        "a device": (
            "/dev/zero",
            "/dev/zero: a character device, not a rig file (only a regular file is read)",
        ),
        "a huge file": (str(huge), f"{huge}: larger than 1 MiB, too large for a rig file"),
        "deep arrays": (str(deep), f"{deep}: not valid TOML: nested deeper than 32 levels"),
        "a long key": (str(keys), f"{keys}: not valid TOML: a key of more than 4 parts"),
        "many views": (str(views), f"{views}: view: must have 2 entries, this one has 10000"),
        "deep calibration JSON": (
            str(calibrated),
            f"{calibrated}: {tmp_path / 'cal.json'}: not a calibration file"
            " (JSON nested deeper than 32 levels)",
        ),
        "a calibration FIFO": (
            str(piped),
            f"{piped}: {tmp_path / 'cal.fifo'}: a FIFO, not a calibration file (only a regular file is read)",
        ),
    }


def test_hostile_rig_files_are_one_line_for_config_and_run(tmp_path: Path, capsys) -> None:
    for name, (path, error) in _hostile_files(tmp_path).items():
        for command in (["config", path], ["run", path, "--duration", "0.5"]):
            assert _cli_error(capsys, *command) == (2, f"gazeloop: error: {error}\n"), name


@pytest.mark.parametrize(
    ("rig", "board", "message"),
    [
        (LAB, "serial:///dev/ttyACM0", "a CPV board streams its frames in real time"),
        (_edit(MOCK, "clock = ", 'clock = "realtime"'), "sim+pty://board/left", "the simulated firmware"),
    ],
)
def test_clock_override_is_refused_with_the_line_the_file_would_give(
    rig: str, board: str, message: str, tmp_path: Path, capsys
) -> None:
    """``--clock virtual`` on a rig that needs the real-time clock: the same line as a rig file
    saying ``clock = "virtual"``."""
    rig = _edit(rig, "board = ", f'board = "{board}"')
    path = tmp_path / "realtime.toml"
    path.write_text(rig)
    status, override = _cli_error(capsys, "run", str(path), "--clock", "virtual", "--duration", "0.5")
    assert status == 2 and message in override
    path.write_text(_edit(rig, "clock = ", 'clock = "virtual"'))
    assert _cli_error(capsys, "config", str(path)) == (2, override)
    assert _cli_error(capsys, "run", str(path), "--duration", "0.5") == (2, override)


def test_scenario_override_names_the_line_of_the_rig_file(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(MOCK)
    with pytest.raises(ConfigurationError) as info:
        with_overrides(load_rig(path), scenario="teleport")
    assert str(info.value).startswith(
        f'{path}:{_line(MOCK, "scenario = ")}: sim.scenario = "teleport": unknown scenario (valid: static,'
    )


def test_a_rig_built_in_code_is_checked_as_a_loaded_one() -> None:
    rig = mock_rig()
    left, right = rig.view
    with pytest.raises(ConfigurationError, match=r'^view\[0\]\.board = "opencv://0": a camera or video'):
        dataclasses.replace(rig, view=(dataclasses.replace(left, board="opencv://0"), right))
    realtime = dataclasses.replace(rig, loop=dataclasses.replace(rig.loop, clock="realtime"))
    views = tuple(dataclasses.replace(v, head=f"sim+can://head/{v.name}") for v in rig.view)
    assert dataclasses.replace(realtime, view=views).view[0].head == "sim+can://head/left"


def test_every_example_rig_loads() -> None:
    rig = load_rig(LAB_RIG)
    assert rig.source is not None and rig == parse_rig(LAB)


# ---- the [sim] table belongs to the simulated backends ----------------------------------------


def test_a_rig_without_simulated_devices_loads_without_the_simulator() -> None:
    probe = (
        "import json, sys; from runtime.config import load_rig, dump_rig; rig = load_rig(sys.argv[1]);"
        " print(json.dumps([rig.sim is None, '[sim]' in dump_rig(rig).splitlines(), sorted(sys.modules)]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe, str(LAB_RIG)], capture_output=True, text=True, check=True
    )
    no_sim, dumped, modules = json.loads(out.stdout)
    assert no_sim and not dumped
    assert "runtime.config" in modules
    assert not [m for m in modules if m.split(".")[0] == "sim_backends"]


def test_a_rig_without_simulated_devices_dumps_and_reads_back_equal() -> None:
    rig = load_rig(LAB_RIG)
    assert parse_rig(dump_rig(rig)) == rig


def test_a_sim_table_beside_real_devices_is_checked_and_kept() -> None:
    with_sim = LAB + '\n[sim]\nscenario = "circular"\n'
    assert parse_rig(with_sim).sim == SimSettings(scenario="circular")
    bad = LAB + '\n[sim]\nscenario = "teleport"\n'
    with pytest.raises(
        ConfigurationError, match=rf'^lab.toml:{_line(bad, "scenario = ")}: sim.scenario = "teleport"'
    ):
        parse_rig(bad, "lab.toml")


def test_a_simulated_device_brings_the_sim_defaults() -> None:
    lab = load_rig(LAB_RIG)
    views = tuple(
        dataclasses.replace(v, board=f"sim://board/{v.name}", head=f"sim://head/{v.name}") for v in lab.view
    )
    assert dataclasses.replace(lab, view=views).sim == SimSettings()


def test_the_sim_table_must_be_the_class_its_devices_read() -> None:
    with pytest.raises(
        ConfigurationError, match=r"^sim: must be a SimSettings: the table the rig's simulated"
    ):
        dataclasses.replace(mock_rig(), sim=NoiseSettings())


def test_a_scenario_needs_a_simulated_device() -> None:
    with pytest.raises(
        ConfigurationError, match=r"sim.scenario = \"static\": the rig has no simulated device"
    ):
        with_overrides(load_rig(LAB_RIG), scenario="static")


def _sim_reading(monkeypatch: pytest.MonkeyPatch, backends: dict, sim_settings_class: str) -> None:
    """The built-in sim:// backend of ``backends`` (``registry.BOARDS`` or ``HEADS``) reading [sim] as
    ``sim_settings_class``, for the test."""
    spec = dataclasses.replace(backends["sim"], sim_settings_class=sim_settings_class)
    monkeypatch.setitem(backends, "sim", spec)


def test_simulated_backends_that_read_sim_as_different_classes_are_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _sim_reading(monkeypatch, registry.BOARDS, "sim_backends.settings:NoiseSettings")
    with pytest.raises(
        ConfigurationError,
        match=rf"^lab.toml:{_line(MOCK, '[sim]')}: sim: the rig's simulated backends read it as different",
    ):
        parse_rig(MOCK, "lab.toml")


def test_a_sim_class_that_cannot_be_loaded_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    for backends in (registry.BOARDS, registry.HEADS):
        _sim_reading(monkeypatch, backends, "no_such_simulator.settings:Settings")
    with pytest.raises(
        BackendUnavailableError, match=r"'no_such_simulator.settings:Settings' cannot be loaded"
    ):
        mock_rig()
