"""Conformance of a CPV vision board to firmware_protocol/SPEC.md, tested from the host over its link.

``run_cpv_conformance(address)`` opens the byte link (``drivers.cpv_link``),
plays the host's side of a session and probes the device, and returns a
``ConformanceReport`` with one verdict per numbered clause of SPEC.md.
Clauses the host cannot test (they bind the host, or need a reset or an
internal fault) are reported as "not testable from host" with the reason.

How the run is organised, and why:

* Everything the device sends is recorded with the host time it arrived,
  in stream order; most clauses are judged afterwards on that record, so a
  check never races the stream.
* Link damage is judged once, by the link-integrity clauses (C1.1, C2.1,
  C2.2 for frames that did not decode, C3.3 for frames lost from the
  device's sequence numbers).  Every other clause is judged only on the
  intact evidence (an interval is measured only between two frames with no
  seq gap), and commands and probes are resent as C8.2 says when their
  answer does not come.  So a noisy link fails the link clauses and not,
  by accident, the mask or the heartbeat clause.
* The probes of refused frames (bad CRC, unknown type, oversized,
  truncated, other major version, ...) are sent while the device streams,
  because C6.11 says they change nothing: the stream must go on unbroken
  (frame ids +1, STATUS still STREAMING, the refusals counted in STATUS).
* Times: answer latencies are measured on the host clock (an upper bound
  of the device's own reply time: it includes the link both ways); where
  that bound exceeds a limit the device-side estimate from the clock fit
  (C9.2) decides.  Frame rate, jitter and heartbeat are measured on the
  device's own timestamps, which the link does not disturb.
"""

from __future__ import annotations

import itertools
import math
import random
import statistics
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from firmware_protocol import (
    CLAUSES,
    MAX_ENCODED_BYTES,
    MAX_WINDOWS,
    NO_POINT,
    DeviceState,
    Features,
    Message,
    MessageType,
    NakCode,
    ProtocolError,
    SelfWindowMode,
    Sender,
    StreamDecoder,
    WindowFlags,
    crc32,
    encode,
    encode_frame,
    fit_clock,
    parse_frame,
    sync_sample,
)
from firmware_protocol import cobs as _cobs
from firmware_protocol.clauses import (
    CLOCK_TOLERANCE_PPM,
    COMMAND_REPLY_S,
    FIRST_FRAME_S,
    FRAME_RATE_TOLERANCE,
    HELLO_REPLY_S,
    HOST_RETRIES,
    HOST_RETRY_S,
    MASK_LATENESS_FRAMES,
    PONG_REPLY_S,
    STATUS_PERIOD_IDLE_S,
    STATUS_PERIOD_STREAMING_S,
)
from firmware_protocol.timesync import ClockFit, SyncSample
from runtime.conformance.report import Check, ConformanceReport, Status, format_table, write_junit

SUITE_NAME = "cpv-conformance"

#: clauses a host cannot test over the link, and why (shown in the table and the JUnit XML).
UNTESTABLE: dict[str, str] = {
    "C4.6": "the wedge geometry needs the image the sensor sees; MASKED timing is tested under C7.7",
    "C5.3": "a rule for later versions of the specification, not for a device",
    "C5.4": "binds the host (this suite sends only what CAPABILITIES allow)",
    "C6.1": "needs a device fresh from reset; the host cannot reset it over the link",
    "C6.3": "needs a device in AWAIT_HELLO, i.e. fresh from reset; the host cannot put it back there",
    "C6.13": "needs an internal failure (sensor, accumulator, memory) the host cannot cause",
    "C8.1": "binds the host (this suite opens with 0x00 and HELLO)",
    "C8.2": "binds the host (this suite resends unanswered commands 3 times after 100 ms)",
    "C8.3": "binds the host (gazeloop's decoder tests cover it)",
}

_HOST_COMMANDS = (MessageType.CONFIGURE, MessageType.START, MessageType.STOP)
_DAMAGE_CODES = (NakCode.BAD_CRC, NakCode.OVERSIZED, NakCode.BAD_LENGTH)

#: suite policy, not a SPEC.md number: at its declared max_frame_rate_hz a device must get at least
#: this fraction of its captured frames to the host.  C7.9 lets a device drop frames its link cannot
#: carry, but a board that declares a rate its own link cannot carry does not stream at that rate.
MIN_DELIVERED_FRACTION = 0.90


# ---------------------------------------------------------------- recording


@dataclass
class _Rx:
    """One message from the device, with the host time (us) its last byte was read."""

    host_us: int
    msg: Message


@dataclass
class _Sent:
    """One frame the host sent (intact or a probe), by seq."""

    seq: int
    type_id: int
    host_us: int
    intact: bool
    label: str


@dataclass
class _Exchange:
    """A command or probe and the answer it drew (``answer`` None: none after every resend)."""

    label: str
    sent: _Sent
    answer: _Rx | None
    attempts: int
    start: int = 0  # rx index when the first attempt was sent

    @property
    def latency_us(self) -> float | None:
        return None if self.answer is None else self.answer.host_us - self.sent.host_us

    def nak_code(self) -> int | None:
        if self.answer is None or self.answer.msg.type is not MessageType.NAK:
            return None
        return int(self.answer.msg["code"])


class SuiteAbort(Exception):
    """The run cannot go on (no handshake, link gone); the message says why."""


class _Session:
    """The host's side of one session: a Sender, a StreamDecoder and the record of both directions."""

    def __init__(self, link: Any) -> None:
        self.link = link
        # A random first seq, so answers from a previous session cannot be mistaken for ours.
        self.sender = Sender(self.host_us, first_seq=random.randrange(0x10000))
        self.decoder = StreamDecoder()
        self.rx: list[_Rx] = []
        self.raw = bytearray()  # every byte received after the session start (C1.2)
        self.errors: list[tuple[int, ProtocolError]] = []  # decode failures after the first good frame
        self.sent: dict[int, _Sent] = {}
        self.exchanges: list[_Exchange] = []
        self.pings: dict[int, int] = {}  # host_time_us in the ping -> host send time
        self.status_marks: list[int] = []

    @staticmethod
    def host_us() -> int:
        return time.monotonic_ns() // 1000

    # -- io ---------------------------------------------------------------

    def pump(self, timeout: float) -> int:
        """Read what the link delivers within ``timeout`` s and record it; the number of new messages."""
        data = self.link.read(4096, max(timeout, 0.0))
        if not data:
            return 0
        now = self.host_us()
        if len(self.raw) < 16 << 20:
            self.raw += data
        n = 0
        for event in self.decoder.feed_events(data):
            if isinstance(event, Message):
                self.rx.append(_Rx(now, event))
                n += 1
            elif self.rx:  # a partial frame before the first good one is the session boundary
                self.errors.append((now, event))
        return n

    def drain(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.pump(min(left, 0.01))

    def write(self, data: bytes, sent: _Sent | None = None) -> None:
        if sent is not None:
            sent.host_us = self.host_us()
            self.sent[sent.seq] = sent
        self.link.write(data)

    def send(self, kind: MessageType | str, label: str = "", **fields: Any) -> _Sent:
        msg = self.sender.message(kind, **fields)
        sent = _Sent(msg.seq, int(msg.type), 0, True, label or msg.name)
        self.write(encode(msg), sent)
        return sent

    def next_message(self, kind: MessageType | str, **fields: Any) -> Message:
        """The next message of the host's sender (consumes a seq), for probes built from it."""
        return self.sender.message(kind, **fields)

    def wait_for(self, pred: Callable[[_Rx], bool], timeout: float, since: int) -> _Rx | None:
        """The first recorded message from index ``since`` on that satisfies ``pred``, waiting ``timeout``."""
        end = time.monotonic() + timeout
        i = since
        while True:
            while i < len(self.rx):
                if pred(self.rx[i]):
                    return self.rx[i]
                i += 1
            left = end - time.monotonic()
            if left <= 0:
                return None
            self.pump(min(left, 0.02))

    # -- exchanges --------------------------------------------------------

    def exchange(
        self,
        label: str,
        build: Callable[[], tuple[bytes, _Sent]],
        match: Callable[[_Rx, _Sent], bool],
        *,
        timeout: float = HOST_RETRY_S,
        attempts: int = 1 + HOST_RETRIES,
    ) -> _Exchange:
        """Send what ``build`` makes, resending (a new seq each time, C8.2) until ``match`` finds its answer.

        The answer to any attempt counts (a slow answer to the first may
        arrive after the second was sent); latency is from that attempt.
        """
        tried: list[_Sent] = []
        start = len(self.rx)
        for n in range(1, attempts + 1):
            data, sent = build()
            self.write(data, sent)
            tried.append(sent)
            got = self.wait_for(lambda r: any(match(r, s) for s in tried), timeout, start)
            if got is not None:
                which = next(s for s in tried if match(got, s))
                ex = _Exchange(label, which, got, n, start)
                self.exchanges.append(ex)
                return ex
        ex = _Exchange(label, tried[0], None, attempts, start)
        self.exchanges.append(ex)
        return ex

    def command(self, kind: MessageType | str, label: str = "", **fields: Any) -> _Exchange:
        """An intact host message answered by ACK/NAK (or CAPABILITIES / TIME_PONG for HELLO / TIME_PING)."""
        kind = MessageType[kind] if isinstance(kind, str) else kind

        def build() -> tuple[bytes, _Sent]:
            msg = self.sender.message(kind, **fields)
            if kind is MessageType.TIME_PING:
                self.pings[msg["host_time_us"]] = msg.device_time_us
            return encode(msg), _Sent(msg.seq, int(kind), 0, True, label or kind.name)

        def match(r: _Rx, s: _Sent) -> bool:
            m = r.msg
            if m.type in (MessageType.ACK, MessageType.NAK):
                key = "acked_seq" if m.type is MessageType.ACK else "offending_seq"
                return m[key] == s.seq
            if kind is MessageType.HELLO:
                return m.type is MessageType.CAPABILITIES
            if kind is MessageType.TIME_PING:
                return m.type is MessageType.TIME_PONG and self.pings.get(m["host_time_us"]) is not None
            return False

        return self.exchange(label or kind.name, build, match)

    def probe(self, label: str, damage: Callable[[Message], bytes], *, hint_seq: bool = True) -> _Exchange:
        """Send a frame built by ``damage`` from a TIME_PING of the next seq; wait for the NAK naming it.

        ``hint_seq`` False: the frame is too short to hold a seq; the NAK names 0xFFFF (C6.11).
        """

        def build() -> tuple[bytes, _Sent]:
            msg = self.sender.message(MessageType.TIME_PING, host_time_us=self.host_us())
            return damage(msg), _Sent(msg.seq, int(msg.type), 0, False, label)

        def match(r: _Rx, s: _Sent) -> bool:
            m = r.msg
            if m.type is MessageType.NAK:
                return m["offending_seq"] == (s.seq if hint_seq else 0xFFFF)
            return False

        # A damaged frame's NAK may be rate limited (C6.12): a short wait per attempt is still ample.
        return self.exchange(label, build, match)

    def ping(self) -> None:
        """A TIME_PING without waiting for its pong (matched afterwards by its echoed host time)."""
        msg = self.sender.message(MessageType.TIME_PING, host_time_us=self.host_us())
        self.pings[msg["host_time_us"]] = msg.device_time_us
        self.write(encode(msg), _Sent(msg.seq, int(msg.type), 0, True, "TIME_PING"))

    # -- record queries -----------------------------------------------------

    def of_type(self, kind: MessageType, lo: int = 0, hi: int | None = None) -> list[_Rx]:
        return [r for r in self.rx[lo:hi] if r.msg.type is kind]

    def next_status(self, timeout: float) -> _Rx | None:
        return self.wait_for(lambda r: r.msg.type is MessageType.STATUS, timeout, len(self.rx))


# ---------------------------------------------------------------- frame builders (probes)


def _wire(frame: bytes) -> bytes:
    return _cobs.encode(frame) + b"\x00"


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", crc32(body))


def raw_frame(version: int, type_id: int, seq: int, time_us: int, payload: bytes) -> bytes:
    """A frame on the wire from raw header values and payload, with a correct CRC (probes are intact)."""
    return _wire(_with_crc(struct.pack("<BBHQ", version, type_id, seq, time_us) + payload))


def _payload(msg: Message) -> bytes:
    return encode_frame(msg)[12:-4]


# ---------------------------------------------------------------- statistics helpers


def _pct(values: Sequence[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    k = min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))
    return s[k]


def _seq_gap(a: Message, b: Message) -> int:
    """Frames lost between two consecutive received messages (0: none)."""
    return (b.seq - a.seq - 1) & 0xFFFF


# ---------------------------------------------------------------- the suite


@dataclass
class _Ctx:
    """What the run learnt, for the checks judged at the end."""

    caps: Message | None = None
    rate_hz: int = 0
    window: dict[str, int] = field(default_factory=dict)
    fit: ClockFit | None = None
    samples: list[SyncSample] = field(default_factory=list)
    # rx index ranges of streaming segments: (START's ACK, STOP's ACK or the HELLO answer)
    stream_segments: list[tuple[int, int]] = field(default_factory=list)
    idle_segments: list[tuple[int, int]] = field(default_factory=list)
    clean_window: tuple[int, int] = (0, 0)
    damaged_sent: int = 0


class CpvConformance:
    """One run of the suite on an open link; ``run()`` fills and returns ``report``."""

    def __init__(self, link: Any, *, duration_s: float = 2.0, device: str = "") -> None:
        if duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        self.s = _Session(link)
        self.duration_s = float(duration_s)
        self.ctx = _Ctx()
        self.report = ConformanceReport(
            SUITE_NAME,
            device or getattr(link, "name", "?"),
            [(c.id, c.title) for c in CLAUSES],
            dict(UNTESTABLE),
        )

    # -- recording checks ---------------------------------------------------

    def check(
        self, name: str, clauses: Sequence[str], ok: bool | None, measured: str, problem: str = ""
    ) -> Check:
        """Record a check; ``ok`` None means it could not be judged (NOT_RUN with ``problem`` as reason)."""
        status = Status.NOT_RUN if ok is None else (Status.PASS if ok else Status.FAIL)
        return self.report.add(
            Check(name, tuple(clauses), status, measured, "" if ok else (problem or "failed"))
        )

    def not_testable(self, name: str, clauses: Sequence[str], reason: str) -> None:
        self.report.add(Check(name, tuple(clauses), Status.NOT_TESTABLE, reason, reason))

    # -- the run ------------------------------------------------------------

    def run(self) -> ConformanceReport:
        """Run every phase, then the checks judged on the whole record.  Never raises for a bad device."""
        t0 = time.monotonic()
        phases = (
            self._handshake,
            self._idle_probes,
            self._configure_probes,
            self._stream,
            self._stream_probes,
            self._stop_start,
            self._mask,
            self._raw,
        )
        try:
            for phase in phases:
                phase()
        except SuiteAbort as err:
            self.report.fatal = str(err)
        except ConnectionError as err:  # drivers.errors.LinkBrokenError and friends
            self.report.fatal = f"link broke: {err}"
        except Exception as err:  # a suite bug: still a report, with the reason, never a traceback
            self.report.fatal = f"internal error in the suite: {type(err).__name__}: {err}"
        try:
            self._judge_record()
        except Exception as err:  # a judging bug must still leave a report
            self.report.add(
                Check("record analysis", ("C3.3",), Status.ERROR, "", f"{type(err).__name__}: {err}")
            )
        self.report.duration_s = time.monotonic() - t0
        return self.report

    # -- phase: handshake (C6.2, C7.1, C5.x, C2.4, C3.1) ---------------------

    def _handshake(self) -> None:
        s = self.s
        # C8.1: a 0x00 first ends any partial frame the device holds.  Whatever
        # the device was sending before our HELLO belongs to an earlier session.
        s.write(b"\x00")
        s.drain(0.03)
        s.rx.clear()
        s.errors.clear()
        s.raw.clear()
        s.decoder = StreamDecoder()
        ex = s.command(MessageType.HELLO, protocol_major=1, protocol_minor=0, host_time_us=s.host_us())
        caps = ex.answer.msg if ex.answer is not None else None
        if caps is None or caps.type is not MessageType.CAPABILITIES:
            got = "no answer" if caps is None else f"{caps.name} {dict(caps.fields)}"
            self.check("HELLO answered by CAPABILITIES", ("C6.2", "C7.1"), False, got, f"HELLO drew {got}")
            raise SuiteAbort(f"the device does not answer HELLO with CAPABILITIES ({got})")
        self.ctx.caps = caps
        lat = ex.latency_us or 0.0
        self._latency_check("HELLO answer time", ("C7.1",), [ex], HELLO_REPLY_S)
        p = self.report.properties
        p["firmware"] = (
            f"{caps['firmware_name']} "
            f"{caps['firmware_major']}.{caps['firmware_minor']}.{caps['firmware_patch']}"
        )
        p["board serial"] = caps["board_serial"]
        p["protocol"] = f"{caps['protocol_major']}.{caps['protocol_minor']}"
        p["sensor"] = f"{caps['sensor_width']} x {caps['sensor_height']}, pixel format {caps['pixel_format']}"
        p["max frame rate"] = f"{caps['max_frame_rate_hz']} Hz"
        p["windows"] = f"{caps['max_windows']}, moment bytes {caps['moment_bytes']}"
        p["features"] = str(Features(caps["features"] & 7))
        problems = []
        if caps["protocol_major"] != 1:
            problems.append(f"protocol_major {caps['protocol_major']}")
        if caps["sensor_width"] < 1 or caps["sensor_height"] < 1:
            problems.append("empty sensor")
        if not 1 <= caps["max_windows"] <= MAX_WINDOWS:
            problems.append(f"max_windows {caps['max_windows']} outside 1..{MAX_WINDOWS}")
        if caps["moment_bytes"] not in (4, 8):
            problems.append(f"moment_bytes {caps['moment_bytes']}")
        if caps["pixel_format"] not in (0, 1):
            problems.append(f"pixel_format {caps['pixel_format']}")
        if caps["max_frame_rate_hz"] < 1:
            problems.append("max_frame_rate_hz 0")
        if caps["features"] & ~7:
            problems.append(f"reserved feature bits {caps['features']:#x}")
        self.check(
            "HELLO answered by CAPABILITIES",
            ("C6.2",),
            not problems,
            f"CAPABILITIES after {lat / 1e3:.2f} ms: {p['firmware']}, {p['sensor']}, {p['max frame rate']}",
            ", ".join(problems),
        )
        self.ctx.rate_hz = int(caps["max_frame_rate_hz"])
        self.ctx.window = {
            "x0": 0,
            "y0": 0,
            "x1": int(caps["sensor_width"]),
            "y1": int(caps["sensor_height"]),
        }

    def _latency_check(
        self, name: str, clauses: Sequence[str], exchanges: Sequence[_Exchange], limit_s: float
    ) -> None:
        lats = [e.latency_us for e in exchanges if e.latency_us is not None and e.attempts == 1]
        if not lats:
            self.check(name, clauses, None, "", "no first-attempt answer to time")
            return
        worst = max(lats)
        ok = worst <= limit_s * 1e6
        self.check(
            name,
            clauses,
            ok,
            f"{len(lats)} answers, host round trip median {statistics.median(lats) / 1e3:.2f} ms, "
            f"max {worst / 1e3:.2f} ms (limit {limit_s * 1e3:g} ms)",
            f"an answer took {worst / 1e3:.2f} ms (the host round trip; limit {limit_s * 1e3:g} ms)",
        )

    # -- phase: IDLE state -------------------------------------------------

    def _expect_nak(
        self, name: str, clauses: Sequence[str], ex: _Exchange, code: NakCode, *, extra: str = ""
    ) -> bool:
        got = ex.answer.msg if ex.answer is not None else None
        if got is None:
            desc = "no answer"
        elif got.type is MessageType.NAK:
            got_code = got["code"]
            known = got_code in NakCode._value2member_map_
            desc = f"NAK {NakCode(got_code).name if known else got_code}"
        else:
            desc = got.name
        ok = got is not None and got.type is MessageType.NAK and got["code"] == code
        if ok and ex.sent.intact and got["offending_type"] != ex.sent.type_id:
            ok, desc = False, f"{desc} naming type {got['offending_type']:#04x}, sent {ex.sent.type_id:#04x}"
        lat = f" after {ex.latency_us / 1e3:.2f} ms" if ex.latency_us is not None else ""
        self.check(name, clauses, ok, f"{desc}{lat}{extra}", f"expected NAK {code.name}, got {desc}")
        return ok

    def _expect_ack(self, name: str, clauses: Sequence[str], ex: _Exchange) -> bool:
        got = ex.answer.msg if ex.answer is not None else None
        ok = got is not None and got.type is MessageType.ACK and got["acked_type"] == ex.sent.type_id
        if got is None:
            desc = "no answer"
        elif got.type is MessageType.NAK:
            code = got["code"]
            desc = f"NAK {NakCode(code).name if code in NakCode._value2member_map_ else code}"
        else:
            desc = got.name
        lat = f" after {ex.latency_us / 1e3:.2f} ms" if ex.latency_us is not None else ""
        self.check(name, clauses, ok, f"{desc}{lat}", f"expected ACK, got {desc}")
        return ok

    def _idle_probes(self) -> None:
        s, caps = self.s, self.ctx.caps
        assert caps is not None
        idle_start = len(s.rx)
        ex = s.command(MessageType.START)
        self._expect_nak("START in IDLE", ("C6.5",), ex, NakCode.BAD_STATE)
        ex = s.command(MessageType.STOP)
        self._expect_ack("STOP in IDLE", ("C6.6",), ex)
        ex = s.command(MessageType.MASK_UPDATE, **self._mask_fields(0, 0))
        self._expect_nak("MASK_UPDATE in IDLE", ("C6.7",), ex, NakCode.BAD_STATE)
        if caps["features"] & Features.RAW_FRAMES:
            ex = s.command(MessageType.RAW_REQUEST)
            self._expect_nak("RAW_REQUEST in IDLE", ("C6.8",), ex, NakCode.BAD_STATE)
        # C7.6 idle heartbeat and C6.2's "state becomes IDLE": the first STATUS after HELLO.
        hello_answer = s.of_type(MessageType.CAPABILITIES)[0]
        deadline = hello_answer.host_us / 1e6 + STATUS_PERIOD_IDLE_S + 0.25
        st = s.wait_for(
            lambda r: r.msg.type is MessageType.STATUS, max(0.0, deadline - s.host_us() / 1e6), idle_start
        )
        if st is None:
            self.check(
                "STATUS after HELLO",
                ("C7.6",),
                False,
                f"no STATUS within {STATUS_PERIOD_IDLE_S + 0.25:g} s of CAPABILITIES",
                "no heartbeat while idle",
            )
        else:
            state = st.msg["state"]
            self.check(
                "state after HELLO",
                ("C6.2",),
                state == DeviceState.IDLE,
                f"STATUS.state {state}",
                f"STATUS.state {state} after HELLO, expected {int(DeviceState.IDLE)} (IDLE)",
            )
        self.ctx.idle_segments.append((idle_start - 1, len(s.rx)))

    # -- phase: CONFIGURE (C6.4, C4.2, C4.3) ----------------------------------

    def _configure_fields(
        self, *, mode: int = 0, windows: list[dict[str, int]] | None = None, rate: int = 0
    ) -> dict[str, Any]:
        return {
            "threshold": 128,
            "frame_rate_hz": rate or self.ctx.rate_hz,
            "self_window_mode": mode,
            "dilation_px": 2,
            "windows": windows if windows is not None else [self.ctx.window],
        }

    def _configure_probes(self) -> None:
        s, caps = self.s, self.ctx.caps
        assert caps is not None
        w, h = caps["sensor_width"], caps["sensor_height"]
        c46 = ("C6.4", "C4.3")
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields(rate=0) | {"frame_rate_hz": 0})
        self._expect_nak("CONFIGURE frame_rate_hz 0", ("C6.4",), ex, NakCode.BAD_VALUE)
        if caps["max_frame_rate_hz"] < 0xFFFF:
            f = self._configure_fields() | {"frame_rate_hz": caps["max_frame_rate_hz"] + 1}
            ex = s.command(MessageType.CONFIGURE, **f)
            self._expect_nak("CONFIGURE above max_frame_rate_hz", ("C6.4",), ex, NakCode.BAD_VALUE)
        outside = {"x0": 0, "y0": 0, "x1": min(w + 1, 0xFFFF), "y1": h}
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields(windows=[outside]))
        self._expect_nak("CONFIGURE window outside the sensor", c46, ex, NakCode.BAD_VALUE)
        empty = {"x0": 1, "y0": 0, "x1": 1, "y1": h}
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields(windows=[empty]))
        self._expect_nak("CONFIGURE empty window", c46, ex, NakCode.BAD_VALUE)
        if caps["max_windows"] < MAX_WINDOWS:
            many = [self.ctx.window] * (caps["max_windows"] + 1)
            ex = s.command(MessageType.CONFIGURE, **self._configure_fields(windows=many))
            self._expect_nak("CONFIGURE more than max_windows", c46, ex, NakCode.BAD_VALUE)
        if not caps["features"] & Features.SELF_WINDOW_3D:
            ex = s.command(MessageType.CONFIGURE, **self._configure_fields(mode=SelfWindowMode.MODE_3D))
            self._expect_nak("CONFIGURE undeclared 3D mode", ("C6.4",), ex, NakCode.BAD_VALUE)
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields())
        if not self._expect_ack("CONFIGURE valid", ("C6.4",), ex):
            raise SuiteAbort("the device refuses a valid CONFIGURE (one full-sensor window at the max rate)")
        # In CONFIGURED an invalid CONFIGURE keeps the configuration: two windows, one bad.
        if caps["max_windows"] >= 2:
            ex = s.command(
                MessageType.CONFIGURE, **self._configure_fields(windows=[self.ctx.window, outside])
            )
            self._expect_nak("CONFIGURE invalid in CONFIGURED", c46, ex, NakCode.BAD_VALUE)
        # C4.2: lengths and counts, on intact frames with correct CRCs.
        cfg = s.next_message(MessageType.CONFIGURE, **self._configure_fields())
        short = _payload(cfg)[:6]  # window_count 1, its 8 item bytes missing
        self._raw_exchange(
            "CONFIGURE payload shorter than its count", ("C4.2",), cfg, short, NakCode.BAD_LENGTH
        )
        ping = s.next_message(MessageType.TIME_PING, host_time_us=s.host_us())
        self._raw_exchange(
            "TIME_PING payload 1 byte long (same minor)",
            ("C4.2",),
            ping,
            _payload(ping) + b"\x01",
            NakCode.BAD_LENGTH,
        )
        cfg = s.next_message(MessageType.CONFIGURE, **self._configure_fields())
        body = _payload(cfg)
        over = body[:5] + bytes([MAX_WINDOWS + 1]) + body[6:14] * (MAX_WINDOWS + 1)
        self._raw_exchange("CONFIGURE window count above 4", ("C4.2",), cfg, over, NakCode.BAD_VALUE)

    def _raw_exchange(
        self,
        name: str,
        clauses: Sequence[str],
        msg: Message,
        payload: bytes,
        code: NakCode,
        *,
        version: int = 0x10,
    ) -> _Exchange:
        """Send ``msg``'s header with another ``payload`` (correct CRC); expect NAK ``code`` for its seq."""
        s = self.s
        first = [msg]

        def build() -> tuple[bytes, _Sent]:
            m = first.pop() if first else s.next_message(MessageType.TIME_PING, host_time_us=s.host_us())
            data = raw_frame(version, int(msg.type), m.seq, m.device_time_us, payload)
            return data, _Sent(m.seq, int(msg.type), 0, True, name)

        def match(r: _Rx, sent: _Sent) -> bool:
            return (
                r.msg.type in (MessageType.NAK, MessageType.ACK)
                and r.msg.fields.get("offending_seq", r.msg.fields.get("acked_seq")) == sent.seq
            )

        ex = s.exchange(name, build, match)
        self._expect_nak(name, clauses, ex, code)
        return ex

    # -- phase: streaming (C6.5, C7.5; record for C7.4, C9.x) ----------------

    def _start(self, label: str) -> tuple[_Exchange, int]:
        ex = self.s.command(MessageType.START, label)
        if ex.answer is None or ex.answer.msg.type is not MessageType.ACK:
            self._expect_ack(label, ("C6.5",), ex)
            raise SuiteAbort(f"{label}: the device does not ACK START in CONFIGURED")
        return ex, self.s.rx.index(ex.answer)

    def _frames_after(self, index: int, n: int, timeout: float) -> list[_Rx]:
        """Wait until ``n`` FEATURE_FRAMEs were recorded after rx index ``index`` (or ``timeout``)."""
        s = self.s
        end = time.monotonic() + timeout
        while True:
            got = [r for r in s.rx[index + 1 :] if r.msg.type is MessageType.FEATURE_FRAME]
            if len(got) >= n or time.monotonic() >= end:
                return got
            s.pump(0.01)

    def _period_s(self) -> float:
        return 1.0 / max(self.ctx.rate_hz, 1)

    def _stream(self) -> None:
        s, ctx = self.s, self.ctx
        ex, ack_i = self._start("START in CONFIGURED")
        self._first_frame_check(ex, ack_i, "first FEATURE_FRAME after START")
        start_i = ack_i
        # The clean window: only pings, every 20 ms, for the clock fit (C9).
        end = time.monotonic() + self.duration_s
        next_ping = time.monotonic()
        while (now := time.monotonic()) < end:
            if now >= next_ping:
                s.ping()
                next_ping += 0.02
            s.pump(min(end - now, next_ping - now, 0.01))
        ctx.clean_window = (start_i, len(s.rx))

    def _first_frame_check(self, ex: _Exchange, ack_i: int, name: str) -> None:
        limit_s = max(FIRST_FRAME_S, 3 * self._period_s())
        if ex.attempts > 1:
            # START was resent (its ACK was lost on the link): the stream began at the first attempt.
            ack_i = ex.start - 1
        frames = self._frames_after(ack_i, 1, limit_s + 0.5)
        if not frames:
            self.check(
                name, ("C7.5",), False, "no FEATURE_FRAME", f"no FEATURE_FRAME within {limit_s + 0.5:g} s"
            )
            raise SuiteAbort("the device does not stream after START")
        first = frames[0]
        assert ex.answer is not None
        dt = first.msg.device_time_us - ex.answer.msg.device_time_us
        self.check(
            name,
            ("C7.5",),
            None if ex.attempts > 1 else dt <= limit_s * 1e6,
            f"{dt / 1e3:.2f} ms after the ACK (device clock; limit {limit_s * 1e3:.3g} ms)",
            f"first frame {dt / 1e3:.2f} ms after START's ACK",
        )
        fid = first.msg["frame_id"]
        # Frame 0 may have been lost on the link (a seq gap before the first frame received): then
        # the first frame id received must account for exactly the frames lost.
        upto = self.s.rx[max(ack_i, 0) : self.s.rx.index(first) + 1]
        lost = sum(_seq_gap(a.msg, b.msg) for a, b in itertools.pairwise(upto))
        if fid != 0 and 0 < fid <= lost:
            self.check(name + ": frame ids from 0", ("C6.5",), True, f"first frame_id {fid}, {lost} lost")
            return
        # Frames the device captured but dropped (C7.9) also leave a first id above 0, at most as many
        # as periods passed between START's ACK and that frame's exposure.
        captured = (first.msg["exposure_time_us"] - ex.answer.msg.device_time_us) / (self._period_s() * 1e6)
        if 0 < fid <= math.floor(captured) + 1:
            self.check(
                name + ": frame ids from 0",
                ("C6.5",),
                True,
                f"first frame_id {fid} ({fid} dropped by the device since START)",
            )
            return
        self.check(
            name + ": frame ids from 0",
            ("C6.5",),
            fid == 0,
            f"first frame_id {fid}",
            f"first frame_id {fid}, expected 0",
        )

    # -- phase: refused frames while streaming (C6.11, C1.x, C5.x, C6.12, ...) --

    def _stream_probes(self) -> None:
        s, ctx = self.s, self.ctx
        st1 = s.next_status(STATUS_PERIOD_STREAMING_S + 0.2)
        st1_i = s.rx.index(st1) if st1 is not None else len(s.rx)
        damaged = 0

        def flip_crc(m: Message) -> bytes:
            f = bytearray(encode_frame(m))
            f[-1] ^= 0x5A
            return _wire(bytes(f))

        ex = s.probe("bad CRC", flip_crc)
        self._expect_nak("bad CRC -> NAK BAD_CRC", ("C6.11", "C2.3"), ex, NakCode.BAD_CRC)
        damaged += ex.attempts
        for type_id, what in (
            (0x30, "unassigned host type 0x30"),
            (0x90, "reserved type 0x90"),
            (0xF3, "vendor type 0xF3"),
            (0x40, "device-to-host type ACK"),
        ):
            m = s.next_message(MessageType.TIME_PING, host_time_us=s.host_us())
            probe = Message(m.type, m.fields, m.seq, m.device_time_us)
            ex = self._raw_typed(f"{what} -> NAK UNKNOWN_TYPE", probe, type_id)
            self._expect_nak(f"{what} -> NAK UNKNOWN_TYPE", ("C6.11", "C3.2"), ex, NakCode.UNKNOWN_TYPE)

        def oversized(m: Message) -> bytes:
            # An intact-looking start (seq in place), then non-zero bytes past the limit.
            f = encode_frame(m)
            return _cobs.encode(f)[:-1] + b"\x55" * (MAX_ENCODED_BYTES + 30) + b"\x00"

        ex = s.probe("oversized frame", oversized)
        self._expect_nak("oversized frame -> NAK OVERSIZED", ("C1.5", "C6.11"), ex, NakCode.OVERSIZED)
        damaged += ex.attempts

        def truncated(m: Message) -> bytes:
            f = encode_frame(m)
            return _wire(f[: len(f) - 6])  # cut inside the payload, as a reset mid-frame does

        expected = _reference_nak(truncated(s.next_message(MessageType.TIME_PING, host_time_us=1))[:-1])
        ex = s.probe("truncated frame", truncated)
        self._expect_nak(f"truncated frame -> NAK {expected.name}", ("C6.11",), ex, expected)
        damaged += ex.attempts

        def tiny(m: Message) -> bytes:
            return _wire(encode_frame(m)[:3])

        ex = s.probe("3-byte frame", tiny, hint_seq=False)
        ok = self._expect_nak(
            "3-byte frame -> NAK BAD_LENGTH, seq 0xFFFF", ("C6.11",), ex, NakCode.BAD_LENGTH
        )
        if ok and ex.answer is not None and ex.answer.msg["offending_type"] != 0:
            self.check(
                "3-byte frame NAK type",
                ("C6.11",),
                False,
                f"type {ex.answer.msg['offending_type']}",
                "expected type 0x00",
            )
        damaged += ex.attempts

        def short(m: Message) -> bytes:
            return _wire(encode_frame(m)[:10])

        ex = s.probe("10-byte frame", short)
        self._expect_nak("10-byte frame -> NAK BAD_LENGTH", ("C6.11",), ex, NakCode.BAD_LENGTH)
        damaged += ex.attempts

        # C5.1: another major version is refused and the device keeps streaming.
        hello = s.next_message(
            MessageType.HELLO, protocol_major=2, protocol_minor=0, host_time_us=s.host_us()
        )
        self._raw_exchange(
            "HELLO of major version 2 -> NAK UNSUPPORTED_VERSION",
            ("C5.1",),
            hello,
            _payload(hello),
            NakCode.UNSUPPORTED_VERSION,
            version=0x20,
        )
        # C1.3: garbage, then a delimiter, then a good frame: the good frame is served.
        before = len(s.rx)
        ping = s.next_message(MessageType.TIME_PING, host_time_us=s.host_us())
        s.pings[ping["host_time_us"]] = ping.device_time_us
        s.write(
            b"\x13\x37\xc0\xff\xee\x00" + encode(ping),
            _Sent(ping.seq, int(ping.type), 0, True, "TIME_PING after garbage"),
        )
        damaged += 1
        pong = s.wait_for(
            lambda r: r.msg.type is MessageType.TIME_PONG and r.msg["host_time_us"] == ping["host_time_us"],
            0.3,
            before,
        )
        self.check(
            "good frame after garbage is served",
            ("C1.3",),
            pong is not None,
            "TIME_PONG received" if pong else "no TIME_PONG",
            "the TIME_PING after garbage and 0x00 was not answered",
        )
        # C1.4: empty frames draw no NAK and count no error.
        before = len(s.rx)
        ping = s.next_message(MessageType.TIME_PING, host_time_us=s.host_us())
        s.pings[ping["host_time_us"]] = ping.device_time_us
        s.write(
            b"\x00\x00\x00" + encode(ping),
            _Sent(ping.seq, int(ping.type), 0, True, "TIME_PING after empty frames"),
        )
        pong = s.wait_for(
            lambda r: r.msg.type is MessageType.TIME_PONG and r.msg["host_time_us"] == ping["host_time_us"],
            0.3,
            before,
        )
        s.drain(0.01)
        naks = [r for r in s.rx[before:] if r.msg.type is MessageType.NAK]
        self.check(
            "empty frames ignored",
            ("C1.4",),
            pong is not None and not naks,
            f"TIME_PONG {'received' if pong else 'missing'}, {len(naks)} NAK",
            "empty frames drew a NAK" if naks else "the TIME_PING after empty frames was not answered",
        )
        # C5.2: a newer minor version with appended bytes is accepted.
        ping = s.next_message(MessageType.TIME_PING, host_time_us=s.host_us())
        s.pings[ping["host_time_us"]] = ping.device_time_us
        before = len(s.rx)
        s.write(
            raw_frame(
                0x11, int(ping.type), ping.seq, ping.device_time_us, _payload(ping) + b"\x07\x07\x07\x07"
            ),
            _Sent(ping.seq, int(ping.type), 0, True, "TIME_PING v1.1"),
        )
        got = s.wait_for(
            lambda r: (
                (r.msg.type is MessageType.TIME_PONG and r.msg["host_time_us"] == ping["host_time_us"])
                or (r.msg.type is MessageType.NAK and r.msg["offending_seq"] == ping.seq)
            ),
            0.3,
            before,
        )
        self.check(
            "newer minor version accepted",
            ("C5.2",),
            got is not None and got.msg.type is MessageType.TIME_PONG,
            "v1.1 TIME_PING with 4 extra bytes: " + (got.msg.name if got else "no answer"),
            "a v1.1 TIME_PING with appended bytes was not answered by TIME_PONG",
        )
        # Commands the state refuses or ignores while streaming.
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields())
        self._expect_nak("CONFIGURE while streaming", ("C6.4",), ex, NakCode.BAD_STATE)
        ex = s.command(MessageType.MASK_UPDATE, **self._mask_fields(0, 0))
        self._expect_nak("MASK_UPDATE in mode NONE", ("C6.7",), ex, NakCode.BAD_STATE)
        before = len(s.rx)
        ex = s.command(MessageType.START, "START while streaming")
        self._expect_ack("START while streaming", ("C6.5",), ex)
        # C6.12: a burst of damaged frames; NAKs may be limited, every frame is counted.
        burst = 10
        seqs = []
        data = bytearray()
        for _ in range(burst):
            m = s.next_message(MessageType.TIME_PING, host_time_us=s.host_us())
            seqs.append(m.seq)
            data += flip_crc(m)
            s.sent[m.seq] = _Sent(m.seq, int(m.type), s.host_us(), False, "burst")
        b0 = len(s.rx)
        s.write(bytes(data))
        damaged += burst
        s.drain(0.1)
        nak_burst = [r for r in s.rx[b0:] if r.msg.type is MessageType.NAK and r.msg["offending_seq"] in seqs]
        bad = [r for r in nak_burst if r.msg["code"] != NakCode.BAD_CRC]
        ctx.damaged_sent = damaged
        st2 = s.next_status(STATUS_PERIOD_STREAMING_S + 0.2)
        counted = "no STATUS"
        ok: bool | None = None
        if st1 is not None and st2 is not None:
            st2_i = s.rx.index(st2)
            lost = any(
                _seq_gap(a.msg, b.msg)
                for a, b in zip(s.rx[st1_i:st2_i], s.rx[st1_i + 1 : st2_i + 1], strict=False)
            )
            d_err = (st2.msg["rx_crc_errors"] - st1.msg["rx_crc_errors"]) + (
                st2.msg["rx_framing_errors"] - st1.msg["rx_framing_errors"]
            )
            d_nak = st2.msg["naks_sent"] - st1.msg["naks_sent"]
            naks_seen = sum(1 for r in s.rx[st1_i + 1 : st2_i] if r.msg.type is MessageType.NAK)
            counted = (
                f"STATUS counted {d_err} damaged of {damaged} sent, naks_sent +{d_nak} ({naks_seen} received)"
            )
            ok = d_err == damaged and (lost or d_nak == naks_seen)
            state_ok = st2.msg["state"] == DeviceState.STREAMING
            self.check(
                "refused frames change no state",
                ("C6.11",),
                state_ok,
                f"STATUS.state {st2.msg['state']} after the probes",
                f"STATUS.state {st2.msg['state']} after the probes, expected STREAMING",
            )
            self.check("refused frames counted in STATUS", ("C6.11", "C2.3"), ok, counted, counted)
        else:
            self.check(
                "refused frames counted in STATUS", ("C6.11",), False, counted, "no STATUS while streaming"
            )
        self.check(
            "NAK rate limit",
            ("C6.12",),
            1 <= len(nak_burst) <= burst and not bad and ok is not False,
            f"{burst} damaged frames in one write: {len(nak_burst)} NAKs; {counted}",
            f"{len(nak_burst)} NAKs ({len(bad)} not BAD_CRC) for {burst} damaged frames; {counted}",
        )

    def _raw_typed(self, name: str, msg: Message, type_id: int) -> _Exchange:
        s = self.s
        first = [msg]

        def build() -> tuple[bytes, _Sent]:
            m = first.pop() if first else s.next_message(MessageType.TIME_PING, host_time_us=s.host_us())
            data = raw_frame(0x10, type_id, m.seq, m.device_time_us, _payload(m))
            return data, _Sent(m.seq, type_id, 0, True, name)

        def match(r: _Rx, sent: _Sent) -> bool:
            return r.msg.type is MessageType.NAK and r.msg["offending_seq"] == sent.seq

        return s.exchange(name, build, match)

    # -- phase: STOP / START / HELLO while streaming (C6.6, C7.5, C6.5, C6.2) --

    def _stop(self, name: str) -> int:
        s = self.s
        ex = s.command(MessageType.STOP, name)
        if not self._expect_ack(name, ("C6.6",), ex) or ex.answer is None:
            raise SuiteAbort(f"{name}: the device does not ACK STOP")
        ack_i = s.rx.index(ex.answer)
        s.drain(max(0.05, 3 * self._period_s()))
        after = [r for r in s.rx[ack_i + 1 :] if r.msg.type is MessageType.FEATURE_FRAME]
        self.check(
            f"{name}: no FEATURE_FRAME after the ACK",
            ("C7.5", "C6.6"),
            not after,
            f"{len(after)} FEATURE_FRAMEs after STOP's ACK",
            f"{len(after)} FEATURE_FRAMEs followed STOP's ACK",
        )
        return ack_i

    def _stop_start(self) -> None:
        s, ctx = self.s, self.ctx
        start_i = ctx.clean_window[0]
        ack_i = self._stop("STOP while streaming")
        ctx.stream_segments.append((start_i, ack_i))
        ex = s.command(MessageType.STOP, "STOP in CONFIGURED")
        self._expect_ack("STOP in CONFIGURED", ("C6.6",), ex)
        # The configuration was kept (and the invalid CONFIGURE in CONFIGURED did not replace it).
        ex, ack_i = self._start("START after STOP")
        self._first_frame_check(ex, ack_i, "first FEATURE_FRAME after restart")
        frames = self._frames_after(ack_i, 5, 0.5 + 5 * self._period_s())
        counts = {len(r.msg["windows"]) for r in frames}
        self.check(
            "configuration kept by STOP",
            ("C6.6", "C6.4"),
            counts == {1},
            f"{len(frames)} frames, window counts {sorted(counts)}",
            f"frames after restart carry window counts {sorted(counts)}, configured 1",
        )
        # HELLO while streaming: stops, answers CAPABILITIES, clears the configuration.
        hello = s.command(
            MessageType.HELLO,
            "HELLO while streaming",
            protocol_major=1,
            protocol_minor=0,
            host_time_us=s.host_us(),
        )
        if hello.answer is None or hello.answer.msg.type is not MessageType.CAPABILITIES:
            self.check(
                "HELLO while streaming",
                ("C6.2",),
                False,
                "no CAPABILITIES",
                "HELLO while streaming not answered",
            )
            raise SuiteAbort("HELLO while streaming was not answered")
        cap_i = s.rx.index(hello.answer)
        ctx.stream_segments.append((ack_i, cap_i))
        s.drain(max(0.05, 3 * self._period_s()))
        after = [r for r in s.rx[cap_i + 1 :] if r.msg.type is MessageType.FEATURE_FRAME]
        ex = s.command(MessageType.START, "START after HELLO")
        got = ex.answer.msg if ex.answer is not None else None
        cleared = got is not None and got.type is MessageType.NAK and got["code"] == NakCode.BAD_STATE
        self.check(
            "HELLO while streaming stops and clears",
            ("C6.2",),
            not after and cleared,
            f"{len(after)} frames after CAPABILITIES; START then drew {got.name if got else 'nothing'}",
            ("streaming went on after HELLO's answer; " if after else "")
            + ("" if cleared else "START after HELLO was not NAKed BAD_STATE (configuration not cleared)"),
        )
        self._latency_check("HELLO answer time", ("C7.1",), [hello], HELLO_REPLY_S)

    # -- phase: mask and reacquire (C6.7, C7.7) -------------------------------

    def _mask_fields(self, window: int, applies_from: int, *, nan: bool = False) -> dict[str, Any]:
        caps = self.ctx.caps
        w = caps["sensor_width"] if caps else 128
        h = caps["sensor_height"] if caps else 128
        eu, ev = -4.0 * w, h / 2.0
        # Two lines through the epipole, towards the top and bottom of the middle column: a wide wedge.
        lines = []
        for pu, pv in ((w / 2.0, -1.0), (w / 2.0, h + 1.0)):
            a, b = ev - pv, pu - eu
            c = -(a * eu + b * ev)
            lines.append((a, b, c))
        return {
            "window": window,
            "applies_from_frame": applies_from,
            "epipole_u": math.nan if nan else eu,
            "epipole_v": ev,
            "line1_a": lines[0][0],
            "line1_b": lines[0][1],
            "line1_c": lines[0][2],
            "line2_a": lines[1][0],
            "line2_b": lines[1][1],
            "line2_c": lines[1][2],
            "dilation_px": 1,
        }

    def _mask(self) -> None:
        s, ctx, caps = self.s, self.ctx, self.ctx.caps
        assert caps is not None
        clauses = ("C6.7", "C7.7")
        if not caps["features"] & (Features.SELF_WINDOW_3D | Features.SELF_WINDOW_2D):
            self.not_testable(
                "mask and reacquire timing", ("C7.7",), "the device declares no self-window mode"
            )
            ex = s.command(MessageType.REACQUIRE, window=0)
            self._expect_nak("REACQUIRE without a self-window mode", ("C6.7",), ex, NakCode.BAD_STATE)
            return
        mode = (
            SelfWindowMode.MODE_3D if caps["features"] & Features.SELF_WINDOW_3D else SelfWindowMode.MODE_2D
        )
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields(mode=mode))
        if not self._expect_ack(f"CONFIGURE self-window mode {mode.name}", ("C6.4",), ex):
            return
        ex, ack_i = self._start("START in self-window mode")
        period = self._period_s()
        frames = self._frames_after(ack_i, 10, 0.5 + 10 * period)
        if not frames:
            self.check(
                "self-window streaming", clauses, False, "no frames", "no FEATURE_FRAME in self-window mode"
            )
            return
        if mode is SelfWindowMode.MODE_3D:
            ex = s.command(MessageType.MASK_UPDATE, **self._mask_fields(caps["max_windows"], 0))
            self._expect_nak("MASK_UPDATE bad window index", ("C6.7",), ex, NakCode.BAD_VALUE)
            ex = s.command(MessageType.MASK_UPDATE, **self._mask_fields(0, 0, nan=True))
            self._expect_nak("MASK_UPDATE non-finite epipole", ("C6.7",), ex, NakCode.BAD_VALUE)
            s.drain(0.005)
            last = [r for r in s.rx if r.msg.type is MessageType.FEATURE_FRAME][-1].msg["frame_id"]
            # Far enough ahead that the update surely arrives before that frame's exposure.
            lead = max(10, math.ceil(0.03 / period))
            applies = last + lead
            sent = s.send(MessageType.MASK_UPDATE, **self._mask_fields(0, applies))
            send_i = len(s.rx)
            window = self._frames_until(
                lambda fid: fid >= applies + MASK_LATENESS_FRAMES + 10, 1.0 + (lead + 20) * period, send_i
            )
            self._judge_mask(sent, send_i, applies, window)
            # REACQUIRE: REACQUIRING within 2 frames, and the mask is gone.
            sent_r = s.send(MessageType.REACQUIRE, window=0)
            r_i = len(s.rx)
            last = window[-1].msg["frame_id"] if window else applies
            after = self._frames_until(lambda fid: fid >= last + 10, 0.5 + 20 * period, r_i)
            self._judge_reacquire(sent_r, r_i, after, mask_applied=True)
        else:
            sent_r = s.send(MessageType.REACQUIRE, window=0)
            r_i = len(s.rx)
            last = frames[-1].msg["frame_id"]
            after = self._frames_until(lambda fid: fid >= last + 10, 0.5 + 20 * period, r_i)
            self._judge_reacquire(sent_r, r_i, after, mask_applied=False)
            self.not_testable(
                "mask timing", ("C7.7",), "the device declares no 3D self-window mode (REACQUIRE tested)"
            )
        stop_i = self._stop("STOP in self-window mode")
        ctx.stream_segments.append((ack_i, stop_i))

    def _frames_until(self, done: Callable[[int], bool], timeout: float, since: int) -> list[_Rx]:
        s = self.s
        end = time.monotonic() + timeout
        while True:
            frames = [r for r in s.rx[since:] if r.msg.type is MessageType.FEATURE_FRAME]
            if (frames and done(frames[-1].msg["frame_id"])) or time.monotonic() >= end:
                return frames
            s.pump(0.01)

    def _device_time_of(self, host_us: float) -> float | None:
        fit = self._clock_fit()
        return None if fit is None else fit.to_device(host_us)

    def _judge_mask(self, sent: _Sent, since: int, applies: int, frames: list[_Rx]) -> None:
        clauses = ("C6.7", "C7.7")
        if not frames:
            self.check("MASK_UPDATE applied", clauses, False, "no frames after MASK_UPDATE", "no frames")
            return
        # Reception bound on the device clock: host send time mapped, plus the worst round trip.
        rx_dev = self._device_time_of(sent.host_us)
        rt = max((smp.round_trip_us for smp in self.ctx.samples), default=0.0)
        f_first = applies
        if rx_dev is not None:
            later = [
                r.msg["frame_id"]
                for r in frames
                if r.msg["exposure_time_us"] - 0.5e6 * self._period_s() > rx_dev + rt
            ]
            if later:
                f_first = max(applies, later[0])
        deadline = f_first + MASK_LATENESS_FRAMES
        masked = [
            (r.msg["frame_id"], bool(r.msg["windows"][0]["flags"] & WindowFlags.MASKED))
            for r in frames
            if r.msg["windows"]
        ]
        early = [fid for fid, m in masked if m and fid < applies]
        missing = [fid for fid, m in masked if not m and fid >= deadline]
        first_masked = next((fid for fid, m in masked if m), None)
        ok = not early and not missing and first_masked is not None
        self.check(
            "MASK_UPDATE applied",
            clauses,
            ok,
            f"applies_from {applies}, first MASKED frame {first_masked} (latest allowed {deadline}), "
            f"{len(masked)} frames watched",
            (f"MASKED before applies_from_frame on {early[:3]}; " if early else "")
            + (f"not MASKED from frame {deadline} on: {missing[:3]}…" if missing else "")
            + ("; never MASKED" if first_masked is None else ""),
        )

    def _judge_reacquire(self, sent: _Sent, since: int, frames: list[_Rx], *, mask_applied: bool) -> None:
        clauses = ("C6.7", "C7.7")
        rx_dev = self._device_time_of(sent.host_us)
        rt = max((smp.round_trip_us for smp in self.ctx.samples), default=0.0)
        ids = [r for r in frames if r.msg["windows"]]
        if not ids:
            self.check("REACQUIRE applied", clauses, False, "no frames after REACQUIRE", "no frames")
            return
        first_after = ids[0].msg["frame_id"]
        if rx_dev is not None:
            # The frame after the last one received that was exposed before the reception bound:
            # counting from received frames would skip a REACQUIRING frame lost on the link.
            bound = rx_dev + rt + 0.5e6 * self._period_s()
            before = [
                r.msg["frame_id"]
                for r in self.s.rx[max(0, since - 400) :]
                if r.msg.type is MessageType.FEATURE_FRAME and r.msg["exposure_time_us"] <= bound
            ]
            if before:
                first_after = before[-1] + 1
        deadline = first_after + MASK_LATENESS_FRAMES
        reacq = [r.msg["frame_id"] for r in ids if r.msg["windows"][0]["flags"] & WindowFlags.REACQUIRING]
        hit = next((fid for fid in reacq if fid <= deadline), None)
        still_masked = [
            r.msg["frame_id"]
            for r in ids
            if r.msg["frame_id"] > deadline and r.msg["windows"][0]["flags"] & WindowFlags.MASKED
        ]
        seen = {r.msg["frame_id"] for r in ids}
        if hit is None and not set(range(first_after, deadline + 1)) <= seen:
            # REACQUIRING marks one frame; the device dropped frames there (C7.9), so it may be unseen.
            self.check(
                "REACQUIRE applied",
                clauses,
                None,
                "",
                f"frames {first_after}..{deadline} not all received (dropped by the device): not judged",
            )
            return
        ok = hit is not None and not still_masked
        self.check(
            "REACQUIRE applied",
            clauses,
            ok,
            f"REACQUIRING on frame {reacq[0] if reacq else None} (latest allowed {deadline})"
            + (", mask dropped" if mask_applied and not still_masked else ""),
            ("no REACQUIRING by the deadline" if hit is None else "")
            + (f" MASKED after REACQUIRE on {still_masked[:3]}" if still_masked else ""),
        )

    # -- phase: raw frames (C6.8, C4.7) ---------------------------------------

    def _raw(self) -> None:
        s, caps = self.s, self.ctx.caps
        assert caps is not None
        if not caps["features"] & Features.RAW_FRAMES:
            ex = s.command(MessageType.RAW_REQUEST)
            self._expect_nak("RAW_REQUEST without RAW_FRAMES", ("C6.8",), ex, NakCode.UNKNOWN_TYPE)
            self.not_testable("raw frames", ("C4.7",), "the device declares no RAW_FRAMES feature")
            return
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields())
        if not self._expect_ack("CONFIGURE for raw frames", ("C6.4",), ex):
            return
        w, h = caps["sensor_width"], caps["sensor_height"]
        row_bytes = -(-w // 8)
        for _ in range(1 + HOST_RETRIES):
            before, errors_before = len(s.rx), len(s.errors)
            sent = s.send(MessageType.RAW_REQUEST)

            def complete(before: int = before) -> bool:
                rows = sum(r.msg["rows"] for r in s.rx[before:] if r.msg.type is MessageType.RAW_CHUNK)
                return rows >= h

            end = time.monotonic() + 2.0
            while not complete() and time.monotonic() < end:
                if any(
                    r.msg.type is MessageType.NAK and r.msg["offending_seq"] == sent.seq
                    for r in s.rx[before:]
                ):
                    break
                s.pump(0.02)
            s.drain(0.01)
            # A chunk lost on the link is C3.3's (and C2.2's) finding: ask again rather than fail
            # C4.7.  Lost shows as a seq gap, or, for the last chunk, which no frame follows within
            # the window, as a frame the decoder had to throw away.
            window = s.rx[before:]
            damaged = len(s.errors) > errors_before
            if not damaged and not any(_seq_gap(a.msg, b.msg) for a, b in itertools.pairwise(window)):
                break
        chunks = [r.msg for r in s.rx[before:] if r.msg.type is MessageType.RAW_CHUNK]
        problems = []
        if not chunks:
            problems.append("no RAW_CHUNK")
        else:
            if len({c["frame_id"] for c in chunks}) != 1:
                problems.append("chunks of several frame ids")
            covered: list[int] = []
            for c in chunks:
                covered.extend(range(c["first_row"], c["first_row"] + c["rows"]))
                if c["width_px"] != w:
                    problems.append(f"width_px {c['width_px']}")
                if len(c["data"]) != c["rows"] * row_bytes:
                    problems.append(f"data_len {len(c['data'])} for {c['rows']} rows")
                pad = w % 8
                if pad:
                    mask = 0xFF & ~((1 << pad) - 1)
                    if any(c["data"][i] & mask for i in range(row_bytes - 1, len(c["data"]), row_bytes)):
                        problems.append("padding bits set")
            if covered != list(range(h)):
                problems.append(f"rows covered {len(covered)} (of {h}), not 0..{h - 1} once in order")
        self.check(
            "RAW_REQUEST answered by RAW_CHUNKs",
            ("C4.7", "C6.8"),
            not problems,
            f"{len(chunks)} chunks, {sum(c['rows'] for c in chunks)} rows",
            "; ".join(dict.fromkeys(problems)),
        )

    # -- judged on the whole record -------------------------------------------

    def _clock_fit(self) -> ClockFit | None:
        s, ctx = self.s, self.ctx
        samples = []
        for r in s.rx:
            if r.msg.type is MessageType.TIME_PONG:
                t0 = s.pings.get(r.msg["host_time_us"])
                if t0 is not None:
                    samples.append(
                        sync_sample(t0, r.host_us, r.msg["device_rx_time_us"], r.msg.device_time_us)
                    )
        ctx.samples = samples
        if len(samples) < 2:
            return None
        ctx.fit = fit_clock(samples[-256:])
        return ctx.fit

    def _judge_record(self) -> None:
        s = self.s
        if not s.rx:
            return
        self._judge_integrity()
        self._judge_sequence()
        self._judge_time()
        self._judge_answers()
        self._judge_timesync()
        if self.ctx.caps is not None and self.ctx.clean_window[1] > 0:
            self._judge_rate()
            self._judge_features()
            self._judge_heartbeat()

    def _judge_integrity(self) -> None:
        s = self.s
        errs = [e for _, e in s.errors]
        kinds: dict[str, int] = {}
        for e in errs:
            kinds[type(e).__name__] = kinds.get(type(e).__name__, 0) + 1
        n = len(s.rx)
        self.check(
            "device frames intact",
            ("C1.1", "C2.1", "C2.2"),
            not errs,
            f"{n} frames decoded, {len(errs)} damaged" + (f" ({kinds})" if kinds else ""),
            f"{len(errs)} frames from the device failed to decode: {kinds}",
        )
        # C1.2 canonical COBS and C4.1/C2.4 exact layout: re-encoding reproduces every intact frame.
        noncanon = relayout = intact = 0
        start = bytes(s.raw).find(b"\x00")  # the first chunk may be a frame cut by the session start
        for chunk in bytes(s.raw[start + 1 :]).split(b"\x00"):
            if not chunk:
                continue
            try:
                frame = _cobs.decode(chunk)
                msg = parse_frame(frame)
            except ProtocolError:
                continue
            intact += 1
            if _cobs.encode(frame) != chunk:
                noncanon += 1
            if msg.version[1] == 0 and encode_frame(msg) != frame:
                relayout += 1
        self.check(
            "canonical COBS",
            ("C1.2",),
            noncanon == 0 and intact > 0,
            f"{intact} intact frames, {noncanon} not canonically encoded",
            f"{noncanon} frames not in canonical COBS",
        )
        self.check(
            "payload layout and encodings",
            ("C4.1", "C2.4"),
            relayout == 0 and intact > 0,
            f"{intact} frames re-encode byte for byte, {relayout} differ",
            f"{relayout} frames differ from their re-encoding (padding, text or layout)",
        )
        caps = self.ctx.caps
        versions = {r.msg.version for r in s.rx}
        want = (caps["protocol_major"], caps["protocol_minor"]) if caps else (1, 0)
        self.check(
            "version byte",
            ("C3.1",),
            versions == {want} and s.decoder.counters["bad_version"] == 0,
            f"frame versions {sorted(versions)}, CAPABILITIES says {want[0]}.{want[1]}",
            f"frame versions {sorted(versions)} (CAPABILITIES {want}), "
            f"{s.decoder.counters['bad_version']} of another major",
        )
        wrong = [r.msg.name for r in s.rx if not 0x40 <= int(r.msg.type) <= 0x7F]
        unknown = s.decoder.counters["unknown_type"]
        self.check(
            "device-to-host type ids",
            ("C3.2",),
            not wrong and unknown == 0,
            f"{len({r.msg.name for r in s.rx})} types seen, {len(wrong)} host-to-device, {unknown} unknown",
            f"host-to-device types from the device: {sorted(set(wrong))}; {unknown} unknown",
        )

    def _judge_sequence(self) -> None:
        s = self.s
        gaps = [_seq_gap(a.msg, b.msg) for a, b in zip(s.rx, s.rx[1:], strict=False)]
        bad = [g for g in gaps if g]
        self.check(
            "sequence continuity",
            ("C3.3",),
            not bad,
            f"{len(s.rx)} frames, {len(bad)} seq gaps ({sum(bad)} frames lost)",
            f"{len(bad)} gaps in the device's seq, {sum(bad)} frames missing",
        )

    def _judge_time(self) -> None:
        s = self.s
        back = [
            (a.msg.device_time_us, b.msg.device_time_us)
            for a, b in zip(s.rx, s.rx[1:], strict=False)
            if b.msg.device_time_us < a.msg.device_time_us
        ]
        span = (s.rx[-1].msg.device_time_us - s.rx[0].msg.device_time_us) / 1e6
        self.check(
            "header time non-decreasing",
            ("C3.4", "C7.8"),
            not back,
            f"{len(s.rx)} frames over {span:.2f} s of device clock, {len(back)} steps back",
            f"{len(back)} steps back, e.g. {back[:2]}",
        )
        late = [
            r.msg
            for r in s.rx
            if r.msg.type is MessageType.FEATURE_FRAME and r.msg["exposure_time_us"] > r.msg.device_time_us
        ]
        self.check(
            "exposure time at most the header time",
            ("C7.8",),
            not late,
            f"{len(late)} frames with exposure_time_us after their header time",
            f"{len(late)} frames, e.g. frame {late[0]['frame_id'] if late else ''}",
        )

    def _judge_answers(self) -> None:
        s = self.s
        per_seq: dict[int, list[Message]] = {}
        for r in s.rx:
            m = r.msg
            if m.type is MessageType.ACK:
                per_seq.setdefault(m["acked_seq"], []).append(m)
            elif m.type is MessageType.NAK:
                per_seq.setdefault(m["offending_seq"], []).append(m)
        problems = []
        for seq, answers in per_seq.items():
            sent = s.sent.get(seq)
            if sent is None:
                # A damaged frame's NAK names whatever bytes stood where a seq would be (a hint,
                # C6.11): garbage may name any seq.  Any other answer must name a frame we sent.
                hints = all(a.type is MessageType.NAK and a["code"] in _DAMAGE_CODES for a in answers)
                if not hints:
                    problems.append(f"answer to seq {seq} that was never sent")
                continue
            if len(answers) > 1:
                problems.append(f"{len(answers)} answers to {sent.label} (seq {seq})")
            for a in answers:
                if a.type is MessageType.ACK:
                    if sent.type_id not in [int(t) for t in _HOST_COMMANDS]:
                        problems.append(f"ACK of {sent.label}")
                    if a["acked_type"] != sent.type_id:
                        problems.append(f"ACK of {sent.label} names type {a['acked_type']:#04x}")
                elif sent.intact and a["offending_type"] != sent.type_id:
                    problems.append(f"NAK of {sent.label} names type {a['offending_type']:#04x}")
        self.check(
            "one answer per frame, naming it",
            ("C6.10",),
            not problems,
            f"{sum(len(v) for v in per_seq.values())} ACK/NAK for {len(s.sent)} frames sent, "
            f"{len(problems)} problems",
            "; ".join(problems[:4]),
        )
        cmds = [
            e for e in s.exchanges if e.sent.type_id in [int(t) for t in _HOST_COMMANDS] or not e.sent.intact
        ]
        cmds = [
            e
            for e in cmds
            if e.answer is not None and e.answer.msg.type in (MessageType.ACK, MessageType.NAK)
        ]
        self._latency_check_device("command answer time", ("C7.2",), cmds, COMMAND_REPLY_S)

    def _latency_check_device(
        self, name: str, clauses: Sequence[str], exchanges: Sequence[_Exchange], limit_s: float
    ) -> None:
        """Host round trip per answer; over the limit, the device-side estimate from the clock fit decides."""
        fit = self.ctx.fit or self._clock_fit()
        host = []
        dev = []
        for e in exchanges:
            if e.latency_us is None or e.attempts != 1 or e.answer is None:
                continue
            host.append(e.latency_us)
            if fit is not None:
                dev.append(e.answer.msg.device_time_us - fit.to_device(e.sent.host_us))
        if not host:
            self.check(name, clauses, None, "", "no answers to time")
            return
        limit = limit_s * 1e6
        over = [i for i, h in enumerate(host) if h > limit and (not dev or dev[i] > limit)]
        self.check(
            name,
            clauses,
            not over,
            f"{len(host)} answers, host round trip median {statistics.median(host) / 1e3:.2f} ms, "
            f"max {max(host) / 1e3:.2f} ms"
            + (f", device-side max {max(dev) / 1e3:.2f} ms" if dev else "")
            + f" (limit {limit_s * 1e3:g} ms)",
            f"{len(over)} answers later than {limit_s * 1e3:g} ms "
            f"(worst {max(host) / 1e3:.2f} ms round trip)",
        )

    def _judge_timesync(self) -> None:
        s, ctx = self.s, self.ctx
        fit = self._clock_fit()
        pongs = s.of_type(MessageType.TIME_PONG)
        unknown = [r for r in pongs if r.msg["host_time_us"] not in s.pings]
        self.check(
            "TIME_PONG echoes host_time_us",
            ("C6.9",),
            bool(pongs) and not unknown,
            f"{len(pongs)} pongs for {len(s.pings)} pings, {len(unknown)} with an unknown echo",
            "no TIME_PONG" if not pongs else f"{len(unknown)} pongs echo no ping's host_time_us",
        )
        reply = [r.msg.device_time_us - r.msg["device_rx_time_us"] for r in pongs]
        if reply:
            self.check(
                "TIME_PONG reply time",
                ("C7.3",),
                max(reply) <= PONG_REPLY_S * 1e6 and min(reply) >= 0,
                f"device rx->tx median {statistics.median(reply):.0f} us, max {max(reply)} us "
                f"(limit {PONG_REPLY_S * 1e6:.0f} us)",
                f"pong sent {max(reply)} us after the ping's reception (or before it: min {min(reply)} us)",
            )
        if fit is None:
            self.check("time sync", ("C9.1", "C9.2"), None, "", "fewer than 2 ping/pong samples")
            return
        kept_rt = sorted(smp.round_trip_us for smp in ctx.samples)
        best = kept_rt[0]
        kept = [r for r in kept_rt if r <= 2 * max(best, 1.0)]
        host_span = max(smp.host_mid_us for smp in ctx.samples) - min(smp.host_mid_us for smp in ctx.samples)
        # The midpoint error of a sample is bounded by half its round trip (C9.1), so a residual beyond
        # that means the device's rx/tx timestamps are not its clock at reception and sending.
        bound = statistics.median(kept) / 2 + 50.0
        hm = [smp.host_mid_us for smp in ctx.samples if smp.round_trip_us <= 2 * max(best, 1.0)]
        sxx = sum((h - sum(hm) / len(hm)) ** 2 for h in hm) or 1.0
        sigma_ppm = fit.residual_rms_us / math.sqrt(sxx) * 1e6
        self.check(
            "time sync",
            ("C9.1", "C9.2"),
            fit.residual_rms_us <= bound,
            f"{fit.samples_used} of {len(ctx.samples)} samples over {host_span / 1e6:.2f} s: "
            f"offset {fit.offset_us:.0f} us, drift {fit.drift_ppm:+.1f} ppm (±{sigma_ppm:.1f}), "
            f"residual rms {fit.residual_rms_us:.1f} us, "
            f"round trip min {best:.0f} / median {statistics.median(kept_rt):.0f} us",
            f"residual rms {fit.residual_rms_us:.1f} us exceeds half the round trip + 50 us ({bound:.0f} us)",
        )
        # The clock rate (C7.8) from the better half of the samples by round trip: C9.2's "twice the
        # smallest" filter may keep a handful of samples close in time, whose slope means nothing.
        drift, sigma, n = _robust_drift(ctx.samples)
        self.check(
            "clock rate",
            ("C7.8",),
            None if n < 4 else abs(drift) <= CLOCK_TOLERANCE_PPM + 3 * sigma,
            f"drift {drift:+.1f} ppm ± {sigma:.1f} from {n} samples (limit ±{CLOCK_TOLERANCE_PPM:g} ppm)",
            f"clock drift {drift:+.1f} ppm ± {sigma:.1f} beyond ±{CLOCK_TOLERANCE_PPM:g} ppm"
            if n >= 4
            else "fewer than 4 time-sync samples",
        )

    def _stream_frames(self) -> list[_Rx]:
        lo, hi = self.ctx.clean_window
        return [r for r in self.s.rx[lo:hi] if r.msg.type is MessageType.FEATURE_FRAME]

    def _judge_rate(self) -> None:
        s, ctx = self.s, self.ctx
        frames = self._stream_frames()
        nominal = 1e6 / ctx.rate_hz
        if len(frames) < 3:
            self.check("frame rate", ("C7.4",), False, f"{len(frames)} frames", "too few frames to measure")
            return
        # Device drops are frame_id gaps with no seq gap (the device did not send them, C7.9);
        # frames lost on the link also leave a seq gap and are C3.3's business.
        intervals, fid_back, exp_back, dropped, linklost = [], 0, 0, 0, 0
        for a, b in itertools.pairwise(frames):
            dfid = (b.msg["frame_id"] - a.msg["frame_id"]) & 0xFFFFFFFF
            dt = b.msg["exposure_time_us"] - a.msg["exposure_time_us"]
            if dfid == 0 or dfid > 0x7FFFFFFF:
                fid_back += 1
                continue
            if dt <= 0:
                exp_back += 1
            if dfid == 1:
                intervals.append(dt)
            elif _seq_gap(a.msg, b.msg) == 0 or self._between_has_no_gap(a, b):
                dropped += dfid - 1
            else:
                linklost += dfid - 1
        first, last = frames[0].msg, frames[-1].msg
        span_fid = (last["frame_id"] - first["frame_id"]) & 0xFFFFFFFF
        mean = (last["exposure_time_us"] - first["exposure_time_us"]) / max(span_fid, 1)
        worst_block = self._worst_second(frames, nominal)
        dev = [abs(x - mean) for x in intervals]
        lateness = [r.msg.device_time_us - r.msg["exposure_time_us"] for r in frames]
        captured = span_fid + 1
        sent_frac = 1 - dropped / captured
        ok_mean = (
            abs(mean - nominal) <= FRAME_RATE_TOLERANCE * nominal
            and abs(worst_block - nominal) <= FRAME_RATE_TOLERANCE * nominal
        )
        ok_ids = fid_back == 0 and exp_back == 0
        ok_late = max(lateness) <= nominal + 1
        ok_sent = sent_frac >= MIN_DELIVERED_FRACTION
        measured = (
            f"{ctx.rate_hz} Hz: period mean {mean:.1f} us "
            f"(nominal {nominal:.1f}, worst 1-s mean {worst_block:.1f}), "
            f"jitter p99 {_pct(dev, 0.99):.1f} us max {max(dev, default=0):.1f} us, "
            f"send lag max {max(lateness)} us, {len(frames)} frames received of {captured} captured "
            f"({dropped} dropped by the device, {linklost} lost on the link)"
        )
        problems = []
        if not ok_mean:
            problems.append(
                f"mean period {mean:.1f} us / worst second {worst_block:.1f} us, nominal {nominal:.1f} ±1%"
            )
        if not ok_ids:
            problems.append(f"{fid_back} frame_id steps back, {exp_back} exposure times not increasing")
        if not ok_late:
            problems.append(f"a frame sent {max(lateness)} us after its exposure (more than one period)")
        if not ok_sent:
            problems.append(
                f"the device sent only {sent_frac:.1%} of the frames it captured "
                f"(at least {MIN_DELIVERED_FRACTION:.0%} at the declared rate)"
            )
        self.check(
            "frame rate", ("C7.4",), ok_mean and ok_ids and ok_late and ok_sent, measured, "; ".join(problems)
        )
        # C7.9: frames the device did not send are counted in STATUS.frames_dropped.
        sts = [
            r.msg for r in s.rx[ctx.clean_window[0] : ctx.clean_window[1]] if r.msg.type is MessageType.STATUS
        ]
        if len(sts) >= 2:
            counted = sts[-1]["frames_dropped"] - sts[0]["frames_dropped"]
            # Only drops between the two STATUS can be compared; count those.
            lo = s.rx.index(next(r for r in s.rx[ctx.clean_window[0] :] if r.msg is sts[0]))
            hi = s.rx.index(next(r for r in s.rx[lo:] if r.msg is sts[-1]))
            seen = self._device_drops(lo, hi)
            lost = any(
                _seq_gap(a.msg, b.msg) for a, b in zip(s.rx[lo:hi], s.rx[lo + 1 : hi + 1], strict=False)
            )
            self.check(
                "dropped frames counted",
                ("C7.9",),
                # A drop counted just before one STATUS shows as a gap just after it: allow that much.
                abs(seen - counted) <= 3 + 0.02 * seen or (lost and counted >= seen),
                f"{seen} frame ids skipped, STATUS.frames_dropped +{counted}",
                f"{seen} frame ids skipped by the device but frames_dropped grew by {counted}",
            )
        else:
            self.check("dropped frames counted", ("C7.9",), None, "", "fewer than 2 STATUS while streaming")

    def _between_has_no_gap(self, a: _Rx, b: _Rx) -> bool:
        """True when no device frame was lost (seq gap) between the recorded messages ``a`` and ``b``."""
        pos, cum = self._gap_index()
        return cum[pos[id(b)]] == cum[pos[id(a)]]

    def _gap_index(self) -> tuple[dict[int, int], list[int]]:
        """Position of each recorded message, and the running count of seq gaps up to each (cached)."""
        rx = self.s.rx
        cached = getattr(self, "_gaps", None)
        if cached is not None and cached[0] == len(rx):
            return cached[1], cached[2]
        pos = {id(r): i for i, r in enumerate(rx)}
        cum = [0] * len(rx)
        for i in range(1, len(rx)):
            cum[i] = cum[i - 1] + (1 if _seq_gap(rx[i - 1].msg, rx[i].msg) else 0)
        self._gaps = (len(rx), pos, cum)
        return pos, cum

    def _device_drops(self, lo: int, hi: int) -> int:
        s = self.s
        prev: _Rx | None = None
        n = 0
        for k in range(lo, hi + 1):
            r = s.rx[k]
            if r.msg.type is not MessageType.FEATURE_FRAME:
                continue
            if prev is not None:
                dfid = (r.msg["frame_id"] - prev.msg["frame_id"]) & 0xFFFFFFFF
                if 1 < dfid < 0x7FFFFFFF and self._between_has_no_gap(prev, r):
                    n += dfid - 1
            prev = r
        return n

    @staticmethod
    def _worst_second(frames: list[_Rx], nominal: float) -> float:
        """The mean period over each 1-s block of exposure time; the one farthest from nominal."""
        worst = None
        i = 0
        n = len(frames)
        while i < n:
            j = i
            t0 = frames[i].msg["exposure_time_us"]
            while j + 1 < n and frames[j + 1].msg["exposure_time_us"] - t0 <= 1e6:
                j += 1
            if j > i and frames[j].msg["exposure_time_us"] - t0 >= 0.5e6:
                dfid = (frames[j].msg["frame_id"] - frames[i].msg["frame_id"]) & 0xFFFFFFFF
                m = (frames[j].msg["exposure_time_us"] - t0) / max(dfid, 1)
                if worst is None or abs(m - nominal) > abs(worst - nominal):
                    worst = m
            i = j + 1
        return worst if worst is not None else nominal

    def _judge_features(self) -> None:
        s, ctx = self.s, self.ctx
        frames = [r.msg for r in s.rx if r.msg.type is MessageType.FEATURE_FRAME]
        w = ctx.window
        problems: list[str] = []
        flags_bad: list[str] = []
        for m in frames[:5000]:
            wins = m["windows"]
            if len(wins) != 1:
                problems.append(f"frame {m['frame_id']}: {len(wins)} windows, configured 1")
                continue
            x = wins[0]
            fl = x["flags"]
            if fl & 0xF0:
                flags_bad.append(f"frame {m['frame_id']}: reserved flag bits {fl:#x}")
            lost = bool(fl & WindowFlags.LOST)
            if lost != (x["m00"] == 0):
                flags_bad.append(f"frame {m['frame_id']}: LOST={lost} with m00={x['m00']}")
            if fl & WindowFlags.SATURATED:
                continue
            if x["m00"] == 0:
                if any(x[k] for k in ("m10", "m01", "m20", "m11", "m02")):
                    problems.append(f"frame {m['frame_id']}: m00 = 0 with non-zero moments")
            else:
                cu, cv = x["m10"] / x["m00"], x["m01"] / x["m00"]
                if not (w["x0"] <= cu < w["x1"] and w["y0"] <= cv < w["y1"]):
                    problems.append(
                        f"frame {m['frame_id']}: centroid ({cu:.1f}, {cv:.1f}) outside the window"
                    )
                if x["m20"] * x["m00"] < x["m10"] ** 2 or x["m02"] * x["m00"] < x["m01"] ** 2:
                    problems.append(f"frame {m['frame_id']}: negative variance")
        stream_none = self._stream_frames()
        frontier = [
            r.msg["frame_id"]
            for r in stream_none
            for x in r.msg["windows"]
            if (x["f_max_u"], x["f_max_v"], x["f_min_u"], x["f_min_v"]) != (NO_POINT,) * 4
        ]
        if frontier:
            problems.append(f"{len(frontier)} frames with frontier points outside 3D mode")
        masked = [
            r.msg["frame_id"]
            for r in stream_none
            for x in r.msg["windows"]
            if x["flags"] & WindowFlags.MASKED
        ]
        if masked:
            flags_bad.append(f"{len(masked)} frames MASKED without a mask")
        self.check(
            "feature frame contents",
            ("C4.4",),
            not problems,
            f"{len(frames)} frames: window counts, moments consistent, frontier 0xFFFF outside 3D mode",
            "; ".join(problems[:3]),
        )
        self.check(
            "window flags",
            ("C4.5", "C2.4"),
            not flags_bad,
            f"{len(frames)} frames: LOST iff m00 = 0, reserved bits 0",
            "; ".join(flags_bad[:3]),
        )

    def _judge_heartbeat(self) -> None:
        s, ctx = self.s, self.ctx
        gaps_stream: list[float] = []
        for lo, hi in ctx.stream_segments:
            sts = [r for r in s.rx[lo : hi + 1] if r.msg.type is MessageType.STATUS]
            for a, b in itertools.pairwise(sts):
                if self._between_has_no_gap(a, b):
                    gaps_stream.append((b.msg.device_time_us - a.msg.device_time_us) / 1e3)
        idle_gaps: list[float] = []
        for lo, hi in ctx.idle_segments:
            seg = [
                r
                for r in s.rx[max(lo, 0) : hi]
                if r.msg.type in (MessageType.CAPABILITIES, MessageType.STATUS)
            ]
            for a, b in itertools.pairwise(seg):
                if self._between_has_no_gap(a, b):
                    idle_gaps.append((b.msg.device_time_us - a.msg.device_time_us) / 1e3)
        limit_s, limit_i = STATUS_PERIOD_STREAMING_S * 1e3, STATUS_PERIOD_IDLE_S * 1e3
        ok = bool(gaps_stream) and max(gaps_stream) <= limit_s and all(g <= limit_i for g in idle_gaps)
        self.check(
            "STATUS heartbeat",
            ("C7.6",),
            ok,
            f"streaming: {len(gaps_stream)} intervals, max {max(gaps_stream, default=math.nan):.1f} ms "
            f"(limit {limit_s:g}); idle: max {max(idle_gaps, default=math.nan):.1f} ms (limit {limit_i:g})",
            "no STATUS interval measured while streaming"
            if not gaps_stream
            else f"longest STATUS interval {max(gaps_stream):.1f} ms streaming, "
            f"{max(idle_gaps, default=0):.1f} ms idle",
        )


def _robust_drift(samples: Sequence[SyncSample]) -> tuple[float, float, int]:
    """(drift ppm, its standard error ppm, samples used): least squares over the half with the shortest
    round trips (the error of a sample's midpoint grows with its round trip)."""
    if len(samples) < 4:
        return math.nan, math.nan, len(samples)
    cut = sorted(x.round_trip_us for x in samples)[len(samples) // 2]
    kept = [x for x in samples if x.round_trip_us <= cut]
    n = len(kept)
    hm = sum(x.host_mid_us for x in kept) / n
    dm = sum(x.device_mid_us for x in kept) / n
    sxx = sum((x.host_mid_us - hm) ** 2 for x in kept)
    if n < 4 or sxx <= 0:
        return math.nan, math.nan, n
    rate = sum((x.host_mid_us - hm) * (x.device_mid_us - dm) for x in kept) / sxx
    ss = sum((x.device_mid_us - dm - rate * (x.host_mid_us - hm)) ** 2 for x in kept)
    sigma = max(math.sqrt(ss / (n - 2)), 1.0) / math.sqrt(sxx)
    return (rate - 1.0) * 1e6, sigma * 1e6, n


def _reference_nak(chunk: bytes) -> NakCode:
    """The NAK SPEC.md prescribes for the encoded frame ``chunk`` (no delimiter), per the reference codec."""
    from firmware_protocol import decode_frame

    try:
        decode_frame(chunk)
    except ProtocolError as err:
        return err.code
    raise ValueError("the frame is valid")


# ---------------------------------------------------------------- entry points


def run_link_conformance(
    link: Any, *, duration_s: float = 2.0, junit: str | None = None, device: str = ""
) -> ConformanceReport:
    """Run the suite on an already open ``ByteLink`` (the caller closes it); see ``run_cpv_conformance``."""
    report = CpvConformance(link, duration_s=duration_s, device=device).run()
    if junit is not None:
        write_junit(report, junit)
    return report


def run_cpv_conformance(
    address: str,
    *,
    usb_backend: object | None = None,
    duration_s: float = 2.0,
    junit: str | None = None,
) -> ConformanceReport:
    """Open ``address`` (``serial://...``, ``usb://VID:PID[/SERIAL]``), run every host-testable clause.

    ``duration_s`` is the length of the clean streaming window on which the
    frame rate, jitter and clock fit are measured (the whole run takes about
    1.5 s more, plus up to 1 s waiting for the first idle heartbeat).
    Writes JUnit XML to ``junit`` if given.  Raises what ``open_link``
    raises when the address is malformed or nothing is there
    (``drivers.errors.ConfigurationError``, ``DeviceNotFoundError``,
    ``BackendUnavailableError``); a device that misbehaves, stops answering or
    vanishes mid-run gives a report, never an exception.
    """
    from drivers.cpv_link import open_link

    link = open_link(address, usb_backend=usb_backend)
    try:
        return run_link_conformance(link, duration_s=duration_s, junit=junit, device=address)
    finally:
        link.close()


def main(argv: Sequence[str] | None = None) -> int:
    """``gazeloop conformance DEVICE [--junit FILE] [--duration S]``.

    Prints the table; exit status 0 when every clause passes, 1 when any
    fails, 2 for a bad address or no device there (one line on stderr).
    """
    import argparse
    import sys

    from drivers.errors import GazeloopError

    parser = argparse.ArgumentParser(
        prog="gazeloop conformance",
        description="Test a CPV vision board against firmware_protocol/SPEC.md, clause by clause.",
    )
    parser.add_argument("device", help="serial://<pyserial URL> or usb://VID:PID[/SERIAL]")
    parser.add_argument("--junit", metavar="FILE", help="write JUnit XML (one testcase per clause)")
    parser.add_argument("--duration", metavar="S", type=float, default=2.0, help="streaming window, s (2)")
    args = parser.parse_args(list(argv) if argv is not None else None)
    if args.duration <= 0:
        print("gazeloop conformance: --duration must be > 0", file=sys.stderr)
        return 2
    try:
        report = run_cpv_conformance(args.device, duration_s=args.duration, junit=args.junit)
    except (GazeloopError, OSError) as err:
        print(f"gazeloop conformance: {err}", file=sys.stderr)
        return 2
    print(format_table(report))
    return 0 if report.passed else 1
