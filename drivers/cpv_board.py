"""The host driver of a CPV vision board speaking the CPV wire protocol (``firmware_protocol``).

``CpvBoard`` is a ``VisionBoard`` over a ``ByteLink`` (``drivers.cpv_link``):
``serial://...`` and ``usb://...`` addresses, registered in
``drivers.registry.BOARD_BACKENDS`` by ``open_cpv_board``.  The link itself (its handshake, reader
and writer threads, send queue and reconnect) is a ``drivers.cpv_session.CpvSession``; the board
checks the capabilities, numbers the frames, keeps the newest one, the counters and the outage.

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
or no byte arrives for ``cpv_session.SILENCE_S`` while streaming, though a device sends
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

import math
import threading
from collections.abc import Callable, Mapping
from typing import Any

from drivers.cpv_board_frames import FrameIdTracker, SessionFrameIds
from drivers.cpv_board_options import BoardOptions
from drivers.cpv_link import ByteLink, open_link, parse_usb_target, split_serial_address
from drivers.cpv_session import CpvSession
from drivers.errors import ConfigurationError
from drivers.interfaces import VisionBoard
from drivers.registry import DeviceAddress, DeviceContext
from drivers.run_time import RunTimeAxis
from drivers.types import BoardRequest, FeatureFrame, Moments, WindowFeatures, WindowFlags
from firmware_protocol import NO_POINT, PROTOCOL_VERSION, ClockFit, Features, Message, SelfWindowMode
from firmware_protocol.mask_update import mask_update_fields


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
        self._mode = SelfWindowMode.NONE
        self._frame_rate = 0
        self._frame_lock = threading.Lock()
        self._latest: tuple[int, float, tuple[WindowFeatures, ...]] | None = None
        self._run_time = RunTimeAxis()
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
        self._session = CpvSession(
            name,
            address.text,
            open_link=link_opener or (lambda: open_link(address, usb_backend=usb_backend)),
            answer_timeout_s=self.options.answer_timeout_s,
            counts=self._counts,
            on_capabilities=self._check_capabilities,
            on_frame=self._on_frame,
        )

    # -- lifecycle ----------------------------------------------------------------------------------

    def _configure(self) -> None:
        """Open, handshake, check capabilities, CONFIGURE, sync clocks, start the I/O threads."""
        self._session.connect()

    def _activate(self) -> None:
        """Send START and wait for its ACK (if the link is down, the reconnect will start streaming)."""
        self._session.start()

    def _deactivate(self) -> None:
        """Send STOP and wait briefly for its ACK; never raises (a broken link is simply left alone)."""
        self._session.stop()
        with self._frame_lock:
            self._latest = None

    def _close(self) -> None:
        """Stop the threads and release the link (deactivated first by ``close``)."""
        self._session.close()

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
            self._session.enqueue("REACQUIRE", {"window": 0xFF})
        mask = request.mask
        if mask is not None and self._mode == SelfWindowMode.MODE_3D:
            self._session.enqueue("MASK_UPDATE", mask_update_fields(0, 0, *mask))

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
        out = self._session.decoder_counters()
        out.update(self._counts)
        return out

    def outage(self) -> str | None:
        """``link to ADDRESS lost at T s (WHY)`` while the reader is reconnecting, else None.

        ``T`` is on the run's clock (left out before the loop's first ``read``).  After ``close()``,
        the state at close.
        """
        outage = self._session.outage
        if outage is None:
            return None
        host_s, why = outage
        epoch = self._run_time.epoch
        when = f" at {host_s - epoch:.2f} s" if math.isfinite(epoch) else ""
        where = self.address.text
        return f"link to {where} lost{when} ({why.removeprefix(where + ': ')})"

    @property
    def capabilities(self) -> Message | None:
        """The CAPABILITIES of the current (last) session."""
        return self._session.capabilities

    @property
    def status(self) -> Message | None:
        """The last STATUS heartbeat."""
        return self._session.status

    @property
    def last_nak(self) -> Message | None:
        """The last NAK the board sent."""
        return self._session.last_nak

    @property
    def clock_fit(self) -> ClockFit | None:
        """The current device-to-host clock fit (microseconds)."""
        return self._session.fit

    @property
    def connected(self) -> bool:
        """True while a session is up (False while reconnecting)."""
        return self._session.connected

    # -- what the session calls back (the thread reading the link) ----------------------------------

    def _check_capabilities(self, caps: Message) -> dict[str, Any]:
        """C5.4: ask only what CAPABILITIES allow; compare the sensor with the rig's intrinsics.
        Returns the CONFIGURE fields."""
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
        return {
            "threshold": opts.threshold,
            "frame_rate_hz": rate,
            "self_window_mode": int(mode),
            "dilation_px": opts.dilation_px,
            "windows": [{"x0": w[0], "y0": w[1], "x1": w[2], "y1": w[3]} for w in windows],
        }

    def _on_frame(self, msg: Message, host_s: float, frame_ids: SessionFrameIds) -> None:
        """Take a FEATURE_FRAME exposed at ``host_s`` (host clock, s) as the newest frame."""
        reported = self._frame_ids.report(frame_ids, msg["frame_id"], host_s, self._frame_rate)
        if reported is None:
            return
        self._counts["feature_frames"] += 1
        item = (reported, host_s, window_features(msg))
        with self._frame_lock:
            if self._latest is not None:
                self._counts["superseded"] += 1
            self._latest = item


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
