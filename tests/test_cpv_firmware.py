"""The simulated CPV board firmware, driven in process by a scripted host speaking firmware_protocol."""

from __future__ import annotations

import itertools
import math
import os
import struct
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from drivers.cpv_chip import NO_FRONTIER, WindowTracker, frontier_points, mask_keep, unpack_rows
from drivers.cpv_emulator import CpvEmulator
from drivers.mock_geometry import MOCK_INTRINSICS
from drivers.types import EpipolarMask
from firmware_protocol import (
    REFUSAL_COUNTER,
    DeviceState,
    Message,
    MessageType,
    NakCode,
    StreamDecoder,
    WindowFlags,
    clauses,
    crc32,
    encode,
    fit_clock,
    message,
    sync_sample,
)
from firmware_protocol.cobs import encode as cobs_encode
from firmware_protocol.mask_update import mask_update_fields
from sim_backends.cpv_firmware import (
    SimCpvFirmware,
    make_device,
    request_priority,
    serve,
)
from sim_backends.links import ByteDevice
from sim_backends.settings import ObstacleSettings, SimSettings

FULL = {"x0": 0, "y0": 0, "x1": 128, "y1": 128}


class Host:
    """A scripted host on a virtual clock: sends frames, pumps the device as a transport would."""

    def __init__(self, device: SimCpvFirmware, *, budget: int = 1 << 16, step_s: float | None = None) -> None:
        self.dev = device
        self.decoder = StreamDecoder()
        self.t = 0.0
        self.seq = 0
        self.budget = budget
        self.step_s = step_s  # a fixed polling period (a rate-limited link) instead of next_event
        self.received: list[tuple[float, Message]] = []
        self.max_chunk = 0

    def send_bytes(self, data: bytes) -> None:
        self.dev.receive(data, self.t)

    def frame(self, kind: str, *, version: tuple[int, int] = (1, 0), **fields: Any) -> bytes:
        msg = message(kind, seq=self.seq, device_time_us=int(self.t * 1e6), version=version, **fields)
        self.seq = (self.seq + 1) & 0xFFFF
        return encode(msg)

    def send(self, kind: str, **fields: Any) -> int:
        """Send one message; returns its seq."""
        seq = self.seq
        self.send_bytes(self.frame(kind, **fields))
        return seq

    def pump(self, duration_s: float) -> list[Message]:
        """Run the link for ``duration_s``; the messages that arrived."""
        until = self.t + duration_s
        got: list[Message] = []
        while True:
            if self.step_s is None:
                event = self.dev.next_event(self.t)
                if event is None or event > until:
                    break
                self.t = max(self.t, event)
            elif self.t + self.step_s > until:
                break
            else:
                self.t += self.step_s
            data = self.dev.transmit(self.t, self.budget)
            assert len(data) <= self.budget
            self.max_chunk = max(self.max_chunk, len(data))
            for msg in self.decoder.feed(data):
                self.received.append((self.t, msg))
                got.append(msg)
        self.t = until
        return got

    def hello(self) -> Message:
        self.send("HELLO", protocol_major=1, protocol_minor=0, host_time_us=int(self.t * 1e6))
        (caps,) = [m for m in self.pump(0.005) if m.type == MessageType.CAPABILITIES]
        return caps

    def configure(
        self, *, rate: int = 1000, mode: int = 1, dilation: int = 3, windows: Any = (FULL,)
    ) -> Message:
        self.send(
            "CONFIGURE",
            threshold=128,
            frame_rate_hz=rate,
            self_window_mode=mode,
            dilation_px=dilation,
            windows=list(windows),
        )
        return self.answer()

    def answer(self, within_s: float = 0.050) -> Message:
        """The one ACK/NAK within ``within_s`` (C7.2: 50 ms)."""
        answers = [m for m in self.pump(within_s) if m.type in (MessageType.ACK, MessageType.NAK)]
        assert len(answers) == 1, answers
        return answers[0]


def frames(msgs: list[Message]) -> list[Message]:
    return [m for m in msgs if m.type == MessageType.FEATURE_FRAME]


def naks(msgs: list[Message]) -> list[tuple[int, int, NakCode]]:
    return [
        (m["offending_seq"], m["offending_type"], NakCode(m["code"]))
        for m in msgs
        if m.type == MessageType.NAK
    ]


def state_of(host: Host) -> DeviceState:
    return host.dev.state


def streaming_host(**kw: Any) -> Host:
    host = Host(make_device("seed=1"))
    host.hello()
    assert host.configure(**kw).type == MessageType.ACK
    host.send("START")
    assert host.answer(0.0).type == MessageType.ACK  # answered at once, before any frame
    return host


# ---------------------------------------------------------------------- handshake and session


def test_is_a_byte_device_and_is_silent_before_hello() -> None:
    dev = make_device()
    assert isinstance(dev, ByteDevice)
    assert dev.next_event(0.0) == 0.0
    assert dev.transmit(0.0, 100) == b"\x00"  # C6.1: one 0x00 after reset
    assert dev.next_event(5.0) is None  # and nothing else unprompted
    assert dev.transmit(5.0, 100) == b""


def test_hello_gets_capabilities() -> None:
    host = Host(make_device("seed=7", "view=right", "max_frame_rate=1500"))
    caps = host.hello()
    assert caps["firmware_name"] == "gazeloop-sim"
    assert caps["board_serial"] == "SIM-RIGHT-7"
    assert (caps["sensor_width"], caps["sensor_height"], caps["pixel_format"]) == (128, 128, 0)
    assert (caps["max_frame_rate_hz"], caps["max_windows"], caps["moment_bytes"], caps["features"]) == (
        1500,
        4,
        4,
        7,
    )
    assert (caps["protocol_major"], caps["protocol_minor"]) == (1, 1)
    assert caps.version == (1, 1) and caps["hello_seq"] == 0
    assert host.dev.state == DeviceState.IDLE


def test_capabilities_name_the_hello_they_answer() -> None:
    """C6.10 (1.1): a resent HELLO's answer is told from the first one's by hello_seq."""
    host = Host(make_device())
    host.seq = 0x7FFE
    for _ in range(3):
        host.send("HELLO", protocol_major=1, protocol_minor=0, host_time_us=0)
    caps = [m for m in host.pump(0.005) if m.type == MessageType.CAPABILITIES]
    assert [m["hello_seq"] for m in caps] == [0x7FFE, 0x7FFF, 0x8000]


def test_a_v1_1_host_is_served_as_a_v1_0_one_is() -> None:
    host = Host(make_device())
    host.send("HELLO", version=(1, 1), protocol_major=1, protocol_minor=1, host_time_us=0)
    assert [m.type for m in host.pump(0.005)] == [MessageType.CAPABILITIES]


def test_full_session_timing_sequence_and_heartbeat() -> None:
    host = streaming_host()
    ack_time = host.received[-1][0]
    got = host.pump(1.0)
    ff = frames(got)
    assert len(ff) >= 990
    ids = [m["frame_id"] for m in ff]
    assert ids == list(range(len(ids)))  # C7.4: +1 per frame, starting at 0 (C6.5)
    exposures = [m["exposure_time_us"] for m in ff]
    assert all(b > a for a, b in itertools.pairwise(exposures))
    period = (exposures[-1] - exposures[0]) / (len(exposures) - 1)
    assert abs(period - 1000.0) < 10.0  # within 1 % (C7.4)
    for m in ff:
        assert m["exposure_time_us"] <= m.device_time_us <= m["exposure_time_us"] + 1000  # C7.8, C7.4
    assert ff[0].device_time_us - ack_time * 1e6 <= 20_000  # C7.5
    seqs = [m.seq for _, m in host.received]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # C3.3: no gaps
    status = [m for m in got if m.type == MessageType.STATUS]
    times = [m.device_time_us for m in status]
    assert len(status) >= 9 and max(b - a for a, b in itertools.pairwise(times)) <= 100_000  # C7.6
    assert all(m["state"] == DeviceState.STREAMING and m["frames_dropped"] == 0 for m in status)
    assert ff[0]["windows"][0]["flags"] == WindowFlags.REACQUIRING
    assert all(not m["windows"][0]["flags"] & WindowFlags.LOST for m in ff)  # the target is tracked


def test_start_and_stop_are_idempotent() -> None:
    host = streaming_host()
    host.pump(0.010)
    host.send("START")
    ack = host.answer()
    assert ack.type == MessageType.ACK and ack["acked_type"] == MessageType.START
    before = frames(host.pump(0.010))
    last_id = before[-1]["frame_id"]
    stop_seq = host.send("STOP")
    got = host.pump(0.050)
    kinds = [m.type for m in got]
    ack_index = kinds.index(MessageType.ACK)
    assert got[ack_index]["acked_seq"] == stop_seq
    assert MessageType.FEATURE_FRAME not in kinds[ack_index:]  # C7.5: nothing after STOP's ACK
    assert frames(got)[0]["frame_id"] == last_id + 1  # the frames in progress were still sent (C6.6)
    assert host.dev.state == DeviceState.CONFIGURED
    host.send("STOP")
    assert host.answer().type == MessageType.ACK
    assert not frames(host.pump(0.1))
    host.send("START")
    assert host.answer(0.0).type == MessageType.ACK
    assert frames(host.pump(0.01))[0]["frame_id"] == 0  # a new stream restarts its ids


def test_hello_while_streaming_resets_to_idle() -> None:
    host = streaming_host()
    host.pump(0.005)
    host.hello()
    assert host.dev.state == DeviceState.IDLE
    host.pump(0.002)
    assert not frames(host.pump(0.05))
    host.send("START")
    assert naks(host.pump(0.01))[0][2] == NakCode.BAD_STATE


# ---------------------------------------------------------------------- refusals


def corrupt_crc(wire: bytes) -> bytes:
    from firmware_protocol.cobs import decode

    raw = bytearray(decode(wire[:-1]))
    raw[-1] ^= 0x01
    return cobs_encode(bytes(raw)) + b"\x00"


def test_bad_crc_is_nakked_and_changes_nothing() -> None:
    host = streaming_host()
    host.pump(0.005)
    seq = host.seq
    host.send_bytes(corrupt_crc(host.frame("STOP")))  # a damaged STOP must not stop anything
    got = host.pump(0.005)
    assert naks(got) == [(seq, MessageType.STOP, NakCode.BAD_CRC)]
    assert host.dev.state == DeviceState.STREAMING
    assert len(frames(got)) >= 4
    status = [m for m in host.pump(0.1) if m.type == MessageType.STATUS][-1]
    assert status["rx_crc_errors"] == 1 and status["naks_sent"] == 1


def test_damaged_nak_rate_limit_counts_every_frame() -> None:
    host = Host(make_device())
    host.hello()
    for _ in range(10):
        host.send_bytes(corrupt_crc(host.frame("STOP")))
    got = host.pump(0.002)
    assert len(naks(got)) == 1  # C6.12: one per ms
    host.send_bytes(corrupt_crc(host.frame("STOP")))
    assert len(naks(host.pump(0.001))) == 1
    assert host.dev.counters["rx_crc_errors"] == 11


def test_how_the_link_splits_host_bytes_changes_nothing() -> None:
    # A TCP or pty read may cut the host's stream anywhere: one call, byte by byte or at random
    # points, the board sees the same frames, answers the same and counts the same damage.
    def run(cuts: Any) -> tuple[list[tuple[int, str]], dict[str, int]]:
        host = Host(make_device())
        host.hello()
        host.pump(0.002)
        stream = b"".join(
            (
                host.frame("TIME_PING", host_time_us=1),
                corrupt_crc(host.frame("STOP")),
                b"\x00\x00",  # empty frames
                b"\x01" * 400 + b"\x00",  # oversized
                host.frame("TIME_PING", host_time_us=2),
            )
        )
        points = [0, *cuts(len(stream)), len(stream)]
        for a, b in itertools.pairwise(points):
            host.send_bytes(stream[a:b])
        answers = [(m.seq, m.name) for m in host.pump(0.005)]
        return answers, {k: host.dev.counters[k] for k in ("rx_crc_errors", "rx_framing_errors", "naks_sent")}

    rng = np.random.default_rng(7)
    whole = run(lambda n: [])
    assert whole[1] == {"rx_crc_errors": 1, "rx_framing_errors": 1, "naks_sent": 1}  # one NAK per ms
    assert [name for _, name in whole[0]] == ["TIME_PONG", "NAK", "TIME_PONG"]
    assert run(lambda n: range(1, n)) == whole
    for _ in range(5):
        assert run(lambda n: sorted(rng.choice(np.arange(1, n), size=8, replace=False).tolist())) == whole


@pytest.mark.parametrize(
    ("wire_of", "code"),
    [
        (lambda h: b"\x03ab\x00", NakCode.BAD_LENGTH),  # 2 bytes: truncated (C6.11)
        (lambda h: b"\x05\x01\x02\x00", NakCode.BAD_CRC),  # a COBS code past the end
        (lambda h: b"\x01" * 400 + b"\x00", NakCode.OVERSIZED),  # C1.5
        (lambda h: h.frame("HELLO", protocol_major=1, protocol_minor=0, host_time_us=0)[:12] + b"\x00", None),
    ],
)
def test_damaged_and_short_frames(wire_of: Any, code: NakCode | None) -> None:
    host = Host(make_device())
    host.hello()
    host.pump(0.002)
    host.send_bytes(wire_of(host))
    got = naks(host.pump(0.005))
    assert len(got) == 1
    if code is not None:
        assert got[0][2] == code
    assert host.dev.state == DeviceState.IDLE
    host.send("TIME_PING", host_time_us=1)  # the next frame is unaffected (C1.3)
    assert [m.type for m in host.pump(0.005)] == [MessageType.TIME_PONG]


def test_oversized_nak_names_the_frame_and_the_device_recovers() -> None:
    host = Host(make_device())
    host.hello()
    host.pump(0.002)
    big = message(
        "CONFIGURE", seq=0x1234, threshold=1, frame_rate_hz=1, self_window_mode=0, dilation_px=0, windows=[]
    )
    frame = encode(big)[:-1] + b"\x01" * 300 + b"\x00"
    host.send_bytes(frame[:100])
    host.send_bytes(frame[100:])
    assert naks(host.pump(0.005)) == [(0x1234, MessageType.CONFIGURE, NakCode.OVERSIZED)]
    assert host.configure().type == MessageType.ACK


def test_unknown_types_versions_and_lengths() -> None:
    host = Host(make_device())
    host.hello()
    body = struct.pack("<BBHQ", 0x10, 0x2A, 77, 0)  # unknown host-to-device type 0x2A
    host.send_bytes(cobs_encode(body + struct.pack("<I", crc32(body))) + b"\x00")
    assert naks(host.pump(0.005)) == [(77, 0x2A, NakCode.UNKNOWN_TYPE)]
    host.send("ACK", acked_seq=1, acked_type=3)  # a device-to-host type (C6.11)
    assert naks(host.pump(0.005))[0][2] == NakCode.UNKNOWN_TYPE
    wire = host.frame("START", version=(2, 0))
    host.send_bytes(wire)
    assert naks(host.pump(0.005))[0][2] == NakCode.UNSUPPORTED_VERSION
    body = struct.pack("<BBHQ", 0x10, 0x05, 9, 0) + b"\x01\x02"  # TIME_PING with a 2-byte payload
    host.send_bytes(cobs_encode(body + struct.pack("<I", crc32(body))) + b"\x00")
    assert naks(host.pump(0.005)) == [(9, 0x05, NakCode.BAD_LENGTH)]
    host.send_bytes(host.frame("HELLO", version=(2, 0), protocol_major=2, protocol_minor=0, host_time_us=0))
    assert naks(host.pump(0.005))[0][2] == NakCode.UNSUPPORTED_VERSION  # the header decides (C5.1)
    assert host.dev.state == DeviceState.IDLE


def test_a_hello_whose_payload_major_disagrees_with_its_header_is_bad_value() -> None:
    """C6.2: the header's version is checked (C5.1); protocol_major must repeat it, else BAD_VALUE."""
    host = streaming_host()
    seq = host.send("HELLO", protocol_major=2, protocol_minor=0, host_time_us=0)  # the header says 1.0
    assert naks(host.pump(0.005)) == [(seq, 0x01, NakCode.BAD_VALUE)]
    assert host.dev.state == DeviceState.STREAMING  # refused: changes nothing
    host.send("HELLO", protocol_major=1, protocol_minor=3, host_time_us=0)  # the minor only informs
    assert [m.type for m in host.pump(0.005) if m.type != MessageType.FEATURE_FRAME] == [
        MessageType.CAPABILITIES
    ]


def test_status_counts_every_intact_refusal_by_its_code() -> None:
    """C6.11 (1.1): STATUS counts refused intact frames per NAK code, not only the NAKs sent."""
    host = Host(make_device())
    host.hello()
    host.send("START")  # IDLE: BAD_STATE
    host.pump(0.005)
    host.configure(rate=0)  # BAD_VALUE
    body = struct.pack("<BBHQ", 0x11, 0x2A, 77, 0)  # unknown type
    host.send_bytes(cobs_encode(body + struct.pack("<I", crc32(body))) + b"\x00")
    body = struct.pack("<BBHQ", 0x11, 0x05, 9, 0) + b"\x01"  # TIME_PING of 1 byte: BAD_LENGTH
    host.send_bytes(cobs_encode(body + struct.pack("<I", crc32(body))) + b"\x00")
    host.send_bytes(host.frame("START", version=(2, 0)))  # UNSUPPORTED_VERSION
    assert len(naks(host.pump(0.005))) == 3
    assert host.configure(mode=0).type == MessageType.ACK
    host.send("RAW_REQUEST")
    host.send("RAW_REQUEST")  # BUSY
    assert len(naks(host.pump(0.005))) == 1
    (status, *_) = [m for m in host.pump(0.6) if m.type == MessageType.STATUS]
    assert status.version == (1, 1)
    counted = {k: status[k] for k in REFUSAL_COUNTER.values()}
    assert counted == {
        "rx_unknown_type": 1,
        "rx_bad_length": 1,
        "rx_bad_value": 1,
        "rx_bad_state": 1,
        "rx_bad_version": 1,
        "rx_busy": 1,
    }
    assert status["naks_sent"] == 6 and status["rx_crc_errors"] == status["rx_framing_errors"] == 0


def test_newer_minor_version_is_read_as_far_as_known() -> None:
    host = Host(make_device())
    body = struct.pack("<BBHQ", 0x13, 0x01, 5, 0) + struct.pack("<BBQ", 1, 3, 0) + b"future fields"
    host.send_bytes(cobs_encode(body + struct.pack("<I", crc32(body))) + b"\x00")
    assert [m.type for m in host.pump(0.005)] == [MessageType.CAPABILITIES]  # C5.2


def test_state_table_refusals() -> None:
    host = Host(make_device())
    host.pump(0.001)
    for kind, fields in (
        (
            "CONFIGURE",
            {"threshold": 1, "frame_rate_hz": 1, "self_window_mode": 0, "dilation_px": 0, "windows": [FULL]},
        ),
        ("START", {}),
        ("STOP", {}),
        ("TIME_PING", {"host_time_us": 0}),
        ("RAW_REQUEST", {}),
        ("REACQUIRE", {"window": 0}),
    ):
        host.send(kind, **fields)
        assert naks(host.pump(0.005))[0][2] == NakCode.BAD_STATE, kind  # C6.3
    host.hello()
    host.send("START")
    assert naks(host.pump(0.005))[0][2] == NakCode.BAD_STATE  # IDLE
    assert host.configure(rate=5000).type == MessageType.NAK  # above max_frame_rate
    assert host.configure(windows=[{"x0": 0, "y0": 0, "x1": 129, "y1": 10}])["code"] == NakCode.BAD_VALUE
    assert host.configure(windows=[])["code"] == NakCode.BAD_VALUE
    assert host.configure(mode=3)["code"] == NakCode.BAD_VALUE
    assert host.dev.state == DeviceState.IDLE
    assert host.configure(mode=1).type == MessageType.ACK
    assert host.configure(rate=0)["code"] == NakCode.BAD_VALUE
    assert host.dev.state == DeviceState.CONFIGURED  # config kept (C6.4)
    host.send("MASK_UPDATE", **mask_fields(0, 0))  # 2D mode: no masks
    assert naks(host.pump(0.005))[0][2] == NakCode.BAD_STATE
    host.send("REACQUIRE", window=4)
    assert naks(host.pump(0.005))[0][2] == NakCode.BAD_VALUE
    host.send("START")
    host.answer(0.0)
    assert host.configure()["code"] == NakCode.BAD_STATE  # STREAMING
    host.send("RAW_REQUEST")
    host.send("RAW_REQUEST")
    assert naks(host.pump(0.005))[0][2] == NakCode.BUSY  # C6.8


def test_fault_state() -> None:
    host = streaming_host()
    host.pump(0.005)
    host.dev.inject_fault(host.t)
    got = host.pump(1.0)
    assert not frames(got[1:])
    assert [m["state"] for m in got if m.type == MessageType.STATUS][-1] == DeviceState.FAULT
    host.send("START")
    assert naks(host.pump(0.005))[0][2] == NakCode.BAD_STATE
    host.send("TIME_PING", host_time_us=3)
    assert [m.type for m in host.pump(0.005)] == [MessageType.TIME_PONG]
    host.hello()
    assert host.dev.state == DeviceState.FAULT  # the fault persists (C6.2)
    host.dev.clear_fault()
    host.hello()
    assert host.dev.state == DeviceState.IDLE


# ---------------------------------------------------------------------- time sync


def test_time_sync_recovers_offset_and_drift() -> None:
    offset_s, drift_ppm = 12.5, 50.0
    host = Host(make_device(f"offset_s={offset_s}", f"drift_ppm={drift_ppm}"))
    host.hello()
    samples = []
    delay = 200e-6  # symmetric one-way link delay, s
    for _ in range(40):
        t0 = host.t
        host.t += delay
        host.send("TIME_PING", host_time_us=round(t0 * 1e6))
        (pong,) = [m for m in host.pump(0.0) if m.type == MessageType.TIME_PONG] or [None]
        assert pong is not None and pong["host_time_us"] == round(t0 * 1e6)
        assert pong.device_time_us - pong["device_rx_time_us"] <= 5000  # C7.3
        t3 = host.t + delay
        samples.append(
            sync_sample(round(t0 * 1e6), round(t3 * 1e6), pong["device_rx_time_us"], pong.device_time_us)
        )
        host.t = t3
        host.pump(0.05)
    fit = fit_clock(samples)
    rate = 1 + drift_ppm * 1e-6
    assert abs(fit.drift_ppm - drift_ppm) < 0.5
    assert abs(fit.offset_us - offset_s * rate * 1e6) < 2.0
    assert abs(fit.to_host(host.dev._us(host.dev.device_seconds(1.5))) - 1.5e6) < 2.0


# ---------------------------------------------------------------------- masks, frontier, reacquire


def mask_fields(window: int, first: int, wedge: EpipolarMask | None = None) -> dict[str, Any]:
    wedge = wedge or EpipolarMask((0.0, -1000.0), (1.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0)
    return mask_update_fields(window, first, *wedge)


def line_through(p: tuple[float, float], q: tuple[float, float]) -> tuple[float, float, float]:
    a, b = q[1] - p[1], p[0] - q[0]
    return a, b, -(a * p[0] + b * p[1])


def obstacle_device() -> SimCpvFirmware:
    # the obstacle starts at x = -0.12 m, 0.6 m ahead: left of the target in the left camera, not touching it
    phase = math.degrees(math.asin(-0.12 / 0.15))
    settings = replace(
        SimSettings(scenario="static"), obstacle=ObstacleSettings(enabled=True, phase_deg=phase)
    )
    settings = replace(settings, noise=replace(settings.noise, pixel_flip_prob=0.0))
    return SimCpvFirmware(settings, seed=2)


def project(dev: SimCpvFirmware, point: Any) -> tuple[float, float]:
    r, t = dev.camera
    x = r.T @ (np.asarray(point) - t)
    return (
        MOCK_INTRINSICS.fx * x[0] / x[2] + MOCK_INTRINSICS.cx,
        MOCK_INTRINSICS.fy * x[1] / x[2] + MOCK_INTRINSICS.cy,
    )


def test_mask_update_cuts_the_obstacle_away_within_two_frames() -> None:
    hosts = [Host(obstacle_device()), Host(obstacle_device())]
    for host in hosts:
        host.hello()
        host.configure(mode=2, dilation=2)
        host.send("START")
        host.answer(0.0)
        host.pump(0.004)
    dev = hosts[0].dev
    target = project(dev, dev.scene.target_centre(0.0))
    obstacle = project(dev, dev.scene.obstacle_at(0.0)[0])
    assert abs(target[0] - obstacle[0]) > 20  # the obstacle is in view, beside the target
    # A wedge from an epipole far above, between two lines 12 px either side of the target.
    e = (target[0], -5000.0)
    wedge = EpipolarMask(
        e, line_through(e, (target[0] - 12, target[1])), line_through(e, (target[0] + 12, target[1])), 1
    )
    first = frames([m for _, m in hosts[0].received])[-1]["frame_id"] + 3
    hosts[0].send("MASK_UPDATE", **mask_fields(0, first, wedge))
    masked, plain = frames(hosts[0].pump(0.02)), frames(hosts[1].pump(0.02))
    assert [m["frame_id"] for m in masked] == [m["frame_id"] for m in plain]
    for a, b in zip(masked, plain, strict=True):
        wa, wb = a["windows"][0], b["windows"][0]
        if a["frame_id"] < first:  # C7.7: not before applies_from_frame
            assert not wa["flags"] & WindowFlags.MASKED and wa == wb
        elif a["frame_id"] >= first + 2:  # C7.7: at the latest from F + 2
            assert wa["flags"] & WindowFlags.MASKED
            assert wa["m00"] < wb["m00"]
            assert abs(wa["m10"] / wa["m00"] - target[0]) < 1.0  # centroid back on the target
            assert abs(wb["m10"] / wb["m00"] - target[0]) > 3.0  # biased by the obstacle without the mask
            assert wa["f_max_u"] != 0xFFFF and wa["f_min_u"] != 0xFFFF
            assert wb["f_max_u"] == 0xFFFF  # no epipole known: no frontier points
    # The frontier points are the extreme-angle pixels of the masked pattern (brute force).
    pattern = dev.trackers[0].target()
    last = masked[-1]["windows"][0]
    vs, us = np.nonzero(pattern)
    cu, cv = last["m10"] / last["m00"], last["m01"] / last["m00"]
    ref = math.atan2(cv - e[1], cu - e[0])
    angles = [
        math.remainder(math.atan2(v - e[1], u - e[0]) - ref, math.tau) for u, v in zip(us, vs, strict=True)
    ]
    assert math.isclose(
        max(angles), angles[int(np.flatnonzero((us == last["f_max_u"]) & (vs == last["f_max_v"]))[0])]
    )
    assert math.isclose(
        min(angles), angles[int(np.flatnonzero((us == last["f_min_u"]) & (vs == last["f_min_v"]))[0])]
    )
    # REACQUIRE drops the mask and resets the window within 2 frames.
    hosts[0].send("REACQUIRE", window=0xFF)
    after = frames(hosts[0].pump(0.005))
    assert after[0]["windows"][0]["flags"] & WindowFlags.REACQUIRING or after[1]["windows"][0]["flags"] & 8
    assert not after[-1]["windows"][0]["flags"] & WindowFlags.MASKED


def test_mask_update_refusals() -> None:
    host = Host(make_device())
    host.hello()
    host.configure(mode=2)
    bad_line = EpipolarMask((10.0, 10.0), (1.0, 0.0, -50.0), (0.0, 1.0, -10.0), 0)  # line1 misses the epipole
    host.send("MASK_UPDATE", **mask_fields(0, 0, bad_line))
    host.send("MASK_UPDATE", **mask_fields(1, 0))  # one window configured
    host.send("MASK_UPDATE", **{**mask_fields(0, 0), "line1_a": math.nan})
    assert [n[2] for n in naks(host.pump(0.005))] == [NakCode.BAD_VALUE] * 3
    host.send("MASK_UPDATE", **mask_fields(0, 0))  # accepted: no answer (C6.10)
    assert host.pump(0.005) == []


def test_the_line_tolerance_is_the_one_c4_6_states() -> None:
    """C4.6 gives the number: just inside it a line is accepted, just outside refused BAD_VALUE (C6.7)."""
    host = Host(make_device())
    host.hello()
    host.configure(mode=2)
    epipole = (-412.5, 63.25)
    limit = clauses.LINE_EPIPOLE_TOLERANCE_PX + clauses.LINE_EPIPOLE_TOLERANCE_REL * (412.5 + 63.25)
    through = (0.0, 1.0, -63.25)  # v = 63.25, through the epipole
    for miss, refused in ((0.9 * limit, False), (1.1 * limit, True), (1.0, True)):
        wedge = EpipolarMask(epipole, (0.0, 1.0, -63.25 - miss), through, 0)
        host.send("MASK_UPDATE", **mask_fields(0, 0, wedge))
        assert bool(naks(host.pump(0.005))) == refused, miss


def test_wedge_and_frontier_edge_cases() -> None:
    blob = np.zeros((20, 20), dtype=np.uint8)
    blob[8:12, 8:12] = 1
    assert frontier_points(blob, 0, 0, (9.5, 9.5), (9.5, 9.5)) == NO_FRONTIER  # epipole at the centroid
    assert frontier_points(blob, 0, 0, (9.5, 9.5), (9.0, 9.0)) == NO_FRONTIER  # epipole inside the pattern
    assert frontier_points(np.zeros_like(blob), 0, 0, (0.0, 0.0), (50.0, 50.0)) == NO_FRONTIER  # empty
    assert frontier_points(blob, 0, 0, (9.5, 9.5), (9.5, 100.0)) == (
        11,
        11,
        8,
        11,
    )  # epipole below: nearest row
    on_line = EpipolarMask((9.5, -100.0), (1.0, 0.0, -9.5), (1.0, 0.0, -9.5), 0)
    assert mask_keep(on_line, 0, 0, 20, 20, (9.5, 9.5)).all()  # a centroid on a line: that line does not cut
    inside = EpipolarMask((9.5, 9.5), (1.0, 0.0, -9.5), (0.0, 1.0, -9.5), 0)  # epipole inside the image
    keep = mask_keep(inside, 0, 0, 20, 20, (12.0, 12.0))
    assert keep[10:, 10:].all() and not keep[:9].any() and not keep[:, :9].any()
    tracker = WindowTracker((0, 0, 20, 20), 20, 20, 2, 1)
    flags, moments, frontier = tracker.process(np.zeros((20, 20), dtype=np.uint8), inside, (9.5, 9.5))
    assert flags == WindowFlags.REACQUIRING | WindowFlags.LOST | WindowFlags.MASKED and moments[0] == 0
    assert frontier == NO_FRONTIER
    flags, _, _ = tracker.process(blob, None, None)
    assert flags == WindowFlags.LOST  # an empty self-window stays empty until REACQUIRE


# ---------------------------------------------------------------------- the chip and raw frames


def test_moments_match_the_cpv_emulator() -> None:
    """One full-sensor window in 2D mode is exactly drivers.cpv_emulator.CpvEmulator on the same frames."""
    dev = make_device("seed=4", "scenario=lissajous")
    images: list[np.ndarray] = []
    sense = dev._sense

    def recording(exposure: float) -> Any:
        binary = sense(exposure)
        images.append(dev._image.copy())
        return binary

    dev._sense = recording  # type: ignore[method-assign]
    host = Host(dev)
    host.hello()
    host.configure(mode=1, dilation=3)
    host.send("START")
    host.answer(0.0)
    ff = frames(host.pump(0.2))
    emulator = CpvEmulator(128, 128, 128, 3)
    assert len(images) == len(ff) > 150
    for image, frame in zip(images, ff, strict=True):
        expected = emulator.process(image)
        w = frame["windows"][0]
        assert tuple(expected.moments) == (w["m00"], w["m10"], w["m01"], w["m20"], w["m11"], w["m02"])
        assert int(expected.flags) == w["flags"]


def reassemble(chunks: list[Message]) -> np.ndarray:
    assert len({c["frame_id"] for c in chunks}) == 1
    rows = [c["first_row"] for c in chunks]
    assert rows == sorted(rows) and rows[0] == 0
    out = []
    for c in chunks:
        assert len(c["data"]) == c["rows"] * ((c["width_px"] + 7) // 8)  # C4.7
        out.append(unpack_rows(c["data"], c["width_px"], c["rows"]))
    image = np.concatenate(out)
    assert image.shape == (128, 128)
    return image


def test_raw_frames_reassemble_to_the_binary_frame() -> None:
    host = Host(make_device("seed=5"))
    host.hello()
    host.configure(mode=0)
    host.send("RAW_REQUEST")  # CONFIGURED: one frame captured now
    chunks = [m for m in host.pump(0.02) if m.type == MessageType.RAW_CHUNK]
    assert len(chunks) == 9
    assert np.array_equal(reassemble(chunks), host.dev.last_binary)
    assert {c["frame_id"] for c in chunks} == {0xFFFFFFFF}  # not a streamed frame (C6.8)
    host.send("START")
    host.answer(0.0)
    host.pump(0.003)
    host.send("RAW_REQUEST")  # STREAMING: the next frame, interleaved with the feature frames
    got = host.pump(0.03)
    chunks = [m for m in got if m.type == MessageType.RAW_CHUNK]
    image = reassemble(chunks)
    (frame,) = [m for m in frames(got) if m["frame_id"] == chunks[0]["frame_id"]]
    w = frame["windows"][0]
    vs, us = np.nonzero(image)
    assert (w["m00"], w["m10"], w["m01"]) == (len(us), int(us.sum()), int(vs.sum()))  # the chip's input
    kinds = [m.type for m in got]
    first, last = (
        kinds.index(MessageType.RAW_CHUNK),
        len(kinds) - 1 - kinds[::-1].index(MessageType.RAW_CHUNK),
    )
    assert MessageType.FEATURE_FRAME in kinds[first:last]  # interleaved, not blocking the stream


def test_a_raw_capture_in_configured_is_never_numbered_as_a_streamed_frame() -> None:
    """C6.8: after frames were streamed and STOPped, a capture in CONFIGURED still carries 0xFFFFFFFF."""
    host = streaming_host(mode=0)
    assert frames(host.pump(0.01))
    host.send("STOP")
    host.pump(0.005)
    host.send("RAW_REQUEST")
    chunks = [m for m in host.pump(0.02) if m.type == MessageType.RAW_CHUNK]
    assert len(chunks) == 9 and {c["frame_id"] for c in chunks} == {0xFFFFFFFF}
    host.send("START")
    assert host.answer(0.0).type == MessageType.ACK
    assert frames(host.pump(0.003))[0]["frame_id"] == 0  # and the stream still counts from 0 (C6.5)


def test_reacquiring_is_carried_to_the_next_frame_sent_when_its_frame_is_dropped() -> None:
    """C4.5 (1.1): REACQUIRING reaches the host even when the frame that was reset is dropped (C7.9)."""
    host = streaming_host(mode=1)
    before = frames(host.pump(0.01))
    assert before and not before[-1]["windows"][0]["flags"] & WindowFlags.REACQUIRING
    host.send("REACQUIRE", window=0)
    host.budget, host.step_s = 0, 100e-6  # the link stalls for 5 frames: the reset one is dropped
    host.pump(0.005)
    dropped = host.dev.counters["frames_dropped"]
    assert dropped >= 3
    host.budget, host.step_s = 1 << 16, None
    after = frames(host.pump(0.005))
    assert after[0]["frame_id"] > before[-1]["frame_id"] + 3  # the reset frame was never sent
    flags = [m["windows"][0]["flags"] & WindowFlags.REACQUIRING for m in after]
    assert flags[0] and not any(flags[1:])  # carried once, then cleared


def test_several_windows_keep_their_order() -> None:
    left = {"x0": 0, "y0": 0, "x1": 64, "y1": 128}
    right = {"x0": 64, "y0": 0, "x1": 128, "y1": 128}
    host = streaming_host(mode=0, windows=[right, left, FULL])
    ff = frames(host.pump(0.01))
    for frame in ff:
        r, lft, full = frame["windows"]
        assert r["m00"] + lft["m00"] == full["m00"]


# ---------------------------------------------------------------------- link budget, determinism


def test_budget_respected_and_frames_dropped_on_a_slow_link() -> None:
    # 5 bytes every 100 us = 50 kB/s, below the ~95 kB/s of 1 kHz feature frames and heartbeats
    host = Host(make_device("seed=1"), budget=5, step_s=100e-6)
    host.hello()
    host.configure()
    host.send("START")
    host.pump(0.02)
    ff = frames(host.pump(0.5))
    assert host.max_chunk <= 5
    assert len(host.dev._features) <= 2  # bounded, never a growing backlog
    ids = [m["frame_id"] for m in ff]
    assert all(b > a for a, b in itertools.pairwise(ids))
    gaps = sum(b - a - 1 for a, b in itertools.pairwise(ids))
    dropped = host.dev.counters["frames_dropped"]
    assert gaps > 100 and gaps <= dropped
    c = host.dev.counters
    assert c["frames_captured"] == c["frames_sent"] + c["frames_dropped"] + len(host.dev._features)
    for m in ff:  # what was sent was sent in time (C7.4)
        assert m.device_time_us - m["exposure_time_us"] <= 1000
    status = [m for m in host.pump(0.2) if m.type == MessageType.STATUS]
    assert status and status[-1]["frames_dropped"] >= dropped


def script(dev: SimCpvFirmware) -> bytes:
    host = Host(dev, budget=64, step_s=0.00037)
    host.hello()
    host.configure(mode=2, windows=[FULL, {"x0": 10, "y0": 10, "x1": 90, "y1": 90}])
    host.send("START")
    host.pump(0.01)
    host.send(
        "MASK_UPDATE",
        **mask_fields(
            0, 5, EpipolarMask((60.0, -900.0), (1, 0.07, -60 + 0.07 * 900), (1, -0.07, -60 - 0.07 * 900), 2)
        ),
    )
    host.send("TIME_PING", host_time_us=5)
    host.send("RAW_REQUEST")
    host.pump(0.05)
    return b"".join(encode(m) for _, m in host.received)


def test_output_is_deterministic_for_a_seed() -> None:
    a, b = (
        script(make_device("seed=9", "scenario=random_walk")),
        script(make_device("seed=9", "scenario=random_walk")),
    )
    assert a == b and len(a) > 5000
    assert script(make_device("seed=10", "scenario=random_walk")) != a


# ---------------------------------------------------------------------- construction and CLI


def test_make_device_options() -> None:
    dev = make_device(
        "seed=3", "view=right", "frame_rate=1000", "drift_ppm=50", "obstacle=on", "scenario=linear"
    )
    assert (dev.seed, dev.view, dev.max_frame_rate_hz, dev.drift_ppm) == (3, "right", 1000, 50.0)
    assert dev.settings.obstacle.enabled and dev.settings.scenario == "linear"
    for bad in ("seed=-1", "colour=red", "scenario=orbit", "seed", "view=middle", "flip_prob=2"):
        with pytest.raises(ValueError) as err:
            make_device(bad)
        assert "\n" not in str(err.value)


def test_request_priority_asks_for_sched_fifo(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[int, int, int]] = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, policy, p: calls.append((pid, policy, p[0])))
    assert request_priority(10)
    assert calls == [(0, os.SCHED_FIFO, 10)]  # this thread: the one that serves


def test_a_refused_priority_is_one_warning(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def refuse(*_: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    assert not request_priority(10)
    err = capsys.readouterr().err
    assert err.startswith("gazeloop sim cpv: warning: SCHED_FIFO priority 10") and err.count("\n") == 1


def test_serve_rejects_bad_options_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (
        ["--pty", "colour=red"],
        ["--tcp", "nohost"],
        [],
        ["--pty", "--tcp", "a:1"],
        ["--pty", "--priority", "100"],
        ["--pty", "--priority", "-1"],
    ):
        assert serve(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("gazeloop sim cpv: error:") and err.count("\n") == 1, err
