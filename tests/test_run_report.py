"""``runtime.run_report``: the page of a recorded run, its sections and figures, its bad inputs."""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import io
import json
from html.parser import HTMLParser
from pathlib import Path

import pytest

from drivers.errors import ConfigurationError
from drivers.types import FeatureFrame, Moments, WindowFeatures, WindowFlags
from runtime.cli import main
from runtime.recording import cdr
from runtime.recording.reader import Recording
from runtime.recording.topics import Topics
from runtime.run_report import (
    MAX_BINS,
    MAX_SAMPLES,
    TRUTH_WAIT_S,
    Collected,
    FrameCounts,
    Grid,
    PositionErrors,
    Progress,
    RunInfo,
    Timing,
    collect,
    final_counters,
    render_page,
    run_info,
    write_run_report,
)

SECTIONS = ("trajectory", "errors", "heads", "frames", "timing", "deadlines", "counters", "run")
PLOTTED = ("trajectory", "errors", "heads", "frames", "timing", "deadlines")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class Page(HTMLParser):
    """The parts of a report page the tests look at: sections, their images, table rows."""

    def __init__(self, text: str) -> None:
        super().__init__()
        self.sections: dict[str, list[str]] = {}  # id -> image sources
        self.rows: dict[str, dict[str, str]] = {}  # section id -> th text -> td text of 2-cell rows
        self.resources: list[str] = []  # every src and href
        self.tags: set[str] = set()
        self._section: str | None = None
        self._cell: list[str] | None = None
        self._row: list[str] = []
        self.feed(text)

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        self.tags.add(tag)
        self.resources += [v for k, v in attrs if k in ("src", "href") and v is not None]
        if tag == "section":
            self._section = a["id"]
            self.sections[self._section] = []
            self.rows[self._section] = {}
        elif tag == "img" and self._section is not None:
            self.sections[self._section].append(a["src"] or "")
        elif tag == "tr":
            self._row = []
        elif tag in ("th", "td"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag == "section":
            self._section = None
        elif tag in ("th", "td") and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._section is not None and len(self._row) == 2:
            self.rows[self._section][self._row[0]] = self._row[1]

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A 1 s mock run's recording and the summary the run printed."""
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = main(["run", "--mock", "--duration", "1", "--record", str(path), "--json"])
    assert status == 0
    return path, json.loads(out.getvalue())


@pytest.fixture(scope="module")
def report(recorded: tuple[Path, dict], tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Page, str]:
    """The report of ``recorded``: what it returned, the parsed page, the progress line drawn."""
    path, _ = recorded
    output = tmp_path_factory.mktemp("report") / "report.html"
    progress = io.StringIO()
    result = write_run_report(path, output, progress)
    return result, Page(output.read_text(encoding="utf-8")), progress.getvalue()


def test_every_section_is_there_and_each_plot_is_an_embedded_png(report: tuple[dict, Page, str]) -> None:
    result, page, _ = report
    assert tuple(page.sections) == SECTIONS
    assert result["plots"] == list(PLOTTED)
    for name in PLOTTED:
        assert page.sections[name], f"section {name} has no image"
        for src in page.sections[name]:
            prefix = "data:image/png;base64,"
            assert src.startswith(prefix)
            assert base64.b64decode(src[len(prefix) :]).startswith(PNG_MAGIC)
    for name in ("counters", "run"):
        assert page.rows[name], f"section {name} has no table"


def test_the_page_is_self_contained(report: tuple[dict, Page, str]) -> None:
    _, page, _ = report
    assert not page.tags & {"script", "link", "iframe", "object"}
    assert all(r.startswith(("data:", "#")) for r in page.resources), page.resources


def test_the_page_states_the_runs_cycles_and_digest(
    recorded: tuple[Path, dict], report: tuple[dict, Page, str]
) -> None:
    _, summary = recorded
    result, page, _ = report
    run = page.rows["run"]
    assert run["cycles"] == str(summary["cycles"])
    assert run["cycles recorded"] == str(summary["recording"]["cycles"])
    assert run["cycles not recorded (the writer fell behind)"] == str(summary["recording"]["dropped_cycles"])
    assert run["digest"] == summary["digest"]
    assert run["seed"] == str(summary["seed"])
    assert (result["cycles"], result["digest"]) == (summary["cycles"], summary["digest"])
    counters = page.rows["counters"]
    assert counters["estimates"] == str(summary["counters"]["tracking"]["estimates"])


def test_the_position_errors_are_the_runs_own(
    recorded: tuple[Path, dict], report: tuple[dict, Page, str]
) -> None:
    """Every estimate matched against the truth answer the run's metrics asked for its time."""
    _, summary = recorded
    result, _, _ = report
    assert result["estimates"] == summary["counters"]["tracking"]["estimates"]
    assert result["estimates_compared"] == summary["estimates_compared"]
    assert result["position_rms_error_m"] == pytest.approx(summary["position_rms_error_m"], rel=1e-9)
    assert result["position_max_error_m"] == summary["position_max_error_m"]


def test_progress_is_a_percentage_line_ending_at_100(report: tuple[dict, Page, str]) -> None:
    _, _, progress = report
    assert progress.startswith("\r[gazeloop] report ")
    assert progress.endswith("\r[gazeloop] report 100 %\n")
    shown = [int(part.split()[-2]) for part in progress.strip().split("\r") if part]
    assert shown == sorted(shown) and shown[-1] == 100


def test_a_recording_without_summary_shows_the_last_diagnostics(recorded: tuple[Path, dict]) -> None:
    path, _ = recorded
    with Recording(path) as rec:
        info = dataclasses.replace(run_info(rec), summary=None)
        collected = collect(rec, Progress(None, rec.last_cycle()))
    counters, source = final_counters(collected, info)
    assert "/diagnostics" in source
    assert int(counters["tracking"]["estimates"]) > 0
    page_text, plotted = render_page(info, collected)
    page = Page(page_text)
    assert plotted == list(PLOTTED)
    assert "no summary recorded" in page_text
    assert page.rows["counters"]["estimates"] == counters["tracking"]["estimates"]


def test_the_diagnostics_counters_are_those_written() -> None:
    written: list[bytes] = []
    topics = Topics(("left", "right"), lambda topic, typename: lambda data, ns: written.append(data))
    topics.write_counters({"time": 1.25, "counters": {"board.left": {"frames": 7, "lost": 0}}})
    collected = Collected(Grid(10, 1e-3), ("left", "right"))
    collected.last_diagnostics = written[-1]
    info = RunInfo(Path("x.mcap"), None, {}, {}, None, None, "", 0)
    counters, source = final_counters(collected, info)
    assert counters == {"board.left": {"frames": "7", "lost": "0"}}
    assert "1.250 s" in source


def test_a_file_that_is_not_a_recording_is_one_line(tmp_path: Path) -> None:
    bogus = tmp_path / "notes.mcap"
    bogus.write_text("these are notes, not a recording\n" * 20)
    with pytest.raises(ConfigurationError) as err:
        write_run_report(bogus, tmp_path / "out.html")
    assert "not an MCAP recording" in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "out.html").exists()


def test_an_unfinished_recording_is_refused(recorded: tuple[Path, dict], tmp_path: Path) -> None:
    path, _ = recorded
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # killed before the summary section
    with pytest.raises(ConfigurationError) as err:
        write_run_report(cut, tmp_path / "out.html")
    assert str(cut) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("where", ["no folder", "a folder"])
def test_an_output_that_cannot_be_written_is_refused_before_reading(
    recorded: tuple[Path, dict], tmp_path: Path, where: str
) -> None:
    path, _ = recorded
    output = tmp_path / "missing" / "out.html" if where == "no folder" else tmp_path
    with pytest.raises(ConfigurationError, match="cannot write the report") as err:
        write_run_report(path, output)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("cycles", [1, 399, 400, 401, 5_000, 60_000, 3_600_000, 10**11])
def test_the_grid_bounds_samples_and_bins(cycles: int) -> None:
    grid = Grid(cycles, 1e-3)
    assert grid.bins <= MAX_BINS and grid.bins * grid.bin_cycles >= cycles
    assert str(grid.bin_cycles).strip("0") in ("1", "2", "5")
    assert len(range(0, cycles, grid.sample_every)) <= MAX_SAMPLES
    assert grid.bin(cycles - 1) == grid.bins - 1 and grid.bin(0) == 0


def test_position_errors_use_the_answer_for_the_time_else_interpolate() -> None:
    errors = PositionErrors(Grid(1000, 1e-3))
    for t in (0.1, 0.2, 0.3):  # the target moves 1 m along x every 0.1 s
        errors.truth(t, (10 * t, 0.0, 1.0))
    errors.estimate(150, 0.15, (1.5, 0.0, 1.0))  # halfway: the interpolated truth, no error
    errors.estimate(250, 0.25, (2.5, 0.0, 1.0))
    errors.truth(0.25, (2.5, 0.3, 1.0))  # its own answer, after it and within TRUTH_WAIT_S: 0.3 m off
    errors.estimate(260, 0.5, (0.0, 0.0, 1.0))  # after every answer: not matched
    errors.advance(0.15 + TRUTH_WAIT_S * 1.5)
    assert errors.compared == 1  # the estimate of cycle 150; those after still wait for their answers
    errors.advance(1.0)
    assert errors.compared == 2 and errors.unmatched == 1
    assert errors.worst == (pytest.approx(0.3), 0.25)
    assert errors.rms_m() == pytest.approx((0.3**2 / 2) ** 0.5)


def test_timing_counts_missed_deadlines_and_skipped_cycles_in_their_bins() -> None:
    grid = Grid(1000, 1e-3)
    timing = Timing(grid)
    encoder = cdr.CycleTimingEncoder("")
    for index in (*range(0, 10), *range(15, 1000)):  # cycles 10 .. 14 skipped
        missed = index in (9, 500)
        timing.add(encoder.encode(index * 1e-3, index, 0, 200_000, 1_200_000 if missed else 300_000, missed))
    assert timing.recorded == 995
    assert timing.skipped.sum() == 5 and timing.skipped[grid.bin(10)] == 5
    assert timing.missed.sum() == 2 and timing.missed[grid.bin(500)] == 1
    assert timing.compute.n == 995 and timing.cycle.max_ns == 1_200_000


def test_frame_counts_lost_and_absent_frames_and_windows() -> None:
    grid = Grid(100, 1e-3)
    counts = FrameCounts(grid)
    encoder = cdr.FeatureFrameEncoder("left_camera")
    seen = WindowFeatures(Moments(10, 50, 50, 300, 250, 300), WindowFlags.NONE, None)
    lost = WindowFeatures(Moments(0, 0, 0, 0, 0, 0), WindowFlags.LOST, None)
    frames = [FeatureFrame(1, 0.0, (seen,)), None, FeatureFrame(2, 0.002, (lost, seen))]
    for cycle, frame in enumerate(frames):
        counts.add(cycle, encoder.encode(cycle * 1e-3, cycle, frame))
    assert counts.cycles.sum() == 3 and counts.present.sum() == 2
    assert counts.lost.sum() == 1 and counts.windows.sum() == 3 and counts.most_windows.max() == 2
