"""The fuzz campaign (benchmarks/fuzz.py) runs every target end to end, a few hundred inputs each.

The wire decoder and the slcan bus are held to zero escapes here; the other targets are checked
for the harness's mechanics (inputs fed and counted, escapes saved as reproducers that replay).
The campaign itself, at its full length, is run by hand.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import firmware_protocol as fp
from benchmarks import fuzz, fuzz_wire
from benchmarks.fuzz_common import Deadline

COUNTS = {"wire": 400, "slcan": 120, "rig": 40, "calibration": 60, "cia402": 200}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("fuzz")
    return fuzz.run_campaign(COUNTS, seed=7, out=out), out


def test_every_target_is_fed_and_counted(campaign: tuple[dict, Path]) -> None:
    report, _ = campaign
    results = report["results"]
    assert set(results) == {"wire", "slcan (pty)", "slcan (parse)", "rig", "calibration", "cia402"}
    assert results["wire"]["inputs"] == COUNTS["wire"]
    for mode in ("slcan (pty)", "slcan (parse)"):
        assert results[mode]["inputs"] == COUNTS["slcan"]
        assert results[mode]["intact_sent"] > 0  # markers went between the garbage and were counted
    assert results["rig"]["inputs"] == COUNTS["rig"] and results["rig"]["cli_runs"] > 0
    assert results["calibration"]["inputs"] == COUNTS["calibration"]
    assert results["cia402"]["inputs"] > COUNTS["cia402"]  # the exhaustive sweeps are counted too
    assert "intact recovered/sent" in fuzz.table(report)


def test_the_wire_decoder_has_no_escape_and_recovers_every_intact_frame(campaign: tuple[dict, Path]) -> None:
    wire = campaign[0]["results"]["wire"]
    assert wire["escapes"] == 0 and wire["hangs"] == 0, wire["escape_kinds"]
    assert wire["intact_sent"] > 0 and wire["intact_recovered"] == wire["intact_sent"]
    counters = wire["decoder_counters"]
    for name in (
        "crc_errors",
        "cobs_errors",
        "oversized",
        "truncated",
        "unknown_type",
        "bad_length",
        "bad_version",
    ):
        assert counters[name] > 0, name  # both kinds of mutation reached every check of the decoder


def test_the_slcan_bus_drops_every_malformed_line_and_delivers_every_frame_between(
    campaign: tuple[dict, Path],
) -> None:
    for mode in ("slcan (pty)", "slcan (parse)"):
        result = campaign[0]["results"][mode]
        assert result["escapes"] == 0 and result["hangs"] == 0 and result["wedges"] == 0, result[
            "escape_kinds"
        ]
        assert result["intact_recovered"] == result["intact_sent"]
        assert result["impossible_frames"] == 0  # garbage taken as a frame is at least a frame CAN carries


def test_rig_calibration_and_cia402_inputs_never_escape(campaign: tuple[dict, Path]) -> None:
    report, _ = campaign
    for target in ("rig", "calibration", "cia402"):
        result = report["results"][target]
        assert result["escapes"] == 0 and result["hangs"] == 0, (target, result["escape_kinds"])


def test_every_escape_found_is_saved_with_what_replays_it(campaign: tuple[dict, Path]) -> None:
    report, out = campaign
    for result in report["results"].values():
        for kind in result["escape_kinds"]:
            for reproducer in kind["variants"].values():
                path = Path(reproducer)
                meta = json.loads(path.with_name(path.name.split(".")[0] + ".meta.json").read_text())
                assert path.is_file() and out in path.resolve().parents and "replay" in meta


def test_an_escape_is_recorded_saved_and_replayed_until_it_is_fixed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real = fp.StreamDecoder.feed_events

    def broken(self: fp.StreamDecoder, data: bytes) -> list:
        if b"\x00\x00" in data:  # a flush, which every garbage item of the campaign may send
            raise KeyError("a planted bug")
        return real(self, data)

    monkeypatch.setattr(fp.StreamDecoder, "feed_events", broken)
    report = fuzz.run_campaign({"wire": 300}, seed=7, out=tmp_path)
    [kind] = report["results"]["wire"]["escape_kinds"]
    assert kind["exception"] == "KeyError" and kind["count"] > 0
    assert fuzz.replay(Path(kind["reproducer"])) == 1
    monkeypatch.setattr(fp.StreamDecoder, "feed_events", real)
    assert fuzz.replay(Path(kind["reproducer"])) == 0
    assert "no escape" in capsys.readouterr().out


def test_an_input_past_its_bound_is_a_hang_and_the_campaign_goes_on(monkeypatch: pytest.MonkeyPatch) -> None:
    real = fp.StreamDecoder.feed_events
    calls = []

    def stuck_once(self: fp.StreamDecoder, data: bytes) -> list:
        calls.append(1)
        while len(calls) == 1:  # the first read never returns
            pass
        return real(self, data)

    monkeypatch.setattr(fp.StreamDecoder, "feed_events", stuck_once)
    deadline = Deadline(bound_s=0.5)
    with deadline.installed():
        result = fuzz_wire.run(200, 7, None, deadline)
    assert result["hangs"] == 1 and result["inputs"] == 200 and result["escapes"] == 0


def test_the_same_seed_gives_the_same_campaign() -> None:
    deadline = Deadline()
    with deadline.installed():
        first, second = (fuzz_wire.run(300, 11, None, deadline) for _ in range(2))
    keys = ("recrc_frames", "damaged_frames", "garbage_items", "intact_sent", "decoder_counters")
    assert {k: first[k] for k in keys} == {k: second[k] for k in keys}


def test_the_coverage_guided_mode_runs_where_atheris_is_installed(tmp_path: Path) -> None:
    pytest.importorskip("atheris")  # the optional 'fuzz' extra
    result = fuzz.run_atheris("wire", 300, 7, tmp_path)
    assert result["inputs"] == 300 and result["escapes"] == 0 and result["hangs"] == 0
