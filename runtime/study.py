"""Studies: a sweep of rig parameters x scenarios x seeds as independent virtual-clock runs.

A study file (TOML)::

    rig = ""                      # a rig file (relative to the study file), or "" for the mock rig
    duration_s = 2.0              # simulated seconds per run
    seeds = [0, 1, 2]             # or a count: seeds = 3 is 0, 1, 2
    scenarios = ["circular"]      # the simulator's target motions ([] = the rig's own)

    [parameters]                  # rig-file keys and the values each takes: the runs are their product
    "tracking.self_window" = ["2d", "3d"]
    "view[1].mount.base_position_m" = [[0.05, 0.0, 0.0], [0.1, 0.0, 0.0]]

Each run is a virtual-clock ``run_rig``, so its figures depend on its parameters and seed only:
``run_study`` gives the same table (``table_csv``, ``write_parquet``), bit for bit, on one
process, several, or a Dask cluster
(``scheduler``: ``tcp://HOST:8786``, through ``dask.distributed``).  A run that fails (a bad
parameter, a device error) is a row with its error; it does not end the study.  The table keeps
what a run determines: its parameters, verdict, digest, errors against the truth, covariance
figures and the tracker's counters, not its timing (which is the machine's).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import itertools
import json
import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.errors import ConfigurationError, GazeloopError
from runtime.config import RigConfig, load_rig, mock_rig, with_overrides
from runtime.text_file import parse_toml, read_text_file

TIMING_KEYS = (
    "missed_deadlines",
    "lateness_us",
    "compute_us",
    "cycle_us",
    "realtime_factor",
    "realtime_settings",
    "counters",
)
"""Summary keys a study leaves out: they measure the machine, not the run."""
_INDEX = re.compile(r"^(\w+)\[(\d+)\]$")


@dataclass(frozen=True)
class Study:
    """A parsed study file: the base rig's source, the grid, and what each run does."""

    rig: str
    duration_s: float
    seeds: tuple[int, ...]
    scenarios: tuple[str, ...]
    parameters: tuple[tuple[str, tuple[Any, ...]], ...]

    def runs(self) -> list[dict[str, Any]]:
        """Every run, in a fixed order: its index, parameter values, scenario and seed."""
        keys = [k for k, _ in self.parameters]
        grid = itertools.product(*(values for _, values in self.parameters))
        runs = []
        for values, scenario, seed in itertools.product(list(grid), self.scenarios or ("",), self.seeds):
            runs.append(
                {"run": len(runs), **dict(zip(keys, values, strict=True)), "scenario": scenario, "seed": seed}
            )
        return runs


def load_study(path: str | Path) -> Study:
    """Read and check a study file; ``ConfigurationError`` (one line) for what is wrong with it."""
    path = Path(path)
    table = parse_toml(read_text_file(path, "study"), str(path))
    unknown = set(table) - {"rig", "duration_s", "seeds", "scenarios", "parameters"}
    if unknown:
        raise ConfigurationError(f"{path}: unknown key {sorted(unknown)[0]!r}")
    rig = table.get("rig", "")
    if not isinstance(rig, str):
        raise ConfigurationError(f'{path}: rig must be a rig file\'s path or "" (the mock rig)')
    rig = str(path.parent / rig) if rig and not Path(rig).is_absolute() else rig
    duration = table.get("duration_s", 2.0)
    if isinstance(duration, bool) or not isinstance(duration, int | float) or not 0 < duration <= 3600:
        raise ConfigurationError(f"{path}: duration_s must be a number of seconds in (0, 3600]")
    seeds = table.get("seeds", 1)
    if isinstance(seeds, int) and not isinstance(seeds, bool) and 1 <= seeds <= 100_000:
        seeds = list(range(seeds))
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise ConfigurationError(f"{path}: seeds must be a count or a list of seeds (integers >= 0)")
    scenarios = table.get("scenarios", [])
    if not isinstance(scenarios, list) or not all(isinstance(s, str) for s in scenarios):
        raise ConfigurationError(f"{path}: scenarios must be a list of scenario names")
    parameters = table.get("parameters", {})
    if not isinstance(parameters, dict) or not all(isinstance(v, list) and v for v in parameters.values()):
        raise ConfigurationError(f"{path}: each [parameters] key needs a non-empty list of values")
    return Study(
        rig,
        float(duration),
        tuple(seeds),
        tuple(scenarios),
        tuple((key, tuple(values)) for key, values in parameters.items()),
    )


def with_parameter(rig: RigConfig, key: str, value: Any) -> RigConfig:
    """``rig`` with the rig-file key ``key`` (``tracking.self_window``, ``view[1].mount.base_position_m``)
    set to ``value``, checked as the rig file would be (``ConfigurationError`` naming the key)."""
    return _set(rig, key.split("."), _tuples(value), key)


def _set(obj: Any, parts: list[str], value: Any, key: str) -> Any:
    head, rest = parts[0], parts[1:]
    found = _INDEX.match(head)
    name, index = (found.group(1), int(found.group(2))) if found else (head, None)
    if not dataclasses.is_dataclass(obj) or name not in {f.name for f in dataclasses.fields(obj)}:
        raise ConfigurationError(f"{key}: no such rig-file key")
    current = getattr(obj, name)
    if index is not None:
        if not isinstance(current, tuple) or not 0 <= index < len(current):
            raise ConfigurationError(f"{key}: {name} has no entry {index}")
        item = _set(current[index], rest, value, key) if rest else value
        new = (*current[:index], item, *current[index + 1 :])
    else:
        new = _set(current, rest, value, key) if rest else value
    return dataclasses.replace(obj, **{name: new})


def _tuples(value: Any) -> Any:
    """A TOML value as the rig's dataclasses hold it: lists as tuples."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def run_one(base: RigConfig, run: Mapping[str, Any], duration_s: float) -> dict[str, Any]:
    """One run of the study: its row (``run``'s fields, then the run's deterministic figures)."""
    from runtime.session import RunOptions, run_rig  # in the worker: the loop's modules load there

    row: dict[str, Any] = dict(run)
    try:
        rig = base
        for key, value in run.items():
            if key not in ("run", "scenario", "seed"):
                rig = with_parameter(rig, key, value)
        rig = with_overrides(rig, scenario=run["scenario"] or None, clock="virtual")
        summary = run_rig(rig, RunOptions(duration_s, int(run["seed"]))).summary
    except (GazeloopError, ValueError) as err:
        row.update(ok=False, error=str(err).splitlines()[0] if str(err) else type(err).__name__)
        return row
    tracking = summary.get("counters", {}).get("tracking", {})
    row.update({k: v for k, v in summary.items() if k not in TIMING_KEYS and k not in row})
    row.update({f"tracking.{k}": v for k, v in tracking.items()})
    return row


def _run_in_worker(args: tuple[str, str, float]) -> str:
    """``run_one`` for a worker: the base rig as its file text (or "" for the mock rig), the run as
    JSON, the duration; the row as JSON (only plain values cross the process boundary)."""
    rig_path, run_json, duration_s = args
    base = load_rig(rig_path) if rig_path else mock_rig()
    return json.dumps(run_one(base, json.loads(run_json), duration_s))


def run_study(
    study: Study,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Every run's row, in run order, computed on ``workers`` local processes or, with
    ``scheduler``, on that Dask cluster.  ``progress(done, total)`` after each run."""
    runs = study.runs()
    if study.rig:
        load_rig(study.rig)  # a bad base rig is one error, not one per run
    jobs = [(study.rig, json.dumps(run), study.duration_s) for run in runs]
    with _executor(workers, scheduler) as executor:
        futures = [executor.submit(_run_in_worker, job) for job in jobs]
        rows: list[dict[str, Any]] = []
        for done, future in enumerate(futures, start=1):
            rows.append(json.loads(future.result()))
            if progress is not None:
                progress(done, len(runs))
    return rows


@contextlib.contextmanager
def _executor(workers: int, scheduler: str | None) -> Iterator[Executor]:
    """``workers`` local processes, or a Dask client's executor on ``scheduler`` (the cluster's
    workers must see the rig file at the same path and have gazeloop installed)."""
    if scheduler is None:
        with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
            yield pool
        return
    try:
        from distributed import Client
    except ImportError:
        raise ConfigurationError(
            "--scheduler needs dask.distributed (pip install 'dask[distributed]')"
        ) from None
    try:
        client = Client(scheduler, timeout=30)
    except OSError as err:
        raise ConfigurationError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from None
    with client:
        yield client.get_executor()


def _columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """One column per key any row has, in first-seen order."""
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    return columns


def table_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """The rows as CSV: nested values as JSON; floats as Python writes them (shortest round-trip),
    so the same runs give the same bytes."""
    columns = _columns(rows)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    return out.getvalue()


def write_parquet(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """The rows as a Parquet file (``pyarrow``, the optional ``parquet`` extra): each column typed
    from its values, a missing value null, nested values as JSON text."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ConfigurationError(
            f"{path}: writing Parquet needs pyarrow (pip install 'gazeloop[parquet]'); or write .csv"
        ) from None
    columns = _columns(rows)
    data = {c: [_parquet_value(r.get(c)) for r in rows] for c in columns}
    try:
        pq.write_table(pa.table(data), path)
    except (pa.ArrowException, OSError) as err:
        raise ConfigurationError(f"{path}: cannot write the table: {err}") from None


def _parquet_value(value: Any) -> Any:
    return json.dumps(value, sort_keys=True) if isinstance(value, dict | list | tuple) else value


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, dict | list | tuple):
        return json.dumps(value, sort_keys=True)
    return repr(value) if isinstance(value, float) else str(value)


def summary_line(rows: Iterable[Mapping[str, Any]]) -> str:
    rows = list(rows)
    failed = sum(1 for r in rows if r.get("error"))
    return f"{len(rows)} runs, {failed} failed"
