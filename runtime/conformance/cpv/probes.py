"""Refused frames while the device streams (C6.11 and the clauses each probe tests: C1.3-C1.5,
C2.3, C3.2, C5.1, C5.2, C6.12): each is NAKed as SPEC.md says and changes nothing."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

from firmware_protocol import (
    MAX_ENCODED_BYTES,
    PROTOCOL_VERSION,
    REFUSAL_COUNTER,
    DeviceState,
    Message,
    MessageType,
    NakCode,
    ProtocolError,
    encode,
    encode_frame,
)
from firmware_protocol import cobs as _cobs
from firmware_protocol.clauses import HOST_RETRIES, HOST_RETRY_S, STATUS_PERIOD_STREAMING_S
from runtime.conformance.cpv.base import SuiteBase
from runtime.conformance.cpv.frames import _payload, _seq_gap, _wire, raw_frame
from runtime.conformance.cpv.session import _Exchange, _Rx, _Sent


class RefusedFrameChecks(SuiteBase):
    """The phase of ``CpvConformance`` that probes with refused frames while streaming."""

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
        caps = self.ctx.caps
        if caps is not None and caps["protocol_minor"] >= 1:
            # C6.2 (1.1): the header's version is the one checked; a HELLO whose protocol_major
            # disagrees with it is refused BAD_VALUE and changes nothing (a 1.0 board may instead
            # take it as a HELLO and reset its session, so it is not asked)
            hello = s.next_message(
                MessageType.HELLO, protocol_major=2, protocol_minor=0, host_time_us=s.host_us()
            )
            self._raw_exchange(
                "HELLO of header 1.x with protocol_major 2 -> NAK BAD_VALUE",
                ("C6.2",),
                hello,
                _payload(hello),
                NakCode.BAD_VALUE,
            )
        # C1.3: garbage, then a delimiter, then a good frame: the good frame is served.
        ex = self._ping_after("TIME_PING after garbage", lambda m: b"\x13\x37\xc0\xff\xee\x00" + encode(m))
        damaged += ex.attempts  # each attempt's garbage is one damaged frame for the device
        self.check(
            "good frame after garbage is served",
            ("C1.3",),
            _is_pong(ex),
            "TIME_PONG received" if _is_pong(ex) else "no TIME_PONG",
            f"the TIME_PING after garbage and 0x00 drew {_answer_name(ex)} ({ex.attempts} tries)",
        )
        # C1.4: empty frames draw no NAK and count no error.
        ex = self._ping_after("TIME_PING after empty frames", lambda m: b"\x00\x00\x00" + encode(m))
        s.drain(0.01)
        naks = [r for r in s.rx[ex.start :] if r.msg.type is MessageType.NAK]
        self.check(
            "empty frames ignored",
            ("C1.4",),
            _is_pong(ex) and not naks,
            f"TIME_PONG {'received' if _is_pong(ex) else 'missing'}, {len(naks)} NAK",
            "empty frames drew a NAK" if naks else "the TIME_PING after empty frames was not answered",
        )
        # C5.2: a minor version newer than the device's, with appended bytes, is accepted.
        newer = self._newer_minor()
        ex = self._ping_after(
            f"TIME_PING v1.{newer}",
            lambda m: raw_frame(
                0x10 | newer, int(m.type), m.seq, m.device_time_us, _payload(m) + b"\x07\x07\x07\x07"
            ),
        )
        self.check(
            "newer minor version accepted",
            ("C5.2",),
            _is_pong(ex),
            f"v1.{newer} TIME_PING with 4 extra bytes: " + _answer_name(ex),
            f"a v1.{newer} TIME_PING with appended bytes was not answered by TIME_PONG",
        )
        # Commands the state refuses or ignores while streaming.
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields())
        self._expect_nak("CONFIGURE while streaming", ("C6.4",), ex, NakCode.BAD_STATE)
        ex = s.command(MessageType.MASK_UPDATE, **self._mask_fields(0, 0))
        self._expect_nak("MASK_UPDATE in mode NONE", ("C6.7",), ex, NakCode.BAD_STATE)
        ex = s.command(MessageType.START, "START while streaming")
        self._expect_ack("START while streaming", ("C6.5",), ex)
        # C6.12: a burst of damaged frames; NAKs may be limited, every frame is counted.  A burst
        # whose NAKs all went missing is sent again, as an unanswered command would be (C8.2): a
        # lossy link may lose the one NAK a rate-limiting device sends.
        burst = 10
        nak_burst: list[_Rx] = []
        bursts = 0
        while not nak_burst and bursts <= HOST_RETRIES:
            bursts += 1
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
            s.drain(HOST_RETRY_S)
            nak_burst = [
                r for r in s.rx[b0:] if r.msg.type is MessageType.NAK and r.msg["offending_seq"] in seqs
            ]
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
            self._judge_refusal_counters(
                st1, st2, s.rx[st1_i + 1 : st2_i], s.rx[st2_i + 1 : st2_i + 20], lost
            )
        else:
            self.check(
                "refused frames counted in STATUS", ("C6.11",), False, counted, "no STATUS while streaming"
            )
        self.check(
            "NAK rate limit",
            ("C6.12",),
            1 <= len(nak_burst) <= burst and not bad and ok is not False,
            f"{burst} damaged frames in one write: {len(nak_burst)} NAKs ({bursts} bursts); {counted}",
            f"{len(nak_burst)} NAKs ({len(bad)} not BAD_CRC) for {burst} damaged frames; {counted}",
        )

    def _judge_refusal_counters(
        self, st1: _Rx, st2: _Rx, between: list[_Rx], after: list[_Rx], lost: bool
    ) -> None:
        """C6.11 (1.1): STATUS counts the intact frames refused under each code, as the NAKs between two
        STATUS say (BAD_LENGTH is left out: the probes draw it from damaged frames too).  A frame counted
        just before the second STATUS may have its NAK just after it (``after``)."""
        if st1.msg.version[1] < 1 or st2.msg.version[1] < 1:
            return  # a 1.0 device has no such counters
        naks = Counter(r.msg["code"] for r in between if r.msg.type is MessageType.NAK)
        late = Counter(r.msg["code"] for r in after if r.msg.type is MessageType.NAK)
        wrong = []
        for code, name in REFUSAL_COUNTER.items():
            if code is NakCode.BAD_LENGTH:
                continue
            delta = (st2.msg[name] - st1.msg[name]) & 0xFFFFFFFF
            if not naks[code] <= delta <= naks[code] + late[code] and not (lost and delta >= naks[code]):
                wrong.append(f"{name} +{delta} for {naks[code]} NAK {code.name}")
        counted = ", ".join(
            f"{name} +{(st2.msg[name] - st1.msg[name]) & 0xFFFFFFFF}"
            for code, name in REFUSAL_COUNTER.items()
            if code is not NakCode.BAD_LENGTH
        )
        self.check("intact refusals counted by code", ("C6.11",), not wrong, counted, "; ".join(wrong))

    def _newer_minor(self) -> int:
        """A minor version newer than the device's (CAPABILITIES) and this suite's, for C5.2's probe."""
        caps = self.ctx.caps
        device = caps["protocol_minor"] if caps is not None else 0
        return min(15, max(device, PROTOCOL_VERSION[1]) + 1)

    def _ping_after(self, label: str, wire: Callable[[Message], bytes]) -> _Exchange:
        """A TIME_PING sent as ``wire`` frames it, resent (C8.2) until its TIME_PONG or a NAK naming it."""
        s = self.s
        echo: dict[int, int] = {}  # seq -> the host_time_us its pong must echo

        def build() -> tuple[bytes, _Sent]:
            m = s.next_message(MessageType.TIME_PING, host_time_us=s.host_us())
            s.pings[m["host_time_us"]] = m.device_time_us
            echo[m.seq] = m["host_time_us"]
            return wire(m), _Sent(m.seq, int(m.type), 0, True, label)

        def match(r: _Rx, sent: _Sent) -> bool:
            if r.msg.type is MessageType.NAK:
                return r.msg["offending_seq"] == sent.seq
            return r.msg.type is MessageType.TIME_PONG and r.msg["host_time_us"] == echo[sent.seq]

        return s.exchange(label, build, match)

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


def _is_pong(ex: _Exchange) -> bool:
    return ex.answer is not None and ex.answer.msg.type is MessageType.TIME_PONG


def _answer_name(ex: _Exchange) -> str:
    return ex.answer.msg.name if ex.answer is not None else "no answer"


def _reference_nak(chunk: bytes) -> NakCode:
    """The NAK SPEC.md prescribes for the encoded frame ``chunk`` (no delimiter), per the reference codec."""
    from firmware_protocol import decode_frame

    try:
        decode_frame(chunk)
    except ProtocolError as err:
        return err.code
    raise ValueError("the frame is valid")
