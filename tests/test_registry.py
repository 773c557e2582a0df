"""Device addresses and the lazy backend registry."""

from __future__ import annotations

import subprocess
import sys

import pytest

from drivers import registry
from drivers.errors import BackendUnavailableError, ConfigurationError
from drivers.geometry import CameraIntrinsics, HeadMount, Pose
from drivers.registry import DeviceContext, open_board, parse_address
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
        match=r"unknown scheme 'tcp' \(known: opencv://, serial://, sim://, sim\+pty://, usb://\)",
    ):
        open_board("tcp://localhost:1", _context())


def test_missing_backend_library_fails_only_for_that_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.BOARD_BACKENDS, "fancy", ("gazeloop_no_such_module", "open"))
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
