"""The import layering of docs/architecture.md, checked on the source (``ast``; nothing is imported).

Four packages, imports pointing only down: ``firmware_protocol`` <- ``drivers`` <- ``sim_backends``
<- ``runtime``, and ``runtime``'s core never imports the simulator: only the composition root
(the CLI and the modules that exist to wire the simulator in) may.  Every import counts, at
module level or inside a function.  Backends that ``drivers.registry`` names as strings in its
scheme tables are loaded by address at run time, not imported, and are not import edges.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: gazeloop's packages, lowest first.
PACKAGES = ("firmware_protocol", "drivers", "sim_backends", "runtime")

#: What each package may import of gazeloop's other packages (docs/architecture.md).
MAY_IMPORT = {
    "firmware_protocol": frozenset(),
    "drivers": frozenset({"firmware_protocol"}),
    "sim_backends": frozenset({"firmware_protocol", "drivers"}),
    "runtime": frozenset({"firmware_protocol", "drivers", "sim_backends"}),
}

#: The modules of ``runtime`` that may import ``sim_backends``: the composition root.
SIMULATOR_WIRING = {
    # The CLI: `gazeloop sim cpv` and `gazeloop sim pantilt` serve the simulated devices.
    "runtime.cli": "serves the simulated board and drives",
    # `gazeloop report accuracy`: runs on the mock rig and compares with the simulator's truth (Scene).
    "runtime.accuracy_report": "measures the mock rig against the simulated scene",
    # `gazeloop next-view --mock`: the estimate it ranks views for comes from simulated frames.
    "runtime.tracking.next_view_cli": "builds its estimate from simulated frames",
    # `gazeloop calibrate ... --mock`: the mock's own board views, noised from the simulator's streams.
    "runtime.calibration.mock_views": "renders the mock rig's calibration views",
}


def module_name(path: Path) -> str:
    """``runtime/tracking/gaze.py`` -> ``runtime.tracking.gaze``; a package's ``__init__`` is the package."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> Iterator[tuple[str, int]]:
    """``(imported module, line)`` for every import in ``source``, at any depth (functions,
    ``if TYPE_CHECKING:`` blocks); relative imports resolved against ``module``."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                yield node.module or "", node.lineno
                continue
            package = module.split(".") if is_package else module.split(".")[:-1]
            base = package[: len(package) - (node.level - 1)]
            yield ".".join([*base, *([node.module] if node.module else [])]), node.lineno


def gazeloop_imports() -> Iterator[tuple[str, str, str, int]]:
    """``(importing package, importing module, imported package, line)`` for every import of one of
    gazeloop's packages from another."""
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            module = module_name(path)
            for imported, line in imported_modules(path.read_text(), module, path.name == "__init__.py"):
                target = imported.split(".")[0]
                if target in PACKAGES and target != package:
                    yield package, module, target, line


EDGES = list(gazeloop_imports())


def offending(package: str) -> list[str]:
    """The imports of ``package`` that point at a package it may not import."""
    return [
        f"{module}:{line} imports {target}"
        for source, module, target, line in EDGES
        if source == package and target not in MAY_IMPORT[package]
    ]


def simulator_imports(module: str) -> list[int]:
    """Lines at which ``module`` imports ``sim_backends``."""
    return [line for _, m, target, line in EDGES if m == module and target == "sim_backends"]


@pytest.mark.parametrize("package", ["firmware_protocol", "drivers", "sim_backends"])
def test_each_package_imports_only_the_packages_below_it(package: str) -> None:
    assert not offending(package)


def test_the_runtime_core_does_not_import_the_simulator() -> None:
    core = sorted(
        {m for _, m, target, _ in EDGES if target == "sim_backends" and m.startswith("runtime.")}
        - set(SIMULATOR_WIRING)
    )
    assert not core, {m: simulator_imports(m) for m in core}


@pytest.mark.parametrize("module", sorted(SIMULATOR_WIRING))
def test_each_allowed_module_exists_and_still_needs_the_simulator(module: str) -> None:
    """An entry that no longer imports the simulator must leave the list, so it cannot hide a
    module that later starts to."""
    assert simulator_imports(module), f"{module} no longer imports sim_backends: drop it from the list"


def test_the_rig_configuration_does_not_import_the_simulator() -> None:
    """The ``[sim]`` table's class is the simulated backends' (``BackendSpec.sim_settings_class``),
    loaded by name: ``runtime.config`` names no module of the simulator."""
    assert not simulator_imports("runtime.config")


def test_the_walker_sees_nested_relative_and_deferred_imports() -> None:
    source = (
        "import drivers.types as t\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from sim_backends.scene import Scene\n"
        "def f():\n"
        "    from . import ellipse\n"
        "    from ..config import RigConfig\n"
    )
    found = sorted(imported_modules(source, "runtime.tracking.gaze"))
    assert found == [
        ("drivers.types", 1),
        ("runtime.config", 7),
        ("runtime.tracking", 6),
        ("sim_backends.scene", 4),
        ("typing", 2),
    ]
    assert list(imported_modules("from . import b\n", "pkg.sub", is_package=True)) == [("pkg.sub", 1)]
