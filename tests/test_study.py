"""Studies: the same table, bit for bit, on one process, two, and a two-worker Dask cluster."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest

from drivers.errors import ConfigurationError
from runtime.config import mock_rig
from runtime.study import load_study, run_study, table_csv, with_parameter

STUDY = """
duration_s = 0.2
seeds = [0, 1]
scenarios = ["static", "circular"]
[parameters]
"tracking.self_window" = ["2d", "3d"]
"loop.rate_hz" = [1000.0, -5.0]
"""


@pytest.fixture
def study(tmp_path: Path):
    path = tmp_path / "study.toml"
    path.write_text(STUDY)
    return load_study(path)


def test_a_study_gives_the_same_table_on_one_process_two_and_a_dask_cluster(study) -> None:
    from distributed import LocalCluster

    one = table_csv(run_study(study, workers=1))
    assert table_csv(run_study(study, workers=2)) == one
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        assert table_csv(run_study(study, scheduler=cluster.scheduler_address)) == one
    rows = list(csv.DictReader(io.StringIO(one)))
    assert len(rows) == 2 * 2 * 2 * 2 and [r["run"] for r in rows] == [str(i) for i in range(16)]
    good = [r for r in rows if r["loop.rate_hz"] == "1000.0"]
    assert all(r["ok"] == "True" and len(r["digest"]) == 64 for r in good)
    assert len({r["digest"] for r in good}) == len(good)  # every run its own: seed, scenario, mode differ


def test_a_failed_run_is_a_row_with_its_error_and_the_study_goes_on(study) -> None:
    progress: list[tuple[int, int]] = []
    rows = run_study(study, progress=lambda done, total: progress.append((done, total)))
    failed = [r for r in rows if r["loop.rate_hz"] == -5.0]
    assert len(failed) == 8 and all(r["ok"] is False and "rate_hz" in r["error"] for r in failed)
    assert progress[-1] == (16, 16) and len(progress) == 16
    assert "lateness_us" not in rows[0] and "realtime_factor" not in rows[0]  # the machine's, not the run's


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [("tracking.no_such", 1, "no such rig-file key"), ("view[5].name", "x", "no entry 5")],
)
def test_a_parameter_names_a_rig_file_key(key: str, value: object, match: str) -> None:
    with pytest.raises(ConfigurationError, match=match):
        with_parameter(mock_rig(), key, value)


def test_a_parameter_is_checked_as_the_rig_file_would_be() -> None:
    rig = with_parameter(mock_rig(), "view[1].mount.base_position_m", [0.1, 0.0, 0.0])
    assert rig.view[1].mount.base_position_m == (0.1, 0.0, 0.0)
    with pytest.raises(ConfigurationError, match="rate_hz"):
        with_parameter(mock_rig(), "loop.rate_hz", -5.0)


def test_a_bad_study_file_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("seeds = -1\n")
    with pytest.raises(ConfigurationError, match="seeds must be"):
        load_study(path)


def test_the_shipped_study_file_loads() -> None:
    study = load_study(Path(__file__).resolve().parents[1] / "examples" / "study-self-window.toml")
    assert len(study.runs()) == 3 * 4 * 10


def test_a_parquet_table_holds_the_same_rows_and_is_the_same_bytes_for_any_workers(study, tmp_path) -> None:
    import pyarrow.parquet as pq

    from runtime.study import write_parquet

    one, two = tmp_path / "one.parquet", tmp_path / "two.parquet"
    rows = run_study(study, workers=1)
    write_parquet(rows, one)
    write_parquet(run_study(study, workers=2), two)
    assert one.read_bytes() == two.read_bytes()
    table = pq.read_table(one).to_pylist()
    assert [r["run"] for r in table] == list(range(16))
    assert [r["digest"] for r in table] == [r.get("digest") for r in rows]
    assert [r["position_nees"] for r in table] == [r.get("position_nees") for r in rows]
