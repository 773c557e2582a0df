"""pytest plugin: the CPV conformance suite as one pytest test per SPEC.md clause, and the
backend contract suite as a fixture.

A backend of one's own keeps the contract every built-in backend keeps (``drivers.contract``)::

    def test_my_board(backend_contract):
        backend_contract.board(lambda: MyBoard("left", ...), break_link=unplug)
        backend_contract.head(lambda: MyHead("left", ...))

Usage::

    pytest -p runtime.conformance.pytest_plugin --cpv-device serial:///dev/ttyACM0 [--cpv-duration 2]

(or, with the ``pytest11`` entry point installed, just ``--cpv-device``).  With ``--cpv-device``
the shipped module ``runtime/conformance/cpv_clause_tests.py`` is collected: its one test is
parametrised over every clause (``test_cpv_clause[C7.4]``).  The suite runs once per session
(fixture ``cpv_report``); each clause test passes, fails with the measured values, or is skipped
with the reason ("not testable from host: ...").  Collected without ``--cpv-device`` (e.g.
``pytest --pyargs runtime.conformance.cpv_clause_tests``) every test is skipped, visibly, saying so.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from firmware_protocol import CLAUSES
from runtime.conformance.report import ConformanceReport, Status

_CLAUSE_TESTS = Path(__file__).with_name("cpv_clause_tests.py")


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("cpv", "CPV firmware conformance (gazeloop)")
    group.addoption("--cpv-device", metavar="ADDRESS", default=None, help="serial://... or usb://VID:PID")
    group.addoption("--cpv-duration", metavar="S", type=float, default=2.0, help="streaming window, s (2)")


def pytest_configure(config: pytest.Config) -> None:
    # Collect the clause tests only when a device is named, so installing the plugin does not add
    # 51 skipped tests to every other project's runs.
    if config.getoption("cpv_device") is None:
        return
    target = str(_CLAUSE_TESTS)
    if config.args_source is pytest.Config.ArgsSource.ARGS:
        if target not in config.args:
            config.args.append(target)
    else:  # no paths given: run the clauses alone, not the project's testpaths
        config.args[:] = [target]


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "cpv_clause" in metafunc.fixturenames:
        metafunc.parametrize("cpv_clause", [c.id for c in CLAUSES], ids=[c.id for c in CLAUSES])


@pytest.fixture(scope="session")
def cpv_report(request: pytest.FixtureRequest) -> ConformanceReport:
    """The suite's report for ``--cpv-device``, run once per session (skips when no device is given)."""
    address = request.config.getoption("cpv_device")
    if address is None:
        pytest.skip("no CPV device given (--cpv-device ADDRESS)")
    from drivers.errors import GazeloopError
    from runtime.conformance.cpv import run_cpv_conformance

    try:
        return run_cpv_conformance(address, duration_s=request.config.getoption("cpv_duration"))
    except (GazeloopError, OSError) as err:
        pytest.fail(f"cannot open {address}: {err}", pytrace=False)


def check_clause(report: ConformanceReport, clause_id: str, record: Any = None) -> None:
    """Turn one clause verdict into a pytest outcome (pass, fail with measurements, or skip)."""
    v = report.verdict(clause_id)
    if record is not None:
        record("measured", v.measured)
    if v.status is Status.PASS:
        return
    if v.status.failed or (v.status is Status.NOT_RUN and report.fatal):
        pytest.fail(f"{v.clause_id} {v.title}: {v.message} [measured: {v.measured}]", pytrace=False)
    pytest.skip(f"{v.status.value}: {v.reason}")


@pytest.fixture
def backend_contract() -> SimpleNamespace:
    """The contract suite of ``drivers.contract``: ``.board(make, ...)`` and ``.head(make, ...)``
    check a backend, ``make`` returning a new unconfigured device each call."""
    from drivers.contract import check_board, check_head

    return SimpleNamespace(board=check_board, head=check_head)
