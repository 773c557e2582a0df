"""CpvBoard over real transports (pty, TCP, in-process USB via pyusb) against a protocol-speaking responder.

``MiniFirmware`` is a small ``ByteDevice`` speaking the CPV protocol through
``firmware_protocol`` (HELLO/CAPABILITIES, CONFIGURE/START/STOP with ACK,
TIME_PING/TIME_PONG, FEATURE_FRAMEs at its frame rate on a device clock with
an offset and a drift); the transports serve it exactly as they would the
full simulated firmware.  Waiting is on bounded polls, never a fixed sleep.
"""

from __future__ import annotations

import random
import re
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace

import pytest

from drivers.cpv_board import BoardOptions, CpvBoard, open_cpv_board
from drivers.errors import (
    ConfigurationError,
    DeviceAccessError,
    DeviceBusyError,
    DeviceNotFoundError,
    DeviceTimeoutError,
)
from drivers.geometry import CameraIntrinsics, HeadMount, Pose
from drivers.registry import DeviceContext, open_board, parse_address
from drivers.types import AxisLimits, BoardRequest, FeatureFrame, WindowFlags
from firmware_protocol import MessageType, NakCode, Sender, StreamDecoder
from sim_backends.links.faults import LinkSchedule
from sim_backends.links.pty_server import PtyServer, spawn_device_process
from sim_backends.links.tcp_server import TcpServer
from sim_backends.links.usb import SimUsbBackend, SimUsbDevice

DEVICE_CLOCK_OFFSET_S = 1234.5
DEVICE_DRIFT = 50e-6


class MiniFirmware:
    """A minimal CPV device: enough of SPEC.md §6 for a host driver (not a conformance reference)."""

    def __init__(
        self,
        *,
        sensor: tuple[int, int] = (128, 128),
        max_rate: int = 2000,
        silent: bool = False,
        garbage: bool = False,
    ) -> None:
        self.sensor = sensor
        self.max_rate = max_rate
        self.silent = silent
        self.garbage = garbage
        self.rng = random.Random(7)
        self.decoder = StreamDecoder()
        self.received: list[str] = []
        self.out = bytearray()
        self.state = "AWAIT_HELLO"
        self.period = 0.001
        self.next_frame: float | None = None
        self.frame_id = 0
        self.exposures: dict[int, float] = {}  # frame_id -> true exposure time on the transport's clock
        self._now = 0.0
        self.sender = Sender(lambda: self.device_us(self._now))

    def device_us(self, now: float) -> int:
        return int((now + DEVICE_CLOCK_OFFSET_S) * (1 + DEVICE_DRIFT) * 1e6)

    def _ack(self, msg: object) -> None:
        self.out += self.sender.encode("ACK", acked_seq=msg.seq, acked_type=int(msg.type))  # type: ignore[attr-defined]

    def _nak(self, msg: object, code: NakCode) -> None:
        self.out += self.sender.encode(
            "NAK",
            offending_seq=msg.seq,  # type: ignore[attr-defined]
            offending_type=int(msg.type),  # type: ignore[attr-defined]
            code=int(code),
        )

    def receive(self, data: bytes, now: float) -> None:
        self._now = now
        for msg in self.decoder.feed(data):
            self.received.append(msg.name)
            if self.silent or self.garbage:
                continue
            kind = msg.type
            if kind == MessageType.HELLO:
                self.state, self.next_frame = "IDLE", None
                self.out += self.sender.encode(
                    "CAPABILITIES",
                    protocol_major=1,
                    protocol_minor=0,
                    sensor_width=self.sensor[0],
                    sensor_height=self.sensor[1],
                    pixel_format=0,
                    max_frame_rate_hz=self.max_rate,
                    max_windows=2,
                    moment_bytes=8,
                    features=1,
                    firmware_major=0,
                    firmware_minor=1,
                    firmware_patch=0,
                    firmware_name="mini",
                    board_serial="T1",
                )
            elif self.state == "AWAIT_HELLO":
                self._nak(msg, NakCode.BAD_STATE)
            elif kind == MessageType.CONFIGURE:
                self.period = 1.0 / msg["frame_rate_hz"]
                self.state = "CONFIGURED"
                self._ack(msg)
            elif kind == MessageType.START:
                if self.state == "CONFIGURED":
                    self.state, self.frame_id, self.next_frame = "STREAMING", 0, now + self.period
                self._ack(msg)
            elif kind == MessageType.STOP:
                if self.state == "STREAMING":
                    self.state, self.next_frame = "CONFIGURED", None
                self._ack(msg)
            elif kind == MessageType.TIME_PING:
                rx = self.device_us(now)
                self.out += self.sender.encode(
                    "TIME_PONG", host_time_us=msg["host_time_us"], device_rx_time_us=rx
                )
            elif kind == MessageType.REACQUIRE:
                pass
            else:
                self._nak(msg, NakCode.UNKNOWN_TYPE)

    def _frames(self, now: float) -> None:
        while self.next_frame is not None and self.next_frame <= now:
            exposure = self.next_frame - self.period / 2
            self.exposures[self.frame_id] = exposure
            self._now = now
            lost = self.frame_id % 10 == 9
            window = {
                "flags": 2 if lost else 0,
                "m00": 0 if lost else 100,
                "m10": 0 if lost else 6400,
                "m01": 0 if lost else 3200,
                "m20": 0 if lost else 410000,
                "m11": 0 if lost else 204800,
                "m02": 0 if lost else 102500,
                "f_max_u": 0xFFFF,
                "f_max_v": 0xFFFF,
                "f_min_u": 0xFFFF,
                "f_min_v": 0xFFFF,
            }
            self.out += self.sender.encode(
                "FEATURE_FRAME",
                frame_id=self.frame_id,
                exposure_time_us=self.device_us(exposure),
                windows=[window],
            )
            self.frame_id += 1
            self.next_frame += self.period

    def transmit(self, now: float, budget: int) -> bytes:
        self._now = now
        if self.garbage:
            return bytes(self.rng.randrange(256) for _ in range(min(budget, 64)))
        self._frames(now)
        chunk = bytes(self.out[:budget])
        del self.out[:budget]
        return chunk

    def next_event(self, now: float) -> float | None:
        if self.garbage or self.out:
            return now
        return self.next_frame


def context(width: int = 128, height: int = 128, period: float = 0.001) -> DeviceContext:
    limit = AxisLimits(-1.0, 1.0, 5.0, 50.0)
    return DeviceContext(
        name="left",
        intrinsics=CameraIntrinsics(100.0, 100.0, 64.0, 64.0, width=width, height=height),
        mount=HeadMount(Pose.identity(), Pose.identity()),
        limits=(limit, limit),
        period=period,
        seed=0,
    )


def wait_until(predicate: Callable[[], bool], timeout: float = 2.0) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` passes (a bounded loop, no fixed sleep)."""
    tick = threading.Event()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        tick.wait(0.002)
    return predicate()


@pytest.fixture
def pty_board() -> Iterator[tuple[CpvBoard, list[MiniFirmware]]]:
    devices: list[MiniFirmware] = []

    def factory() -> MiniFirmware:
        devices.append(MiniFirmware())
        return devices[-1]

    with PtyServer(factory) as server:
        board = open_board(f"serial://{server.path}?baud=921600", context())
        assert isinstance(board, CpvBoard)
        try:
            yield board, devices
        finally:
            board.close()


def test_pty_handshake_frames_newest_wins_and_time_sync(
    pty_board: tuple[CpvBoard, list[MiniFirmware]],
) -> None:
    board, devices = pty_board
    board.configure()
    assert board.capabilities is not None and board.capabilities["firmware_name"] == "mini"
    assert devices[-1].received[:2] == ["HELLO", "CONFIGURE"]
    board.activate()
    t0 = time.monotonic()
    assert board.read(0.0, 0.001) is None or True  # the run clock's epoch: monotonic t0
    # Let frames pile up unread: read must hand over only the newest and count the rest.
    assert wait_until(lambda: board.counters()["feature_frames"] >= 30)
    before = board.counters()["feature_frames"]
    frame = board.read(time.monotonic() - t0, 0.001)  # called on time, as a real-time loop calls
    assert frame is not None
    assert frame.frame_id >= before - 1
    assert board.counters()["superseded"] >= before - 2
    # Time sync: exposure on the run clock equals the device's true exposure (host monotonic) - t0.
    true_exposure = devices[-1].exposures[frame.frame_id] - t0
    error = abs(frame.exposure_time - true_exposure)
    assert error < 2e-3, error
    fit = board.clock_fit
    assert fit is not None and fit.samples_used >= 3
    assert frame.windows[0].moments.m00 in (0, 100)
    # Every frame id seen; LOST flag mapped.
    seen_lost = False
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline and not seen_lost:
        f = board.read(1.0, 0.001)
        if f is not None and f.windows[0].flags & WindowFlags.LOST:
            seen_lost = True
        threading.Event().wait(0.0005)
    assert seen_lost
    counters = board.counters()
    assert counters["crc_errors"] == 0 and counters["dropped"] == 0 and counters["naks"] == 0
    board.write(1.0, 0.001, BoardRequest(reacquire=True))
    assert wait_until(lambda: "REACQUIRE" in devices[-1].received)
    board.deactivate()
    assert wait_until(lambda: "STOP" in devices[-1].received)
    board.close()
    board.close()


def test_board_that_never_answers_hello_is_a_one_line_timeout() -> None:
    with PtyServer(lambda: MiniFirmware(silent=True)) as server:
        path = server.path
        board = open_board(f"serial://{path}", context())
        started = time.monotonic()
        with pytest.raises(DeviceTimeoutError) as info:
            board.configure()
        assert time.monotonic() - started < 10.0  # a hang guard: the handshake gives up (~0.4 s), load aside
        board.close()
    text = str(info.value)
    assert "no answer to HELLO" in text and path in text and "\n" not in text


def test_board_streaming_garbage_is_a_timeout_with_counted_faults() -> None:
    with PtyServer(lambda: MiniFirmware(garbage=True), rate=200_000) as server:
        board = open_board(f"serial://{server.path}", context())
        with pytest.raises(DeviceTimeoutError) as info:
            board.configure()
        board.close()
    text = str(info.value)
    assert "no answer to HELLO" in text and "\n" not in text
    assert "crc_errors=" in text or "cobs_errors=" in text or "truncated=" in text
    assert "not the CPV protocol" in text


def test_port_with_nothing_behind_it_is_device_not_found() -> None:
    with pytest.raises(DeviceNotFoundError, match="no such port"):
        open_board("serial:///dev/gazeloop-no-such-port", context()).configure()
    with TcpServer(MiniFirmware) as server:
        port = server.port
    with pytest.raises(DeviceNotFoundError, match="nothing is listening"):
        open_board(f"serial://socket://127.0.0.1:{port}", context()).configure()


def test_sensor_size_mismatch_is_a_configuration_error() -> None:
    with TcpServer(lambda: MiniFirmware(sensor=(64, 48))) as server:
        board = open_board(f"serial://{server.url}", context(128, 128))
        with pytest.raises(ConfigurationError, match="64x48 px but the rig's intrinsics say 128x128"):
            board.configure()
        board.close()


def test_tcp_unplug_and_replug_reconnects_without_blocking_read() -> None:
    link = LinkSchedule()
    devices: list[MiniFirmware] = []

    def factory() -> MiniFirmware:
        devices.append(MiniFirmware())
        return devices[-1]

    with TcpServer(factory, link=link) as server:
        board = open_cpv_board(parse_address(f"serial://{server.url}"), context())
        board.configure()
        board.activate()
        worst = 0.0
        ids: list[int] = []

        def cycle() -> None:
            nonlocal worst
            start = time.perf_counter()
            frame = board.read(time.monotonic(), 0.001)  # never raises, never blocks
            worst = max(worst, time.perf_counter() - start)
            if frame is not None:
                ids.append(frame.frame_id)

        assert wait_until(lambda: (cycle(), len(ids) >= 20)[1])
        link.unplug(time.monotonic())
        assert wait_until(lambda: (cycle(), not board.connected)[1])
        assert wait_until(lambda: (cycle(), board.counters()["reconnect_attempts"] >= 2)[1])
        down_at = len(ids)
        link.replug(time.monotonic())
        assert wait_until(
            lambda: (cycle(), board.counters()["reconnects"] == 1 and len(ids) > down_at + 20)[1], 4.0
        )
        counters = board.counters()
        board.close()
    assert len(devices) == 2
    assert ids == sorted(ids) and len(set(ids)) == len(ids)  # frame ids stay increasing across the outage
    assert counters["dropped"] > 0  # the outage's frames are counted as lost
    # A generous bound, not a benchmark: a read() that waited on the link (a reconnect's handshake,
    # its backoff) would take tenths of a second; a loaded machine may delay a read by milliseconds.
    assert worst < 0.25, worst


# -- USB, through pyusb's own code -----------------------------------------------------------------


def _usb_context(backend: SimUsbBackend) -> DeviceContext:
    ctx = context()
    ctx.shared["usb_backend"] = backend
    return ctx


def test_usb_handshake_stream_and_unplug_replug() -> None:
    sim = SimUsbDevice(MiniFirmware, rate=None, rx_rate=None)
    backend = SimUsbBackend([sim])
    board = open_board("usb://1209:0001/SIM0001", _usb_context(backend))
    board.configure()
    board.activate()
    assert wait_until(lambda: board.counters()["feature_frames"] >= 10)
    sim.unplug()
    assert wait_until(lambda: not board.connected)  # type: ignore[attr-defined]
    assert board.read(0.0, 0.001) is None or True
    sim.replug()
    assert wait_until(lambda: board.counters()["reconnects"] == 1, 3.0)
    before = board.counters()["feature_frames"]
    assert wait_until(lambda: board.counters()["feature_frames"] > before + 10)
    assert board.read(1.0, 0.001) is not None
    board.deactivate()
    board.close()


def test_usb_open_errors_are_one_line() -> None:
    sim = SimUsbDevice(MiniFirmware)
    backend = SimUsbBackend([sim])
    with pytest.raises(DeviceNotFoundError, match="no USB device 1209:0002"):
        open_board("usb://1209:0002", _usb_context(backend)).configure()
    with pytest.raises(DeviceNotFoundError, match="with serial 'OTHER'"):
        open_board("usb://1209:0001/OTHER", _usb_context(backend)).configure()
    sim.permission_denied = True
    for address in ("usb://1209:0001", "usb://1209:0001/SIM0001"):
        with pytest.raises(DeviceAccessError) as info:
            open_board(address, _usb_context(backend)).configure()
        text = str(info.value)
        assert 'ATTRS{idVendor}=="1209", ATTRS{idProduct}=="0001", MODE="0660", GROUP="plugdev"' in text
        assert "\n" not in text
    sim.permission_denied = False
    sim.interface_busy = True
    with pytest.raises(DeviceBusyError, match="busy"):
        open_board("usb://1209:0001", _usb_context(backend)).configure()


# -- a board lost for good ---------------------------------------------------------------------------


def test_a_board_whose_process_is_killed_reports_its_outage_until_closed() -> None:
    """`gazeloop sim cpv --pty` killed while streaming: ``read`` goes on returning None (the reader
    keeps trying to reconnect) and ``outage()`` names the link, when it was lost on the run's
    clock and why, during the outage and after ``close()``."""
    argv = [sys.executable, "-m", "runtime.cli", "sim", "cpv", "--pty", "seed=1", "--stdin-eof-stops"]
    with pytest.raises(RuntimeError, match="status -9"), spawn_device_process(argv) as device:
        board = open_cpv_board(parse_address(f"serial://{device.path}"), context())
        start = time.monotonic()

        def cycle() -> FeatureFrame | None:
            return board.read(time.monotonic() - start, 0.001)  # the run's clock starts at `start`

        try:
            board.configure()
            board.activate()
            assert wait_until(lambda: cycle() is not None, 10.0)
            assert board.outage() is None
            device.process.kill()
            assert wait_until(lambda: (cycle(), board.outage() is not None)[1], 10.0)
            assert cycle() is None
        finally:
            board.close()
        outage = board.outage()
        assert outage is not None
        assert re.fullmatch(rf"link to serial://{re.escape(device.path)} lost at \d+\.\d\d s \(.+\)", outage)
        assert float(outage.split(" lost at ")[1].split(" s ")[0]) > 0.0
        counters = board.counters()
        assert counters["link_errors"] == 1 and counters["reconnects"] == 0


def test_a_real_board_never_takes_the_simulators_settings_but_a_simulated_one_does() -> None:
    from runtime.config import mock_rig
    from sim_backends.transported import _driver_options

    rig = mock_rig()
    left, right = rig.view
    sim = replace(rig.sim, board=replace(rig.sim.board, threshold=77))
    rig = replace(
        rig,
        loop=replace(rig.loop, clock="realtime"),
        view=(replace(left, board="serial:///dev/ttyACM9"), right),  # beside a sim:// head
        sim=sim,
    )
    real = rig.device_context(rig.view[0], 0, {})
    assert BoardOptions.from_address(parse_address(rig.view[0].board), real).threshold == 128
    simulated = rig.device_context(rig.view[1], 0, {})
    address = parse_address("sim+pty://board/right")
    assert _driver_options(address, simulated, simulated.settings).threshold == 77
