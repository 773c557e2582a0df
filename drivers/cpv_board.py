"""The host driver of a CPV vision board speaking the CPV wire protocol (``firmware_protocol``).

``CpvBoard`` is a ``VisionBoard`` over a ``ByteLink`` (``drivers.cpv_link``):
``serial://...`` and ``usb://...`` addresses, registered in
``drivers.registry.BOARD_BACKENDS`` by ``open_cpv_board``.

Lifecycle (SPEC.md §8, C8.1-C8.3):

* ``configure()`` opens the link, sends 0x00 + HELLO and expects
  CAPABILITIES (resent after 100 ms, at most 3 times, C8.2); checks the
  major version, the sensor size against the rig's intrinsics, the window
  count, frame rate and self-window mode against the capabilities (C5.4);
  sends CONFIGURE and expects its ACK; takes a burst of TIME_PINGs and fits
  the device clock (C9.1/C9.2); then starts the reader and writer threads.
  Raises ``DeviceNotFoundError`` (and subclasses), ``DeviceTimeoutError``
  ("no answer to HELLO", with the decoder's counters when only garbage came)
  or ``ConfigurationError`` (incompatible board, refused CONFIGURE).
* ``activate()`` sends START and waits for its ACK.
* ``read(time, period)`` never blocks: it takes the newest complete
  FEATURE_FRAME under a lock (or ``None``); frames it superseded are counted.
* ``write(time, period, request)`` never blocks: REACQUIRE goes into a bounded
  queue that the writer thread sends; a full queue drops it and counts it.
* ``deactivate()`` sends STOP (never raises, even on a broken link);
  ``close()`` stops the threads and releases the link (idempotent).

Time base.  The driver's host clock is ``time.monotonic``.  Device timestamps
map to it through the clock fit (``ClockFit.to_host``).  The run's clock is
learnt from the ``read(time, ...)`` calls (``drivers.run_time``: the smallest
``monotonic() - time``, the only clock read on the loop's path), and every
frame's ``exposure_time = host_exposure - run_offset``.  The fit is
offset-only until the samples its round-trip filter keeps span
``cpv_board_clock.DRIFT_MIN_SPAN_S`` (a drift estimated from a 3 ms burst is its jitter:
0.2-1.3 % was seen, frames placed 10-70 ms off); after that it fits offset
and drift over the last 64 samples.  It is refreshed by pings at 10 Hz for the first seconds
of a session and at 1 Hz after that.

Reconnect.  When the link breaks (a read or write raises ``LinkBrokenError``,
or no byte arrives for ``SILENCE_S`` while streaming, though a device sends
STATUS every 100 ms, C7.6) the reader closes it and retries opening it with
a backoff (50 ms doubling to 1 s), redoing HELLO, the capability check,
CONFIGURE, the clock sync and (if active) START.  Meanwhile ``read`` returns
``None``.  Frame ids restart at 0 after START (C6.5); the driver keeps its
reported ``frame_id`` continuous by estimating the frames lost during the
outage from the exposure times, and counts them in ``dropped`` like any other
frame-id gap.

A board lost for good.  The reader retries for as long as the board is open: a driver never gives
up on a board, and ``read`` never raises for a lost link.  While it is down, ``outage()`` says
since when and why (``link to serial:///dev/pts/5 lost at 2.31 s (nothing received for 0.5 s while
streaming)``, the time on the run's clock); a reconnect clears it.  What that means for a run is
the runtime's: the heads hold position without fresh frames (``tracking.vision_timeout_s``), the
run goes on to its end (a board plugged back in is tracked again), and a board still down at the
end fails the run with that line (``runtime.verdict``, docs/safety.md).
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time as _time
from collections.abc import Callable, Mapping
from typing import Any

from drivers.cpv_board_clock import ClockTracker
from drivers.cpv_board_frames import FrameIdTracker, SessionFrameIds
from drivers.cpv_board_options import BoardOptions
from drivers.cpv_link import ByteLink, open_link, parse_usb_target, split_serial_address
from drivers.errors import ConfigurationError, DeviceTimeoutError, GazeloopError, LinkBrokenError
from drivers.interfaces import VisionBoard
from drivers.registry import DeviceAddress, DeviceContext
from drivers.run_time import RunTimeAxis
from drivers.types import BoardRequest, FeatureFrame, Moments, WindowFeatures, WindowFlags
from firmware_protocol import (
    COUNTERS,
    NO_POINT,
    PROTOCOL_VERSION,
    ClockFit,
    Features,
    Message,
    MessageType,
    NakCode,
    ProtocolError,
    SelfWindowMode,
    StreamDecoder,
    encode,
    message,
)

log = logging.getLogger(__name__)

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
"""Messages waiting for the writer thread; beyond that ``write`` drops (counted ``send_dropped``)."""


def _host_us() -> int:
    return _time.monotonic_ns() // 1000


def check_cpv_board(address: DeviceAddress, context: DeviceContext) -> None:
    """The registry's check of ``serial://`` and ``usb://`` boards: the link's part of the address
    and the driver's options, opening nothing."""
    if address.scheme == "usb":
        parse_usb_target(address)
    else:
        split_serial_address(address)
    BoardOptions.from_address(address, context)


def window_features(msg: Message) -> tuple[WindowFeatures, ...]:
    """FEATURE_FRAME windows as ``drivers.types`` values (a frontier with a NO_POINT is None)."""
    return tuple(
        WindowFeatures(
            Moments(w["m00"], w["m10"], w["m01"], w["m20"], w["m11"], w["m02"]),
            WindowFlags(w["flags"] & 0x0F),  # bits 4-7 are reserved (C4.5): ignored
            _frontier(w),
        )
        for w in msg["windows"]
    )


def _frontier(window: Mapping[str, Any]) -> tuple[int, int, int, int] | None:
    points = (window["f_max_u"], window["f_max_v"], window["f_min_u"], window["f_min_v"])
    return None if NO_POINT in points else points


class _Session:
    """One open link with its decoder: what a reconnect replaces."""

    def __init__(self, link: ByteLink) -> None:
        self.link = link
        self.decoder = StreamDecoder()
        self.clock = ClockTracker()
        self.started_at = _time.monotonic()
        self.frame_ids = SessionFrameIds()


class CpvBoard(VisionBoard):
    """A CPV board over a serial or USB byte link; see the module docstring for the contract."""

    def __init__(
        self,
        name: str,
        address: DeviceAddress,
        *,
        sensor_size: tuple[int, int] | None,
        period: float,
        options: BoardOptions | None = None,
        usb_backend: object | None = None,
        link_opener: Callable[[], ByteLink] | None = None,
    ) -> None:
        """``sensor_size`` is the rig's (width, height), checked against CAPABILITIES (None: not checked)."""
        super().__init__(name)
        self.address = address
        self._sensor_size = sensor_size
        self._period = period
        self.options = options if options is not None else BoardOptions.from_address(address)
        self._open_link = link_opener or (lambda: open_link(address, usb_backend=usb_backend))
        self.capabilities: Message | None = None
        """The CAPABILITIES of the current (last) session."""
        self.status: Message | None = None
        """The last STATUS heartbeat."""
        self.last_nak: Message | None = None
        self._configure_fields: dict[str, Any] | None = None
        self._mode = SelfWindowMode.NONE
        self._frame_rate = 0
        self._session: _Session | None = None
        self._fit: ClockFit | None = None
        self._seq = 0
        self._write_lock = threading.Lock()
        self._frame_lock = threading.Lock()
        self._latest: tuple[int, float, tuple[WindowFeatures, ...]] | None = None
        self._run_time = RunTimeAxis()
        self._answers: dict[int, Message] = {}
        self._answer_cond = threading.Condition()
        self._sendq: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue(maxsize=SEND_QUEUE)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._want_active = False  # for the reader thread: a reconnect starts streaming again
        self._decoder_totals = dict.fromkeys(COUNTERS, 0)
        self._counts = dict.fromkeys(
            (
                "feature_frames",
                "dropped",
                "superseded",
                "naks",
                "reconnects",
                "reconnect_attempts",
                "link_errors",
                "seq_gaps",
                "stale_frames",
                "send_dropped",
                "sync_samples",
                "status",
            ),
            0,
        )
        self._frame_ids = FrameIdTracker(self._counts)
        self._last_rx_seq: int | None = None
        self._last_rx = _time.monotonic()
        self._outage: tuple[float, str] | None = None  # (monotonic time, why) of the break not yet repaired

    # -- lifecycle ----------------------------------------------------------------------------------

    def _configure(self) -> None:
        """Open, handshake, check capabilities, CONFIGURE, sync clocks, start the I/O threads."""
        session = self._open_session(start=False)
        self._session = session
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._reader_main, name=f"{self.name} reader", daemon=True),
            threading.Thread(target=self._writer_main, name=f"{self.name} writer", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def _activate(self) -> None:
        """Send START and wait for its ACK (if the link is down, the reconnect will start streaming)."""
        self._want_active = True
        self._last_rx = _time.monotonic()  # the silence watchdog counts from now
        session = self._session
        if session is None:
            return  # reconnecting: the new session sends START
        # On a break the reader reconnects and its new session sends START.
        with contextlib.suppress(LinkBrokenError):
            self._command_threaded(session, "START")

    def _deactivate(self) -> None:
        """Send STOP and wait briefly for its ACK; never raises (a broken link is simply left alone)."""
        self._want_active = False
        session = self._session
        if session is not None:
            try:
                self._command_threaded(session, "STOP")
            except GazeloopError as err:
                log.debug("%s: STOP: %s", self.name, err)
        with self._frame_lock:
            self._latest = None

    def _close(self) -> None:
        """Stop the threads and release the link (deactivated first by ``close``)."""
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        session, self._session = self._session, None
        if session is not None:
            self._retire(session)  # counters() after close still includes this session's decoder
            session.link.close()

    # -- the cycle ----------------------------------------------------------------------------------

    def _read(self, time: float, period: float) -> FeatureFrame | None:
        """The newest complete frame since the last call, or None.  Never blocks."""
        run_offset = self._run_time.offset(time)
        with self._frame_lock:
            item, self._latest = self._latest, None
        if item is None:
            return None
        frame_id, host_s, windows = item
        return FeatureFrame(frame_id, host_s - run_offset, windows)

    def _write(self, time: float, period: float, request: BoardRequest) -> None:
        """Queue a REACQUIRE (all windows) when asked and the board self-windows, and a 3D mask
        as MASK_UPDATE of window 0 (3D mode; applies as soon as the board has it, C7.7).  Never blocks."""
        if request.reacquire and self._mode != SelfWindowMode.NONE:
            self._enqueue("REACQUIRE", {"window": 0xFF})
        mask = request.mask
        if mask is not None and self._mode == SelfWindowMode.MODE_3D:
            from firmware_protocol.mask_update import mask_update_fields

            self._enqueue("MASK_UPDATE", mask_update_fields(0, 0, *mask))

    def counters(self) -> dict[str, int]:
        """The decoder's counters (summed over sessions) and the driver's.

        Decoder: ``bytes``, ``frames`` (all decoded frames), ``crc_errors``,
        ``cobs_errors``, ``oversized``, ``truncated``, ``unknown_type``,
        ``bad_length``, ``bad_version``, ``bad_value``, ``resyncs``,
        ``discarded_bytes``.  Driver: ``feature_frames``, ``dropped`` (frames
        lost, from frame-id gaps and outages), ``superseded`` (never read),
        ``naks``, ``reconnects``, ``reconnect_attempts``, ``link_errors``,
        ``seq_gaps`` (device frames lost on the link, C8.3),
        ``stale_frames``, ``send_dropped``, ``sync_samples``, ``status``.
        """
        out = dict(self._decoder_totals)
        session = self._session
        if session is not None:
            for key, value in dict(session.decoder.counters).items():
                out[key] = out.get(key, 0) + value
        out.update(self._counts)
        return out

    def outage(self) -> str | None:
        """``link to ADDRESS lost at T s (WHY)`` while the reader is reconnecting, else None.

        ``T`` is on the run's clock (left out before the loop's first ``read``).  After ``close()``,
        the state at close.
        """
        outage = self._outage
        if outage is None:
            return None
        host_s, why = outage
        epoch = self._run_time.epoch
        when = f" at {host_s - epoch:.2f} s" if math.isfinite(epoch) else ""
        where = self.address.text
        return f"link to {where} lost{when} ({why.removeprefix(where + ': ')})"

    @property
    def clock_fit(self) -> ClockFit | None:
        """The current device-to-host clock fit (microseconds)."""
        return self._fit

    @property
    def connected(self) -> bool:
        """True while a session is up (False while reconnecting)."""
        return self._session is not None

    # -- sending ------------------------------------------------------------------------------------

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

    def _enqueue(self, kind: str, fields: dict[str, Any]) -> None:
        try:
            self._sendq.put_nowait((kind, fields))
        except queue.Full:
            self._counts["send_dropped"] += 1

    def _writer_main(self) -> None:
        while not self._stop.is_set():
            try:
                kind, fields = self._sendq.get(timeout=0.1)
            except queue.Empty:
                continue
            session = self._session
            if session is None:
                self._counts["send_dropped"] += 1
                continue
            try:
                self._send(session.link, kind, fields)
            except LinkBrokenError as err:
                # The reader sees the break on its next read and reconnects.
                self._counts["send_dropped"] += 1
                log.debug("%s: write: %s", self.name, err)

    # -- handshake (the caller's thread, or the reader's on reconnect) ------------------------------

    def _open_session(self, *, start: bool) -> _Session:
        link = self._open_link()
        session = _Session(link)
        try:
            self._handshake(session)
            if start:
                self._command_direct(session, "START", {})
        except BaseException:
            self._retire(session)
            link.close()
            raise
        return session

    def _retire(self, session: _Session) -> None:
        for key, value in session.decoder.counters.items():
            self._decoder_totals[key] = self._decoder_totals.get(key, 0) + value
        session.decoder.reset()

    def _handshake(self, session: _Session) -> None:
        link = session.link
        caps = None
        tries = 1 + RESENDS
        hellos: list[int] = []  # every attempt's seq: the answer to any of them will do (C8.2)
        for _ in range(tries):
            hellos.append(
                self._send(
                    link,
                    "HELLO",
                    {"protocol_major": PROTOCOL_VERSION[0], "protocol_minor": PROTOCOL_VERSION[1]},
                )
            )
            caps = self._await(
                session, self.options.answer_timeout_s, lambda m: self._hello_answer(m, hellos)
            )
            if caps is not None:
                break
        if caps is None:
            raise DeviceTimeoutError(self._silence_message(session, "HELLO", tries))
        self._check_capabilities(caps)
        self.capabilities = caps
        self._command_direct(session, "CONFIGURE", self._configure_fields or {})
        self._sync_burst(session)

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
                    f"{self.name}: the board at {self.address.text} does not speak protocol"
                    f" {PROTOCOL_VERSION[0]}.x (NAK UNSUPPORTED_VERSION to HELLO)"
                )
        return False

    def _silence_message(self, session: _Session, what: str, tries: int) -> str:
        c = session.decoder.counters
        waited = tries * self.options.answer_timeout_s
        text = f"{self.name}: no answer to {what} from {self.address.text} ({tries} tries in {waited:.1f} s)"
        if c["bytes"] == 0:
            return text + "; nothing was received (is the board powered and running its firmware?)"
        faults = ", ".join(f"{k}={v}" for k, v in c.items() if v and k not in ("bytes", "frames"))
        text += f"; received {c['bytes']} bytes, {c['frames']} valid frames"
        if faults:
            text += f", {faults}"
        if c["frames"] == 0:
            text += " (not the CPV protocol: wrong baud rate, or another kind of device?)"
        return text

    def _await(self, session: _Session, timeout: float, accept: Callable[[Message], bool]) -> Message | None:
        """Read the link directly until ``accept`` takes a message or ``timeout`` passes."""
        deadline = _time.monotonic() + timeout
        while True:
            remaining = deadline - _time.monotonic()
            if remaining <= 0:
                return None
            data = session.link.read(READ_CHUNK, min(remaining, READ_TIMEOUT_S))
            if not data:
                continue
            now = _host_us()
            for event in session.decoder.feed_events(data):
                if isinstance(event, ProtocolError):
                    continue
                if accept(event):
                    return event
                self._dispatch(session, event, now)

    def _check_capabilities(self, caps: Message) -> None:
        """C5.4: ask only what CAPABILITIES allow; compare the sensor with the rig's intrinsics."""
        where = f"{self.name} ({self.address.text})"
        if caps["protocol_major"] != PROTOCOL_VERSION[0]:
            raise ConfigurationError(
                f"{where}: the board speaks protocol {caps['protocol_major']}.{caps['protocol_minor']},"
                f" this host {PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]}"
            )
        width, height = caps["sensor_width"], caps["sensor_height"]
        if self._sensor_size is not None and (width, height) != tuple(self._sensor_size):
            raise ConfigurationError(
                f"{where}: the board's sensor is {width}x{height} px but the rig's intrinsics say"
                f" {self._sensor_size[0]}x{self._sensor_size[1]}"
            )
        opts = self.options
        windows = opts.windows or ((0, 0, width, height),)
        if len(windows) > caps["max_windows"]:
            raise ConfigurationError(
                f"{where}: {len(windows)} windows asked, the board tracks {caps['max_windows']}"
            )
        for x0, y0, x1, y1 in windows:
            if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
                raise ConfigurationError(
                    f"{where}: window {x0},{y0},{x1},{y1} is not inside {width}x{height}"
                )
        max_rate = caps["max_frame_rate_hz"]
        if opts.frame_rate_hz is not None:
            rate = opts.frame_rate_hz
            if rate > max_rate:
                raise ConfigurationError(
                    f"{where}: rate={rate} Hz asked, the board's maximum is {max_rate} Hz"
                )
        else:
            rate = max(1, min(max_rate, round(1.0 / self._period))) if self._period > 0 else max_rate
        features = Features(caps["features"])
        mode = opts.mode
        if mode is None:
            mode = SelfWindowMode.MODE_2D if features & Features.SELF_WINDOW_2D else SelfWindowMode.NONE
        needed = {
            SelfWindowMode.MODE_2D: Features.SELF_WINDOW_2D,
            SelfWindowMode.MODE_3D: Features.SELF_WINDOW_3D,
        }
        if mode in needed and not features & needed[mode]:
            raise ConfigurationError(
                f"{where}: self-window mode {mode.name} asked, the board does not have it"
            )
        self._mode = mode
        self._frame_rate = rate
        self._configure_fields = {
            "threshold": opts.threshold,
            "frame_rate_hz": rate,
            "self_window_mode": int(mode),
            "dilation_px": opts.dilation_px,
            "windows": [{"x0": w[0], "y0": w[1], "x1": w[2], "y1": w[3]} for w in windows],
        }

    def _command_direct(self, session: _Session, kind: str, fields: Mapping[str, Any]) -> None:
        """Send a command and read its answer on this thread (handshake, reconnect); C8.2 resends."""
        for _ in range(1 + RESENDS):
            seq = self._send(session.link, kind, fields)
            answer = self._await(session, self.options.answer_timeout_s, lambda m, s=seq: _answers(m, s))
            if answer is not None:
                self._check_answer(kind, answer)
                return
        raise DeviceTimeoutError(self._silence_message(session, kind, 1 + RESENDS))

    def _command_threaded(self, session: _Session, kind: str) -> None:
        """Send a command and wait for the reader thread to see its answer; C8.2 resends."""
        for _ in range(1 + RESENDS):
            seq = self._send(session.link, kind, {})
            deadline = _time.monotonic() + self.options.answer_timeout_s
            with self._answer_cond:
                while seq not in self._answers:
                    remaining = deadline - _time.monotonic()
                    if remaining <= 0 or self._session is not session:
                        break
                    self._answer_cond.wait(remaining)
                answer = self._answers.pop(seq, None)
            if self._session is not session:
                raise LinkBrokenError(f"{self.name}: link broke during {kind}")
            if answer is not None:
                self._check_answer(kind, answer)
                return
        raise DeviceTimeoutError(f"{self.name}: no answer to {kind} from {self.address.text}")

    def _check_answer(self, kind: str, answer: Message) -> None:
        if answer.type == MessageType.NAK:
            code = NakCode(answer["code"]) if answer["code"] in NakCode._value2member_map_ else answer["code"]
            name = getattr(code, "name", str(code))
            raise ConfigurationError(f"{self.name}: the board refused {kind} (NAK {name})")

    def _sync_burst(self, session: _Session) -> None:
        for _ in range(SYNC_BURST):
            sent = self._send(session.link, "TIME_PING", {})
            self._await(session, PONG_TIMEOUT_S, lambda m, s=sent: self._pong(session, m, _host_us()))
        if not session.clock.samples:
            raise DeviceTimeoutError(self._silence_message(session, "TIME_PING", SYNC_BURST))

    # -- receiving (reader thread) ------------------------------------------------------------------

    def _pong(self, session: _Session, msg: Message, t3: int) -> bool:
        if msg.type != MessageType.TIME_PONG:
            return False
        fit = session.clock.add(msg, t3)
        if fit is not None:
            self._counts["sync_samples"] += 1
            self._fit = fit
        return True

    def _dispatch(self, session: _Session, msg: Message, now_us: int) -> None:
        """Act on one decoded message (any thread that reads the link)."""
        if self._last_rx_seq is not None and msg.seq != ((self._last_rx_seq + 1) & 0xFFFF):
            self._counts["seq_gaps"] += 1
        self._last_rx_seq = msg.seq
        kind = msg.type
        if kind == MessageType.FEATURE_FRAME:
            self._on_frame(session, msg)
        elif kind == MessageType.TIME_PONG:
            self._pong(session, msg, now_us)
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

    def _on_frame(self, session: _Session, msg: Message) -> None:
        fit = self._fit
        if fit is None:
            return
        host_s = fit.to_host(msg["exposure_time_us"]) * 1e-6
        reported = self._frame_ids.report(session.frame_ids, msg["frame_id"], host_s, self._frame_rate)
        if reported is None:
            return
        self._counts["feature_frames"] += 1
        item = (reported, host_s, window_features(msg))
        with self._frame_lock:
            if self._latest is not None:
                self._counts["superseded"] += 1
            self._latest = item

    def _reader_main(self) -> None:
        self._last_rx = _time.monotonic()
        next_ping = self._last_rx + 0.1
        while not self._stop.is_set():
            session = self._session
            if session is None:
                self._reconnect()
                self._last_rx = _time.monotonic()
                continue
            try:
                data = session.link.read(READ_CHUNK, READ_TIMEOUT_S)
            except LinkBrokenError as err:
                self._broken(session, str(err))
                continue
            now = _time.monotonic()
            if data:
                self._last_rx = now
                now_us = _host_us()
                for event in session.decoder.feed_events(data):
                    if isinstance(event, Message):
                        self._dispatch(session, event, now_us)
            elif self._want_active and now - self._last_rx > SILENCE_S:
                self._broken(session, f"nothing received for {SILENCE_S} s while streaming")
                continue
            if now >= next_ping:
                fast = now - session.started_at < FAST_SYNC_S
                next_ping = now + (0.1 if fast else 1.0)
                self._enqueue("TIME_PING", {})

    def _broken(self, session: _Session, why: str) -> None:
        log.warning("%s: link lost (%s); reconnecting", self.name, why)
        self._counts["link_errors"] += 1
        self._outage = (_time.monotonic(), why)
        self._session = None
        with self._answer_cond:
            self._answer_cond.notify_all()
        self._retire(session)
        session.link.close()
        self._last_rx_seq = None

    def _reconnect(self) -> None:
        wait = BACKOFF_S[0]
        while not self._stop.is_set():
            self._counts["reconnect_attempts"] += 1
            try:
                session = self._open_session(start=self._want_active)
            except (GazeloopError, OSError) as err:
                log.debug("%s: reconnect failed: %s", self.name, err)
                if self._stop.wait(wait):
                    return
                wait = min(wait * 2, BACKOFF_S[1])
                continue
            if self._stop.is_set():
                session.link.close()
                return
            self._session = session
            self._outage = None
            self._counts["reconnects"] += 1
            log.warning("%s: reconnected", self.name)
            return


def _answers(msg: Message, seq: int) -> bool:
    if msg.type == MessageType.ACK:
        return bool(msg["acked_seq"] == seq)
    if msg.type == MessageType.NAK:
        return bool(msg["offending_seq"] == seq)
    return False


def _sensor_size(context: DeviceContext) -> tuple[int, int] | None:
    intrinsics = getattr(context, "intrinsics", None)
    if intrinsics is None:
        return None
    return (int(intrinsics.width), int(intrinsics.height))


def open_cpv_board(address: DeviceAddress, context: DeviceContext) -> CpvBoard:
    """Registry factory for ``serial://`` and ``usb://`` boards (constructs; ``configure()`` opens).

    ``context.shared["usb_backend"]``, if set, is the pyusb backend a ``usb://``
    address uses (tests put a ``SimUsbBackend`` there); otherwise libusb-package's.
    """
    return CpvBoard(
        f"cpv board {context.name}",
        address,
        sensor_size=_sensor_size(context),
        period=context.period,
        options=BoardOptions.from_address(address, context),
        usb_backend=context.shared.get("usb_backend"),
    )
