"""One verdict for every command: the same bad address gives the same exit status and one line
from ``gazeloop run`` and ``gazeloop conformance`` (the table in ``runtime.exit_status``)."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from runtime.cli import main
from runtime.config import dump_rig, mock_rig
from runtime.exit_status import EXIT_BAD_INPUT, EXIT_FAILED


def _closed_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])  # nothing listens there once the socket is closed


def _addresses(tmp_path: Path) -> list[tuple[str, int]]:
    regular = tmp_path / "not-a-port"
    regular.write_text("")
    return [
        ("serial:///dev/null", EXIT_BAD_INPUT),  # a character device, but no terminal
        (f"serial://{regular}", EXIT_BAD_INPUT),
        (f"serial://{tmp_path}", EXIT_BAD_INPUT),  # a directory
        ("bogus://x", EXIT_BAD_INPUT),
        ("usb://zz", EXIT_BAD_INPUT),
        ("serial:///dev/ttyGAZELOOP-missing", EXIT_FAILED),  # well-formed, nothing plugged in
        (f"serial://socket://127.0.0.1:{_closed_tcp_port()}", EXIT_FAILED),
        ("usb://1209:0bad", EXIT_FAILED),  # no such USB device on this machine
    ]


def _rig_with_board(tmp_path: Path, board: str) -> Path:
    text = dump_rig(mock_rig()).replace('board = "sim://board/left"', f'board = "{board}"')
    text = text.replace('clock = "virtual"', 'clock = "realtime"')
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def _one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_run_and_conformance_agree_on_every_bad_address(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for address, expected in _addresses(tmp_path):
        assert main(["conformance", address]) == expected, address
        assert address.partition("?")[0] in _one_line(capsys.readouterr().err)
        rig = _rig_with_board(tmp_path, address)
        assert main(["run", str(rig), "--duration", "0.1"]) == expected, address
        assert address.partition("?")[0] in _one_line(capsys.readouterr().err)


def test_run_json_prints_one_object_even_when_it_cannot_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    rig = _rig_with_board(tmp_path, "serial:///dev/ttyGAZELOOP-missing")
    assert main(["run", str(rig), "--json"]) == EXIT_FAILED
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["ok"] is False and "no such port" in summary["error"]
    assert summary["interrupted"] is None
    _one_line(err)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run", "--mock", "--duration", "nan"], "not a finite number"),
        (["run", "--mock", "--duration", "inf"], "not a finite number"),
        (["run", "--mock", "--duration", "1e300"], "at most"),
        (["run", "--mock", "--duration", "0"], "positive"),
        (["run", "--mock", "--seed", "-1"], ">= 0"),
        (["conformance", "serial:///dev/null", "--duration", "inf"], "not a finite number"),
        (["conformance", "serial:///dev/null", "--junit", "{tmp}"], "is a directory"),
        (["conformance", "serial:///dev/null", "--junit", "{tmp}/no/such/folder.xml"], "no folder"),
        (["conformance", "can://virtual/x?node=1", "--period", "nan"], "not a finite number"),
        (["conformance", "can://virtual/x?node=1", "--junit", "{tmp}"], "is a directory"),
        (["protocol", "c-header", "-o", "{tmp}"], "is a directory"),
        (["report", "accuracy", "--seeds", "100000"], "<= 1000"),
        (["next-view", "--mock", "--grid-deg", "0.001"], "candidate poses"),
        (["calibrate", "pivot", "--mock", "-o", "{tmp}"], "is a directory"),
    ],
)
def test_bad_arguments_are_refused_before_any_work(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        status = main(argv)
    except SystemExit as exit_:  # argparse's refusal
        status = exit_.code
    assert status == EXIT_BAD_INPUT
    line = _one_line(capsys.readouterr().err)
    assert message in line, line
