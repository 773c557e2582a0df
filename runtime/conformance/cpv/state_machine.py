"""The state machine's clauses: HELLO and CAPABILITIES, the commands in IDLE and CONFIGURED, and
STOP, START and HELLO while streaming (SPEC.md section 6, with C4.2, C4.3, C5.x and C7.1)."""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from typing import Any

from firmware_protocol import (
    MAX_WINDOWS,
    PROTOCOL_VERSION,
    DeviceState,
    Features,
    Message,
    MessageType,
    NakCode,
    SelfWindowMode,
)
from firmware_protocol.clauses import HELLO_REPLY_S, STATUS_PERIOD_IDLE_S
from runtime.conformance.cpv.base import SuiteBase
from runtime.conformance.cpv.frames import _payload, raw_frame
from runtime.conformance.cpv.session import SuiteAbort, _Exchange, _Rx, _Sent

#: HELLO's version fields: the suite speaks this package's version (the header carries the same).
_HELLO = {"protocol_major": PROTOCOL_VERSION[0], "protocol_minor": PROTOCOL_VERSION[1]}


def _echo_note(wrong_way: Sequence[_Rx]) -> str:
    """What the host-to-device frames that came back suggest, for the HELLO failure."""
    names = sorted({r.msg.name for r in wrong_way})
    return (
        f"{len(wrong_way)} frames of host-to-device types came back ({', '.join(names)}): "
        "the link seems to echo what the host sends"
    )


class StateMachineChecks(SuiteBase):
    """The phases handshake, IDLE, CONFIGURE and STOP / START / HELLO of ``CpvConformance``."""

    # -- phase: handshake (C6.2, C7.1, C5.x, C2.4, C3.1) ---------------------

    def _handshake(self) -> None:
        s = self.s
        # C8.1: a 0x00 first ends any partial frame the device holds.  Whatever
        # the device was sending before our HELLO belongs to an earlier session.
        s.write(b"\x00")
        s.drain(0.03)
        s.clear_record()
        ex = s.command(MessageType.HELLO, **_HELLO, host_time_us=s.host_us())
        caps = ex.answer.msg if ex.answer is not None else None
        if caps is None or caps.type is not MessageType.CAPABILITIES:
            got = "no answer" if caps is None else f"{caps.name} {dict(caps.fields)}"
            if s.wrong_way:
                got += f"; {_echo_note(s.wrong_way)}"
            self.check("HELLO answered by CAPABILITIES", ("C6.2", "C7.1"), False, got, f"HELLO drew {got}")
            raise SuiteAbort(f"the device does not answer HELLO with CAPABILITIES ({got})")
        self.ctx.caps = caps
        self._judge_hello_seq(ex, caps)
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

    def _judge_hello_seq(self, ex: _Exchange, caps: Message) -> None:
        """C6.10 (1.1): CAPABILITIES names the HELLO it answers (a 1.0 device's names none: not judged)."""
        if caps["protocol_minor"] < 1:
            return
        got = caps.fields.get("hello_seq")
        self.check(
            "CAPABILITIES names its HELLO",
            ("C6.10",),
            got == ex.sent.seq,
            f"hello_seq {got}, HELLO seq {ex.sent.seq} ({ex.attempts} attempts)",
            f"hello_seq {got} names no HELLO sent (answered seq {ex.sent.seq})",
        )

    def _latency_check(
        self, name: str, clauses: Sequence[str], exchanges: Sequence[_Exchange], limit_s: float
    ) -> None:
        lats = [e.latency_us for e in exchanges if e.latency_us is not None and e.attempts == 1]
        if not lats:
            self.not_run(name, clauses, "no first-attempt answer to time")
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
            {"max_ms": worst / 1e3},
        )

    # -- phase: IDLE state -------------------------------------------------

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
            {"frames_after_ack": len(after)},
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
            **_HELLO,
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
