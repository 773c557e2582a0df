"""The host's side of a CPV session: the link read and written, every message recorded with its host time.

``_Session`` plays the host's part (a ``Sender`` and a ``StreamDecoder``) and keeps the record the
checks judge: what the device sent (``_Rx``, in stream order), what the host sent (``_Sent``), and
each command or probe with the answer it drew (``_Exchange``, resent as C8.2 says).  ``SuiteAbort``
ends a run that cannot go on.

Only device-to-host messages are evidence of how the device behaves (SPEC.md C3.2 gives each type
id one direction).  A message of a host-to-device type that comes back over the link is not the
device speaking: it is a C3.2 violation, most often a link that echoes the host's own frames.  It
is kept apart (``wrong_way``) for C3.2 to report and never enters ``rx``, so no other clause can
be judged, let alone passed, on the host's own frames.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from firmware_protocol import (
    Direction,
    Message,
    MessageType,
    ProtocolError,
    Sender,
    StreamDecoder,
    encode,
    spec_for,
)
from firmware_protocol.clauses import HOST_RETRIES, HOST_RETRY_S

# ---------------------------------------------------------------- recording


@dataclass
class _Rx:
    """One message from the device, with the host time (us) its last byte was read."""

    host_us: int
    msg: Message


def is_device_message(msg: Message) -> bool:
    """True for a message of a device-to-host type: the only kind a device may send (C3.2)."""
    return spec_for(msg.type).direction is Direction.DEVICE_TO_HOST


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
    first_us: int = 0  # host time (us) the first attempt was sent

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
        self.sent: dict[int, _Sent] = {}
        self.exchanges: list[_Exchange] = []
        self.pings: dict[int, int] = {}  # host_time_us in the ping -> host send time
        self.clear_record()

    def clear_record(self) -> None:
        """Forget everything received and decode afresh (what came before belongs to another session)."""
        self.decoder = StreamDecoder()
        self.rx: list[_Rx] = []  # device-to-host messages only: the device's evidence
        self.wrong_way: list[_Rx] = []  # messages of host-to-device types that came back (C3.2)
        self.raw = bytearray()  # every byte received after the session start (C1.2)
        self.errors: list[tuple[int, ProtocolError]] = []  # decode failures after the first good frame

    @staticmethod
    def host_us() -> int:
        return time.monotonic_ns() // 1000

    # -- io ---------------------------------------------------------------

    def pump(self, timeout: float) -> int:
        """Read what the link delivers within ``timeout`` s and record it; how many device messages came."""
        data = self.link.read(4096, max(timeout, 0.0))
        if not data:
            return 0
        now = self.host_us()
        if len(self.raw) < 16 << 20:
            self.raw += data
        n = 0
        for event in self.decoder.feed_events(data):
            if isinstance(event, Message) and not is_device_message(event):
                self.wrong_way.append(_Rx(now, event))
            elif isinstance(event, Message):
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
        """Write ``data`` after a 0x00 (C8.1: a partial frame in the device's buffer costs only itself)."""
        if sent is not None:
            sent.host_us = self.host_us()
            self.sent[sent.seq] = sent
        self.link.write(b"\x00" + data)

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
                ex = _Exchange(label, which, got, n, start, tried[0].host_us)
                self.exchanges.append(ex)
                return ex
        ex = _Exchange(label, tried[0], None, attempts, start, tried[0].host_us)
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
                return m.type is MessageType.CAPABILITIES and self._names_hello(m, s)
            if kind is MessageType.TIME_PING:
                return m.type is MessageType.TIME_PONG and self.pings.get(m["host_time_us"]) is not None
            return False

        return self.exchange(label or kind.name, build, match)

    def _names_hello(self, caps: Message, hello: _Sent) -> bool:
        """Whether ``caps`` may answer ``hello``: it names it (hello_seq, C8.2), or names no HELLO this
        session sent (a 1.0 device's names none; a wrong one is C6.10's to judge, not a lost answer)."""
        named = caps.fields.get("hello_seq")
        if named is None or named == hello.seq:
            return True
        other = self.sent.get(named)
        return other is None or other.type_id != int(MessageType.HELLO)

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
