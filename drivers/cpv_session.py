"""The CPV board driver's reconnecting session: the link, its handshake, its threads and its reconnect.

``CpvSession`` owns everything between ``drivers.cpv_board.CpvBoard`` and the byte link: opening the
link, the handshake, the reader and writer threads, the send queue, the answers waited for by seq,
the silence watchdog and the reconnect loop.  The board owns what the frames mean: the capability
check, the frame ids, the newest frame, the run's clock and the outage line.

Handshake (SPEC.md §8, C8.1-C8.3).  Each link opened gets 0x00 + HELLO and is expected to answer
CAPABILITIES (resent after ``answer_timeout_s``, at most ``RESENDS`` times, C8.2); the board's
``on_capabilities`` checks them and gives the CONFIGURE fields; CONFIGURE must be ACKed; a burst of
``SYNC_BURST`` TIME_PINGs fits the device clock (C9.1/C9.2); on a reconnect while streaming, START.
``connect()`` raises ``DeviceNotFoundError`` (and subclasses, from the link), ``DeviceTimeoutError``
("no answer to HELLO", with the decoder's counters when only garbage came) or ``ConfigurationError``
(incompatible board, refused CONFIGURE).

Calls back into the board, and nothing else of it:

* ``on_capabilities(caps)``: once per link opened, before CONFIGURE; returns the CONFIGURE fields or
  raises ``ConfigurationError``.
* ``on_frame(msg, host_s, frame_ids)``: each FEATURE_FRAME once the clock is fitted, with its exposure
  on the host clock (s, ``time.monotonic``) and the ``SessionFrameIds`` of the link it came on.

Both run on whichever thread reads the link: the caller of ``connect()`` during the first handshake,
the reader thread after that (reconnects included).  The counters the session keeps (``naks``,
``reconnects``, ``reconnect_attempts``, ``link_errors``, ``seq_gaps``, ``send_dropped``,
``sync_samples``, ``status``) go into the board's counters dict, given at construction.

Threads.  The reader thread reads the link, dispatches what it decodes, queues a TIME_PING at 10 Hz
for ``FAST_SYNC_S`` after a link opens and at 1 Hz after that, and watches for silence: while
streaming, ``SILENCE_S`` without a byte (a device sends STATUS every 100 ms, C7.6) or a read raising
``LinkBrokenError`` breaks the link; it then reopens it with a backoff (``BACKOFF_S``: 50 ms doubling
to 1 s) for as long as the session is open.  The writer thread sends what ``enqueue`` queued.
``start()`` and ``stop()`` send on the caller's thread and wait for the reader to see the answer.

Never: ``enqueue`` never blocks and never touches the link (a full queue, or no link, drops the
message and counts it in ``send_dropped``), so the loop's ``read``/``write`` never wait on the
board; a lost link never raises out of the reader, and the session never gives up on a board.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time as _time
from collections.abc import Callable, Mapping
from typing import Any

from drivers.cpv_board_clock import ClockTracker
from drivers.cpv_board_frames import SessionFrameIds
from drivers.cpv_link import ByteLink
from drivers.errors import ConfigurationError, DeviceTimeoutError, GazeloopError, LinkBrokenError
from firmware_protocol import (
    COUNTERS,
    PROTOCOL_VERSION,
    ClockFit,
    Message,
    MessageType,
    NakCode,
    ProtocolError,
    StreamDecoder,
    encode,
    message,
)

log = logging.getLogger("drivers.cpv_board")
"""The board driver's logger: what the session logs is about the board."""

RESENDS = 3
"""C8.2: resends before the device is reported as not responding."""
PONG_TIMEOUT_S = 0.05
"""How long one handshake ping waits for its pong (the device has 5 ms, C7.3; the link adds its latency)."""
SYNC_BURST = 10
"""Pings of the handshake's clock sync."""
FAST_SYNC_S = 3.0
"""Ping at 10 Hz for this long after a session starts, then at 1 Hz (SPEC.md §9)."""
SILENCE_S = 0.5
"""While streaming, this long without a byte means the link is dead (STATUS comes every 100 ms, C7.6)."""
READ_CHUNK = 4096
READ_TIMEOUT_S = 0.02
"""The reader's wait per read: bounds how late pings and the silence check run, not the frame latency."""
BACKOFF_S = (0.05, 1.0)
"""First and largest wait between reconnect attempts."""
SEND_QUEUE = 64
"""Messages waiting for the writer thread; beyond that ``enqueue`` drops (counted ``send_dropped``)."""

CapabilitiesCheck = Callable[[Message], Mapping[str, Any]]
"""The board's check of CAPABILITIES: the CONFIGURE fields, or ``ConfigurationError``."""
FrameSink = Callable[[Message, float, SessionFrameIds], None]
"""The board's taker of a FEATURE_FRAME: the message, its host exposure time (s), its link's frame ids."""


def _host_us() -> int:
    return _time.monotonic_ns() // 1000


class _Link:
    """One open link with its decoder: what a reconnect replaces."""

    def __init__(self, link: ByteLink) -> None:
        self.link = link
        self.decoder = StreamDecoder()
        self.clock = ClockTracker()
        self.started_at = _time.monotonic()
        self.frame_ids = SessionFrameIds()


class CpvSession:
    """A board's link, kept open across breaks; see the module docstring for the contract."""

    def __init__(
        self,
        name: str,
        address_text: str,
        *,
        open_link: Callable[[], ByteLink],
        answer_timeout_s: float,
        counts: dict[str, int],
        on_capabilities: CapabilitiesCheck,
        on_frame: FrameSink,
    ) -> None:
        self.name = name
        self.address_text = address_text
        self._open_link = open_link
        self._answer_timeout_s = answer_timeout_s
        self._counts = counts
        self._on_capabilities = on_capabilities
        self._on_frame = on_frame
        self.capabilities: Message | None = None
        """The CAPABILITIES of the current (last) link."""
        self.status: Message | None = None
        """The last STATUS heartbeat."""
        self.last_nak: Message | None = None
        self.fit: ClockFit | None = None
        """The current device-to-host clock fit (microseconds)."""
        self.outage: tuple[float, str] | None = None
        """(monotonic time, why) of the break not yet repaired."""
        self._link: _Link | None = None
        self._seq = 0
        self._write_lock = threading.Lock()
        self._answers: dict[int, Message] = {}
        self._answer_cond = threading.Condition()
        self._sendq: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue(maxsize=SEND_QUEUE)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._want_active = False  # for the reader thread: a reconnect starts streaming again
        self._decoder_totals = dict.fromkeys(COUNTERS, 0)
        self._last_rx_seq: int | None = None
        self._last_rx = _time.monotonic()

    @property
    def connected(self) -> bool:
        """True while a link is up (False while reconnecting)."""
        return self._link is not None

    def decoder_counters(self) -> dict[str, int]:
        """The decoder's counters, summed over every link of the session."""
        out = dict(self._decoder_totals)
        link = self._link
        if link is not None:
            for key, value in dict(link.decoder.counters).items():
                out[key] = out.get(key, 0) + value
        return out

    # -- lifecycle (the caller's thread) ------------------------------------------------------------

    def connect(self) -> None:
        """Open the link and handshake on this thread, then start the reader and writer threads."""
        self._link = self._open(start=False)
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._reader_main, name=f"{self.name} reader", daemon=True),
            threading.Thread(target=self._writer_main, name=f"{self.name} writer", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def start(self) -> None:
        """Send START and wait for its ACK (if the link is down, the reconnect will start streaming)."""
        self._want_active = True
        self._last_rx = _time.monotonic()  # the silence watchdog counts from now
        link = self._link
        if link is None:
            return  # reconnecting: the new link gets START
        # On a break the reader reconnects and its new link gets START.
        with contextlib.suppress(LinkBrokenError):
            self._command_threaded(link, "START")

    def stop(self) -> None:
        """Send STOP and wait briefly for its ACK; never raises (a broken link is simply left alone)."""
        self._want_active = False
        link = self._link
        if link is not None:
            try:
                self._command_threaded(link, "STOP")
            except GazeloopError as err:
                log.debug("%s: STOP: %s", self.name, err)

    def close(self) -> None:
        """Stop the threads and release the link (idempotent)."""
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        link, self._link = self._link, None
        if link is not None:
            self._retire(link)  # decoder_counters() after close still includes this link's decoder
            link.link.close()

    # -- sending ------------------------------------------------------------------------------------

    def enqueue(self, kind: str, fields: dict[str, Any]) -> None:
        """Queue a message for the writer thread; never blocks (a full queue drops it, counted)."""
        try:
            self._sendq.put_nowait((kind, fields))
        except queue.Full:
            self._counts["send_dropped"] += 1

    def _send(self, link: ByteLink, kind: str, fields: Mapping[str, Any]) -> int:
        """Encode with the next seq and the host clock at send, and write; returns the seq."""
        with self._write_lock:
            seq = self._seq
            self._seq = (self._seq + 1) & 0xFFFF
            now = _host_us()
            values = dict(fields)
            if kind in ("TIME_PING", "HELLO"):
                values["host_time_us"] = now  # equal to the header time (C9.1)
            # C8.1: a 0x00 first, so a partial frame left in the device's buffer costs only itself
            link.write(b"\x00" + encode(message(kind, seq=seq, device_time_us=now, **values)))
            return seq

    def _writer_main(self) -> None:
        while not self._stop.is_set():
            try:
                kind, fields = self._sendq.get(timeout=0.1)
            except queue.Empty:
                continue
            link = self._link
            if link is None:
                self._counts["send_dropped"] += 1
                continue
            try:
                self._send(link.link, kind, fields)
            except LinkBrokenError as err:
                # The reader sees the break on its next read and reconnects.
                self._counts["send_dropped"] += 1
                log.debug("%s: write: %s", self.name, err)

    # -- handshake (the caller's thread, or the reader's on reconnect) ------------------------------

    def _open(self, *, start: bool) -> _Link:
        link = _Link(self._open_link())
        try:
            self._handshake(link)
            if start:
                self._command_direct(link, "START", {})
        except BaseException:
            self._retire(link)
            link.link.close()
            raise
        return link

    def _retire(self, link: _Link) -> None:
        for key, value in link.decoder.counters.items():
            self._decoder_totals[key] = self._decoder_totals.get(key, 0) + value
        link.decoder.reset()

    def _handshake(self, link: _Link) -> None:
        caps = None
        tries = 1 + RESENDS
        hellos: list[int] = []  # every attempt's seq: the answer to any of them will do (C8.2)
        for _ in range(tries):
            hellos.append(
                self._send(
                    link.link,
                    "HELLO",
                    {"protocol_major": PROTOCOL_VERSION[0], "protocol_minor": PROTOCOL_VERSION[1]},
                )
            )
            caps = self._await(link, self._answer_timeout_s, lambda m: self._hello_answer(m, hellos))
            if caps is not None:
                break
        if caps is None:
            raise DeviceTimeoutError(self._silence_message(link, "HELLO", tries))
        configure_fields = self._on_capabilities(caps)
        self.capabilities = caps
        self._command_direct(link, "CONFIGURE", configure_fields)
        self._sync_burst(link)

    def _hello_answer(self, msg: Message, hellos: list[int]) -> bool:
        """Whether ``msg`` answers one of the HELLOs sent (seqs ``hellos``).  A 1.1 board's CAPABILITIES
        names its HELLO (hello_seq, C6.10): one naming another is a previous session's; a 1.0 board's
        names none and is taken as it comes (C8.2)."""
        if msg.type == MessageType.CAPABILITIES:
            return msg.fields.get("hello_seq", hellos[-1]) in hellos
        if msg.type == MessageType.NAK and msg["offending_type"] == MessageType.HELLO:
            code = msg["code"]
            if code == NakCode.UNSUPPORTED_VERSION:
                raise ConfigurationError(
                    f"{self.name}: the board at {self.address_text} does not speak protocol"
                    f" {PROTOCOL_VERSION[0]}.x (NAK UNSUPPORTED_VERSION to HELLO)"
                )
        return False

    def _silence_message(self, link: _Link, what: str, tries: int) -> str:
        c = link.decoder.counters
        waited = tries * self._answer_timeout_s
        text = f"{self.name}: no answer to {what} from {self.address_text} ({tries} tries in {waited:.1f} s)"
        if c["bytes"] == 0:
            return text + "; nothing was received (is the board powered and running its firmware?)"
        faults = ", ".join(f"{k}={v}" for k, v in c.items() if v and k not in ("bytes", "frames"))
        text += f"; received {c['bytes']} bytes, {c['frames']} valid frames"
        if faults:
            text += f", {faults}"
        if c["frames"] == 0:
            text += " (not the CPV protocol: wrong baud rate, or another kind of device?)"
        return text

    def _await(self, link: _Link, timeout: float, accept: Callable[[Message], bool]) -> Message | None:
        """Read the link directly until ``accept`` takes a message or ``timeout`` passes."""
        deadline = _time.monotonic() + timeout
        while True:
            remaining = deadline - _time.monotonic()
            if remaining <= 0:
                return None
            data = link.link.read(READ_CHUNK, min(remaining, READ_TIMEOUT_S))
            if not data:
                continue
            now = _host_us()
            for event in link.decoder.feed_events(data):
                if isinstance(event, ProtocolError):
                    continue
                if accept(event):
                    return event
                self._dispatch(link, event, now)

    def _command_direct(self, link: _Link, kind: str, fields: Mapping[str, Any]) -> None:
        """Send a command and read its answer on this thread (handshake, reconnect); C8.2 resends."""
        for _ in range(1 + RESENDS):
            seq = self._send(link.link, kind, fields)
            answer = self._await(link, self._answer_timeout_s, lambda m, s=seq: _answers(m, s))
            if answer is not None:
                self._check_answer(kind, answer)
                return
        raise DeviceTimeoutError(self._silence_message(link, kind, 1 + RESENDS))

    def _command_threaded(self, link: _Link, kind: str) -> None:
        """Send a command and wait for the reader thread to see its answer; C8.2 resends."""
        for _ in range(1 + RESENDS):
            seq = self._send(link.link, kind, {})
            deadline = _time.monotonic() + self._answer_timeout_s
            with self._answer_cond:
                while seq not in self._answers:
                    remaining = deadline - _time.monotonic()
                    if remaining <= 0 or self._link is not link:
                        break
                    self._answer_cond.wait(remaining)
                answer = self._answers.pop(seq, None)
            if self._link is not link:
                raise LinkBrokenError(f"{self.name}: link broke during {kind}")
            if answer is not None:
                self._check_answer(kind, answer)
                return
        raise DeviceTimeoutError(f"{self.name}: no answer to {kind} from {self.address_text}")

    def _check_answer(self, kind: str, answer: Message) -> None:
        if answer.type == MessageType.NAK:
            code = NakCode(answer["code"]) if answer["code"] in NakCode._value2member_map_ else answer["code"]
            name = getattr(code, "name", str(code))
            raise ConfigurationError(f"{self.name}: the board refused {kind} (NAK {name})")

    def _sync_burst(self, link: _Link) -> None:
        for _ in range(SYNC_BURST):
            sent = self._send(link.link, "TIME_PING", {})
            self._await(link, PONG_TIMEOUT_S, lambda m, s=sent: self._pong(link, m, _host_us()))
        if not link.clock.samples:
            raise DeviceTimeoutError(self._silence_message(link, "TIME_PING", SYNC_BURST))

    # -- receiving (reader thread) ------------------------------------------------------------------

    def _pong(self, link: _Link, msg: Message, t3: int) -> bool:
        if msg.type != MessageType.TIME_PONG:
            return False
        fit = link.clock.add(msg, t3)
        if fit is not None:
            self._counts["sync_samples"] += 1
            self.fit = fit
        return True

    def _dispatch(self, link: _Link, msg: Message, now_us: int) -> None:
        """Act on one decoded message (any thread that reads the link)."""
        if self._last_rx_seq is not None and msg.seq != ((self._last_rx_seq + 1) & 0xFFFF):
            self._counts["seq_gaps"] += 1
        self._last_rx_seq = msg.seq
        kind = msg.type
        if kind == MessageType.FEATURE_FRAME:
            fit = self.fit
            if fit is not None:
                self._on_frame(msg, fit.to_host(msg["exposure_time_us"]) * 1e-6, link.frame_ids)
        elif kind == MessageType.TIME_PONG:
            self._pong(link, msg, now_us)
        elif kind == MessageType.STATUS:
            self.status = msg
            self._counts["status"] += 1
        elif kind in (MessageType.ACK, MessageType.NAK):
            if kind == MessageType.NAK:
                self._counts["naks"] += 1
                self.last_nak = msg
                seq = msg["offending_seq"]
            else:
                seq = msg["acked_seq"]
            with self._answer_cond:
                self._answers[seq] = msg
                if len(self._answers) > 64:  # answers nobody waits for (e.g. a late ACK)
                    self._answers.pop(next(iter(self._answers)))
                self._answer_cond.notify_all()
        # CAPABILITIES outside a handshake, RAW_CHUNK, host-to-device types: ignored (C8.3).

    def _reader_main(self) -> None:
        self._last_rx = _time.monotonic()
        next_ping = self._last_rx + 0.1
        while not self._stop.is_set():
            link = self._link
            if link is None:
                self._reconnect()
                self._last_rx = _time.monotonic()
                continue
            try:
                data = link.link.read(READ_CHUNK, READ_TIMEOUT_S)
            except LinkBrokenError as err:
                self._broken(link, str(err))
                continue
            now = _time.monotonic()
            if data:
                self._last_rx = now
                now_us = _host_us()
                for event in link.decoder.feed_events(data):
                    if isinstance(event, Message):
                        self._dispatch(link, event, now_us)
            elif self._want_active and now - self._last_rx > SILENCE_S:
                self._broken(link, f"nothing received for {SILENCE_S} s while streaming")
                continue
            if now >= next_ping:
                fast = now - link.started_at < FAST_SYNC_S
                next_ping = now + (0.1 if fast else 1.0)
                self.enqueue("TIME_PING", {})

    def _broken(self, link: _Link, why: str) -> None:
        log.warning("%s: link lost (%s); reconnecting", self.name, why)
        self._counts["link_errors"] += 1
        self.outage = (_time.monotonic(), why)
        self._link = None
        with self._answer_cond:
            self._answer_cond.notify_all()
        self._retire(link)
        link.link.close()
        self._last_rx_seq = None

    def _reconnect(self) -> None:
        wait = BACKOFF_S[0]
        while not self._stop.is_set():
            self._counts["reconnect_attempts"] += 1
            try:
                link = self._open(start=self._want_active)
            except (GazeloopError, OSError) as err:
                log.debug("%s: reconnect failed: %s", self.name, err)
                if self._stop.wait(wait):
                    return
                wait = min(wait * 2, BACKOFF_S[1])
                continue
            if self._stop.is_set():
                link.link.close()
                return
            self._link = link
            self.outage = None
            self._counts["reconnects"] += 1
            log.warning("%s: reconnected", self.name)
            return


def _answers(msg: Message, seq: int) -> bool:
    if msg.type == MessageType.ACK:
        return bool(msg["acked_seq"] == seq)
    if msg.type == MessageType.NAK:
        return bool(msg["offending_seq"] == seq)
    return False
