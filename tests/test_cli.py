"""The command line as a user meets it: summaries, JSON, determinism, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from runtime.cli import main
from runtime.config import dump_rig, mock_rig

KEYS = {
    "cycles",
    "missed_deadlines",
    "lateness_us",
    "compute_us",
    "realtime_factor",
    "position_rms_error_m",
    "position_rms_error_pct",
    "gaze_rms_error_px",
    "digest",
}


def _run_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    status = main(["run", "--mock", "--json", *args])
    out = capsys.readouterr().out
    summary = json.loads(out)  # exactly one JSON object, nothing else on stdout
    summary["_status"] = status
    return summary


def test_mock_run_json_has_the_documented_keys_and_tracks(capsys: pytest.CaptureFixture[str]) -> None:
    s = _run_json(capsys, "--duration", "2")
    assert s["_status"] == 0 and s["ok"]
    assert s.keys() >= KEYS
    assert s["cycles"] == 2000
    assert s["missed_deadlines"] == 0  # the virtual clock never misses
    for key in ("lateness_us", "compute_us"):
        assert set(s[key]) == {"p50", "p99", "max"}
    assert s["position_rms_error_pct"] <= 1.0
    assert s["gaze_rms_error_px"] < 5.0
    assert s["counters"]["tracking"]["estimates"] > 1900


def test_same_seed_same_digest_other_seed_other_digest(capsys: pytest.CaptureFixture[str]) -> None:
    a = _run_json(capsys, "--duration", "0.5", "--seed", "7")
    b = _run_json(capsys, "--duration", "0.5", "--seed", "7")
    c = _run_json(capsys, "--duration", "0.5", "--seed", "8")
    assert a["digest"] == b["digest"] != c["digest"]


def test_digest_is_the_same_in_two_separate_processes() -> None:
    cmd = [sys.executable, "-m", "runtime.cli", "run", "--mock", "--json", "--duration", "0.5", "--seed", "3"]
    digests = set()
    for _ in range(2):
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        digests.add(json.loads(out)["digest"])
    assert len(digests) == 1


@pytest.mark.parametrize("scenario", ["static", "linear", "circular", "lissajous", "random_walk"])
def test_every_scenario_tracks(capsys: pytest.CaptureFixture[str], scenario: str) -> None:
    s = _run_json(capsys, "--duration", "1", "--scenario", scenario)
    assert s["ok"] and s["scenario"] == scenario
    assert s["position_rms_error_pct"] <= 1.5


def test_human_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--mock", "--duration", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "missed deadlines  0" in out and "digest" in out


def test_config_mock_prints_a_rig_file_that_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "--mock"]) == 0
    rig = tmp_path / "rig.toml"
    rig.write_text(capsys.readouterr().out)
    assert main(["config", str(rig)]) == 0
    assert "ok" in capsys.readouterr().out
    assert main(["run", str(rig), "--duration", "0.2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"]


BAD_INPUTS = {
    "missing config": (["run", "/nonexistent/rig.toml"], "no such rig file"),
    "unknown scenario": (["run", "--mock", "--scenario", "teleport"], "scenario"),
    "bad duration": (["run", "--mock", "--duration", "-1"], "positive"),
    "negative seed": (["run", "--mock", "--seed", "-1"], "must be >= 0"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_one_line_and_non_zero(case: str) -> None:
    argv, expected = BAD_INPUTS[case]
    _assert_clean_failure(argv, expected)


def test_malformed_config_and_unknown_address(tmp_path: Path) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("[loop\nrate_hz =")
    _assert_clean_failure(["run", str(broken)], "not valid TOML")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text(dump_rig(mock_rig()).replace("sim://board/left", "warp://board/left"))
    _assert_clean_failure(["run", str(unknown)], "unknown scheme 'warp'")
    huge = tmp_path / "huge.toml"
    huge.write_text(dump_rig(mock_rig()).replace("width = 128", "width = 100000", 1))
    _assert_clean_failure(["run", str(huge)], "view[0].camera.width = 100000: must lie in 1..4096")
    wide = tmp_path / "wide.toml"
    wide.write_text(dump_rig(mock_rig()).replace("dilation_px = 3", "dilation_px = 100000"))
    _assert_clean_failure(["run", str(wide)], "sim.board.dilation_px = 100000: must lie in 0..32")
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(dump_rig(mock_rig()).replace("sim://board/left", "sim://toaster/left"))
    _assert_clean_failure(["run", str(wrong)], "sim://toaster/left")


def _assert_clean_failure(argv: list[str], expected: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "runtime.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("gazeloop")]
    assert any(expected in line for line in lines), proc.stderr


def test_protocol_c_header_is_the_generated_header(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from firmware_protocol.c_header import generate

    assert main(["protocol", "c-header"]) == 0
    assert capsys.readouterr().out == generate()
    out = tmp_path / "gazeloop_protocol.h"
    assert main(["protocol", "c-header", "-o", str(out)]) == 0
    assert out.read_text() == generate()


def test_devices_lists_what_it_sees(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["devices", "--no-probe"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("KIND") or out.startswith("no serial ports")


def test_sim_cpv_pty_prints_its_device_and_answers_a_handshake() -> None:
    import serial

    import firmware_protocol as fp
    from sim_backends.links.pty_server import spawn_device_process

    argv = [sys.executable, "-m", "runtime.cli", "sim", "cpv", "--pty", "seed=1"]
    with spawn_device_process(argv) as device:
        port = serial.serial_for_url(device.path, timeout=2.0)
        try:
            hello = fp.message("HELLO", seq=1, protocol_major=1, protocol_minor=0, host_time_us=0)
            port.write(fp.encode(hello))
            decoder = fp.StreamDecoder()
            answers: list = []
            while not answers and (chunk := port.read(64)):
                answers = decoder.feed(chunk)
        finally:
            port.close()
    assert answers and answers[0].name == "CAPABILITIES"
