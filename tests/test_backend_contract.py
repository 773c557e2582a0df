"""The shipped contract suite (drivers.contract) against every built-in backend it can reach here.

Each backend is opened through the registry by its address, as a rig file names it.  ``usb://``
runs through pyusb's own core against a simulated USB device (this machine has no USB device),
``can://slcan`` against simulated drives behind a simulated slcan adapter on a pty.  Not here:
``can://socketcan``, as this kernel has no SocketCAN (tests/test_cia402_socketcan.py says so
when it skips).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.contract import check_board, check_head
from drivers.interfaces import PanTiltHead, VisionBoard
from drivers.registry import open_board, open_head
from runtime.config import RigConfig, load_rig
from sim_backends.cpv_firmware import make_device
from sim_backends.links.usb import SimUsbBackend, SimUsbDevice
from tests.rig_processes import ROOT, STARTUP_DEADLINE_S, realtime_rig
from tests.sim_contexts import MOCK_RIG, mock_context


def _sim_board(address: str):
    return lambda: open_board(address, mock_context("left", shared={}))


def test_sim_board_keeps_the_contract() -> None:
    check_board(_sim_board("sim://board/left"))


def test_sim_head_keeps_the_contract() -> None:
    check_head(lambda: open_head("sim://head/left", _head_context()))


def _head_context():
    view = MOCK_RIG.view[0]
    return MOCK_RIG.head_context(view, mock_context("left", shared={}))


def test_sim_can_head_keeps_the_contract() -> None:
    left, right = MOCK_RIG.view
    realtime = replace(MOCK_RIG.loop, clock="realtime")
    rig = replace(MOCK_RIG, loop=realtime, view=(replace(left, head="sim+can://head/left"), right))
    check_head(_left_head(rig))


def _left_head(rig: RigConfig) -> Callable[[], PanTiltHead]:
    """Opens ``rig``'s left head, as a run does."""
    view = rig.view[0]
    return lambda: open_head(view.head, rig.head_context(view, rig.device_context(view, 0, {})))


def test_sim_pty_board_keeps_the_contract_and_survives_its_firmware_dying() -> None:
    def kill_firmware(board) -> None:
        os.kill(board.firmware.pid, signal.SIGKILL)

    check_board(_sim_board("sim+pty://board/left"), break_link=kill_firmware)


@pytest.fixture
def video(tmp_path: Path) -> str:
    path = tmp_path / "ellipse.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 200.0, (128, 128))
    for i in range(400):
        image = np.zeros((128, 128, 3), np.uint8)
        cv2.ellipse(image, (40 + i % 40, 64), (12, 6), 20, 0, 360, (255, 255, 255), -1)
        writer.write(image)
    writer.release()
    return str(path)


def test_opencv_board_keeps_the_contract(video: str) -> None:
    check_board(_sim_board(f"opencv://{video}?loop=1"))


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    subprocess.run(
        [sys.executable, "-m", "runtime.cli", "run", "--mock", "--duration", "1", "--record", str(path)],
        cwd=ROOT, check=True, capture_output=True, timeout=STARTUP_DEADLINE_S,
    )  # fmt: skip
    return path


def test_replay_board_and_head_keep_the_contract(recording: Path) -> None:
    check_board(_sim_board(f"replay://{recording}#left"))
    check_head(lambda: open_head(f"replay://{recording}#left", _head_context()))


@contextlib.contextmanager
def _device_process(*argv: str) -> Iterator[subprocess.Popen[str]]:
    """A simulated device in a process of its own, which a test may kill (a device vanishing):
    the process, with the address it serves as ``proc.path``."""
    proc = subprocess.Popen(
        [sys.executable, "-m", *argv, "--stdin-eof-stops"],
        cwd=ROOT, stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        proc.path = proc.stdout.readline().strip()  # type: ignore[attr-defined,union-attr]
        yield proc
    finally:
        proc.kill()
        proc.communicate(timeout=30)


@pytest.fixture(params=["--pty", "--tcp 127.0.0.1:0"], ids=["pty", "tcp"])
def cpv_firmware(request: pytest.FixtureRequest) -> Iterator[subprocess.Popen[str]]:
    """The simulated CPV board's firmware on a pty or a TCP port."""
    with _device_process("sim_backends.cpv_firmware", *request.param.split()) as proc:
        yield proc


def test_serial_board_keeps_the_contract_and_survives_the_board_vanishing(cpv_firmware) -> None:
    def unplug(board) -> None:
        cpv_firmware.kill()

    check_board(_sim_board(f"serial://{cpv_firmware.path}"), break_link=unplug)


def test_can_head_over_slcan_keeps_the_contract_and_survives_the_adapter_vanishing(tmp_path: Path) -> None:
    with _device_process("runtime.cli", "sim", "pantilt", "--slcan-pty", "--nodes", "1,2") as adapter:
        rig = load_rig(realtime_rig(tmp_path, slcan_heads=(adapter.path, adapter.path)))
        check_head(_left_head(rig), period=rig.loop.period_ns * 1e-9, break_link=lambda head: adapter.kill())


def test_the_contract_is_a_fixture_of_the_shipped_pytest_plugin(backend_contract) -> None:
    backend_contract.board(_sim_board("sim://board/left"))


def test_usb_board_keeps_the_contract_through_pyusb_and_survives_an_unplug() -> None:
    device = SimUsbDevice(lambda: make_device("seed=3"))

    def make() -> VisionBoard:
        context = mock_context("left", shared={})
        context.shared["usb_backend"] = SimUsbBackend([device])  # pyusb's core, this simulated device
        return open_board("usb://1209:0001", context)

    check_board(make, break_link=lambda board: device.unplug())
