"""Device addresses and the lazy backend registry."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from drivers import registry
from drivers.errors import BackendUnavailableError, ConfigurationError, GazeloopError
from drivers.geometry import CameraIntrinsics, HeadMount, Pose
from drivers.registry import DeviceContext, check_board, check_head, open_board, parse_address
from drivers.types import AxisLimits

LIMITS = AxisLimits(-1.0, 1.0, 1.0, 1.0)


def _context() -> DeviceContext:
    mount = HeadMount(Pose.identity(), Pose.identity())
    return DeviceContext("left", CameraIntrinsics(200, 200, 63.5, 63.5), mount, (LIMITS, LIMITS), 1e-3, 0)


def test_parse_address_splits_scheme_target_and_options() -> None:
    a = parse_address("serial:///dev/ttyACM0?baud=921600&timeout=0")
    assert (a.scheme, a.target, a.options) == ("serial", "/dev/ttyACM0", {"baud": "921600", "timeout": "0"})
    assert parse_address("SIM://board/left").scheme == "sim"
    assert parse_address("can://slcan//dev/ttyACM1?bitrate=1000000").target == "slcan//dev/ttyACM1"


@pytest.mark.parametrize("text", ["/dev/ttyACM0", "://x", "sim:/board", "s p://x"])
def test_malformed_addresses_are_configuration_errors(text: str) -> None:
    with pytest.raises(ConfigurationError, match="scheme://target"):
        parse_address(text)


def test_unknown_scheme_names_the_known_ones() -> None:
    with pytest.raises(
        BackendUnavailableError,
        match=r"unknown scheme 'tcp' \(known: opencv://, replay://, serial://, sim://, sim\+pty://, usb://\)",
    ):
        open_board("tcp://localhost:1", _context())


def test_missing_backend_library_fails_only_for_that_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.BOARDS, "fancy", registry.BackendSpec("gazeloop_no_such_module", "open"))
    with pytest.raises(BackendUnavailableError, match="needs 'gazeloop_no_such_module'"):
        open_board("fancy://x", _context())
    # the sim backend is untouched and opens
    board = open_board("sim://board/left", _context())
    board.close()


def test_backend_modules_are_imported_only_when_asked() -> None:
    probe = (
        "import sys, drivers.registry, runtime.config; "
        "print(sorted(m for m in ('sim_backends.devices', 'serial', 'can', 'usb') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_every_built_in_backend_declares_a_check_and_a_summary_that_exist() -> None:
    import importlib

    for spec in (*registry.BOARDS.values(), *registry.HEADS.values()):
        assert spec.check is not None and spec.summary, spec
        assert callable(getattr(importlib.import_module(spec.module), spec.factory)), spec
        check_module, _, check = spec.check.rpartition(":")
        assert callable(getattr(importlib.import_module(check_module or spec.module), check)), spec


@pytest.mark.parametrize(
    ("check", "address", "match"),
    [
        (check_board, "tcp://localhost:1", "unknown scheme 'tcp'"),
        (check_board, "sim://board/right", "names view 'right'"),
        (check_board, "serial:///dev/ttyACM0?baud=fast", "baud must be an integer"),
        (check_board, "serial:///dev/ttyACM0?bogus=1", "unknown option bogus"),
        (check_board, "usb://12:zz", "expected usb://VID:PID"),
        (check_board, "opencv:///v.avi?fps=0", "fps must be a rate"),
        (check_head, "sim://head/left?x=1", "take no options"),
        (check_head, "can://virtual/x?bitrate=1M", "bitrate must be an integer"),
        (check_head, "sim+can://head/right", "expected sim\\+can://head/left"),
    ],
)
def test_checks_refuse_what_opening_would(check, address: str, match: str) -> None:
    with pytest.raises(GazeloopError, match=match):
        check(address, _context())


def test_checks_open_nothing() -> None:
    """A check of a port that is not there passes: only opening it would find it missing."""
    assert check_board("serial:///dev/gazeloop-no-such-port?baud=115200", _context()).scheme == "serial"
    assert (
        check_board("serial://socket://localhost:1?logging=debug", _context()).target
        == "socket://localhost:1"
    )
    assert check_board("opencv:///no/such/video.mp4?loop=1", _context()).scheme == "opencv"
    assert check_head("can://slcan//dev/gazeloop-no-such-tty?tty_baudrate=115200", _context()).scheme == "can"


def test_a_missing_backend_library_fails_the_check(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.BOARDS, "fancy", registry.BackendSpec("gazeloop_no_such_module", "open"))
    with pytest.raises(BackendUnavailableError, match="needs 'gazeloop_no_such_module'"):
        check_board("fancy://x", _context())


def test_loading_a_rig_imports_only_its_backends() -> None:
    lab_rig = Path(__file__).resolve().parents[1] / "examples" / "lab-rig.toml"
    probe = (
        f"import sys; from runtime.config import load_rig; load_rig({str(lab_rig)!r}); "
        "modules = ('sim_backends.devices', 'drivers.opencv_board', 'can'); "
        "print(sorted(m for m in modules if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "['can']"  # the lab rig's heads are can://; no simulator, no OpenCV


def test_loading_a_rig_compiles_nothing() -> None:
    probe = (
        "import sys; from runtime.config import load_rig, mock_rig; mock_rig(); "
        "print('numba' in sys.modules, 'cv2' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
