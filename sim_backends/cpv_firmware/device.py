"""The simulated CPV board's protocol state machine: the device that answers the host's commands.

``SimCpvFirmware`` is a ``sim_backends.links.ByteDevice``: served by ``PtyServer``, ``TcpServer`` or
``SimUsbDevice`` (a simulated board on real transports), or driven in process.  It is the
device side of SPEC.md: the state machine of §6 (AWAIT_HELLO -> IDLE -> CONFIGURED -> STREAMING,
FAULT), the answers and NAKs of §6/§8, the timing of §7 and the mask and frontier semantics of
C4.6 / `docs/tracking-math.md` section 9.  What it sees is ``sim_backends.sensor.Sensor``'s frame
(the mock rig's scene, rendered and noised) through a fixed camera or a ``Viewpoint``, thresholded,
and processed by the chip's per-window self-windowing (``chip.window_fields``: the semantics of
``CpvEmulator``, extended to configured rectangles, several windows and the 3D wedge mask).  What it
sends goes through ``output.OutputQueues``.

Time.  The device never reads a clock.  Every call gets ``now`` (the transport's monotonic clock, s);
the device clock is ``(now + clock_offset_s) * (1 + drift_ppm * 1e-6)`` seconds, sent as whole
microseconds (floor; never negative).  Frames are exposed on that clock: after START at device time
``t0``, frame ``k`` is exposed at ``t0 + (k + 1) / rate`` plus jitter (clipped to a quarter period,
so exposures strictly increase) and its FEATURE_FRAME may leave ``min(latency_s, period / 4)`` later.
The scene runs on the device clock too: scene time = device time since the device's first call.

Output.  ``transmit(now, budget)`` never returns more than ``budget`` bytes; the queues, their order
and their bounds (C3.3, C3.4, C4.5, C7.4, C7.9) are ``output``'s.

Defined behaviour beyond SPEC.md (a firmware engineer's choices, documented):

* STATUS every 50 ms while streaming, every 500 ms otherwise (half of C7.6's limits).
* NAKs of damaged frames (BAD_CRC, OVERSIZED, short BAD_LENGTH) are limited to one per ms of device
  time (C6.12); every such frame is still counted.  The NAK of an oversized frame carries the seq
  and type decoded from its first bytes.
* More than ``output.ANSWER_QUEUE`` unsent answers: a further host frame is discarded unanswered and counted
  in ``overruns`` (a real board's receive buffer overflowing behind a stalled link).
* MASK_UPDATE applies from ``max(applies_from_frame, first frame exposed after reception)``: 0 frames
  late (C7.7 allows 2).  The newest received mask whose frame has come replaces older ones.  The
  epipole of the mask in force is the one frontier points are measured from; REACQUIRE drops the
  mask but keeps the epipole (the host needs frontier points to build the next mask); STOP,
  CONFIGURE and HELLO drop both.
* A RAW_REQUEST in CONFIGURED captures one frame at once: not a streamed frame, it carries frame_id
  0xFFFFFFFF (C6.8) and does not advance the self-windows.  While streaming, the next captured frame
  is sent (if STOP comes first, one is captured at once with the frame id that frame would have had).
  The raw image is the binary frame ``S`` (threshold after noise) of the whole sensor.
* The accumulators are 32-bit (``moment_bytes = 4``): exact for a 128 x 128 binary sensor, so
  SATURATED is never set.
* If the transport does not call for longer than ``CATCH_UP_HORIZON_S``, frames older than that are
  not simulated (the simulator cannot render them in time); they are counted dropped, keep their
  frame ids, and the self-windows re-acquire.  A real board never does this.
* ``inject_fault`` / ``clear_fault`` enter and leave FAULT (C6.13) for tests.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.cpv_chip import WindowTracker
from drivers.geometry import CameraIntrinsics, HeadMount, camera_pose, look_at_angles
from drivers.mock_geometry import MOCK_INTRINSICS, MOCK_MOUNTS
from drivers.types import EpipolarMask
from firmware_protocol import (
    MAX_ENCODED_BYTES,
    MAX_WINDOWS,
    PROTOCOL_VERSION,
    REFUSAL_COUNTER,
    DeviceState,
    Features,
    Message,
    MessageType,
    NakCode,
    PixelFormat,
    SelfWindowMode,
    check_values,
    decode_frame,
)
from firmware_protocol.clauses import RAW_CAPTURE_FRAME_ID
from firmware_protocol.errors import (
    CobsError,
    CrcError,
    OversizedError,
    ProtocolError,
    TruncatedError,
)
from firmware_protocol.mask_update import mask_update_wedge
from sim_backends.cpv_firmware.chip import WindowMasks, window_fields
from sim_backends.cpv_firmware.output import Outgoing, OutputQueues, microseconds
from sim_backends.render import ray_basis
from sim_backends.scene import Scene
from sim_backends.sensor import Sensor
from sim_backends.settings import MAX_DILATION_PX, SimSettings

Viewpoint = Callable[[float], tuple[float, NDArray[np.float64]]]
"""A frame's exposure time on the transport's clock (s) -> ``(scene time s, ray basis [R K^-1 | t])``."""

FIRMWARE_NAME = "gazeloop-sim"
FIRMWARE_VERSION = (0, 1, 0)

STATUS_PERIOD_STREAMING_S = 0.050
STATUS_PERIOD_IDLE_S = 0.500
DAMAGE_NAK_INTERVAL_S = 1e-3
PENDING_MASKS = 8
CATCH_UP_HORIZON_S = 0.100
DEFAULT_MAX_FRAME_RATE_HZ = 1000

# Returned times are nudged this much later (s) so that float round trips between the transport's
# clock and the device clock never make a transport call a hair too early and find nothing.
_EVENT_EPSILON_S = 1e-8

_HOST_TYPES = frozenset(t for t in MessageType if int(t) < 0x40)


@dataclass(frozen=True)
class _Config:
    """A validated CONFIGURE."""

    threshold: int
    frame_rate_hz: int
    mode: int
    dilation_px: int
    windows: tuple[tuple[int, int, int, int], ...]


class SimCpvFirmware:
    """The simulated board (a ``ByteDevice``); see the module docstring for its behaviour.

    ``settings`` (the mock rig's ``[sim]``; ``settings.board`` gives grey levels and latency,
    ``settings.noise`` the pixel flips and exposure jitter), ``seed`` (all randomness), ``view``
    (names the noise streams and, with ``mount=None``, picks the mock rig head ``left``/``right``),
    ``intrinsics``/``mount`` (the camera, aimed at the target's position at scene time 0 and then
    fixed, unless ``viewpoint`` is given), ``max_frame_rate_hz`` (declared in CAPABILITIES),
    ``clock_offset_s``/``drift_ppm``
    (the device clock, module docstring), ``serial`` (board serial, <= 16 UTF-8 bytes).
    ``viewpoint`` maps a frame's exposure time on the transport's clock (the ``now`` of the calls,
    s) to ``(scene time s, ray basis [R K^-1 | t])``, replacing the fixed camera: a board that
    sees through a moving head.
    """

    def __init__(
        self,
        settings: SimSettings | None = None,
        *,
        seed: int = 0,
        view: str = "left",
        intrinsics: CameraIntrinsics = MOCK_INTRINSICS,
        mount: HeadMount | None = None,
        max_frame_rate_hz: int = DEFAULT_MAX_FRAME_RATE_HZ,
        clock_offset_s: float = 0.0,
        drift_ppm: float = 0.0,
        serial: str | None = None,
        viewpoint: Viewpoint | None = None,
    ) -> None:
        self.settings = (settings or SimSettings()).validate()
        if mount is None:
            if view not in MOCK_MOUNTS:
                raise ValueError(
                    f"view {view!r}: the mock rig has views {sorted(MOCK_MOUNTS)} (or pass mount=)"
                )
            mount = MOCK_MOUNTS[view]
        if not 1 <= max_frame_rate_hz <= 0xFFFF:
            raise ValueError(f"max_frame_rate_hz {max_frame_rate_hz} is outside 1 .. 65535")
        if not math.isfinite(clock_offset_s) or not math.isfinite(drift_ppm) or abs(drift_ppm) >= 1e5:
            raise ValueError("clock_offset_s and drift_ppm must be finite, |drift_ppm| < 1e5")
        self.seed, self.view = seed, view
        self.intrinsics = intrinsics
        self.width, self.height = intrinsics.width, intrinsics.height
        self.max_frame_rate_hz = max_frame_rate_hz
        self.clock_offset_s = clock_offset_s
        self.drift_ppm = drift_ppm
        self._rate = 1.0 + drift_ppm * 1e-6
        self.serial = serial if serial is not None else f"SIM-{view[:5].upper()}-{seed}"[:16]
        if len(self.serial.encode("utf-8")) > 16 or "\x00" in self.serial:
            raise ValueError(f"serial {self.serial!r} is longer than 16 UTF-8 bytes")
        self.sensor = Sensor(Scene(self.settings, seed), intrinsics, view)
        pan, tilt = look_at_angles(mount, self.sensor.scene.target_centre(0.0))
        self.camera = camera_pose(mount, pan, tilt)
        """The fixed camera's pose (aimed at the target's position at scene time 0)."""
        self._rays = ray_basis(intrinsics.inverse_matrix(), self.camera)
        self._viewpoint = viewpoint
        self.last_binary: NDArray[np.uint8] | None = None
        """The binary frame (0/1) of the last capture, for tests."""
        self.trackers: list[WindowTracker] = []
        """The chip's windows of the current configuration (for tests)."""

        self.state = DeviceState.AWAIT_HELLO
        self.fault: str | None = None
        self._config: _Config | None = None
        self._masks: list[WindowMasks] = []
        self._epoch: float | None = None  # device time of the first call: scene time 0
        self._last_dev = 0.0
        # streaming
        self._next_frame_id = 0
        self._t0 = 0.0
        self._next_exposure: float | None = None
        self._raw_next = False
        # output
        self._next_status: float | None = None
        self._last_damage_nak = -math.inf
        # input
        self._rx = bytearray()
        self._rx_discarding = False
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "rx_crc_errors",
                "rx_framing_errors",
                "frames_dropped",
                "naks_sent",
                "overruns",
                *REFUSAL_COUNTER.values(),
                "frames_captured",
                "frames_sent",
                "frames_skipped",
                "naks_suppressed",
                "frames_received",
            ),
            0,
        )
        """STATUS's counters plus internal ones (captured, sent, skipped, suppressed NAKs, received)."""
        self._output = OutputQueues(self.counters)

    @property
    def scene(self) -> Scene:
        """The scene the sensor sees."""
        return self.sensor.scene

    @property
    def _image(self) -> NDArray[np.uint8]:
        """The grey frame of the last capture, before the threshold (for tests)."""
        return self.sensor.image

    @property
    def _features(self) -> deque[Outgoing]:
        """The FEATURE_FRAMEs waiting for the link (at most ``output.FEATURE_QUEUE``, C7.9)."""
        return self._output.features

    # ------------------------------------------------------------------ clocks

    def device_seconds(self, now: float) -> float:
        """The device clock at transport time ``now``, s (never below 0)."""
        return max(0.0, (now + self.clock_offset_s) * self._rate)

    def _to_host(self, device_s: float) -> float:
        return device_s / self._rate - self.clock_offset_s

    _us = staticmethod(microseconds)

    # ------------------------------------------------------------------ ByteDevice

    def receive(self, data: bytes, now: float) -> None:
        """Bytes from the host at ``now``: frames are split at 0x00 and handled in order (C1.3-C1.5)."""
        d = self._advance(now)
        buf = self._rx
        start, n = 0, len(data)
        while start < n:
            end = data.find(0, start)
            chunk = data[start:] if end < 0 else data[start:end]
            if self._rx_discarding:
                pass  # inside an oversized frame: ignored up to its delimiter
            elif len(buf) + len(chunk) > MAX_ENCODED_BYTES:
                head = bytes(buf[:8]) + chunk[:8]
                buf.clear()
                self._rx_discarding = True
                self.counters["rx_framing_errors"] += 1
                self._damage_nak(NakCode.OVERSIZED, _cobs_hint(head), d)
            else:
                buf += chunk
            if end < 0:
                break
            if not self._rx_discarding and buf:
                frame = bytes(buf)
                buf.clear()
                self._frame(frame, d)
            self._rx_discarding = False
            start = end + 1

    def transmit(self, now: float, budget: int) -> bytes:
        """At most ``budget`` bytes to send at ``now`` (``b""`` if nothing is due)."""
        return self._output.take(self._advance(now), budget)

    def next_event(self, now: float) -> float | None:
        """When ``transmit`` next has bytes: ``now`` if now, a later transport time, or None."""
        d = self._advance(now)
        if self._output.has_bytes(d):
            return now
        times = self._output.ready_times()
        if self.state == DeviceState.STREAMING and self._next_exposure is not None:
            times.append(self._next_exposure + self._latency())
        if self._next_status is not None:
            times.append(self._next_status)
        if not times:
            return None
        return max(now, self._to_host(min(times)) + _EVENT_EPSILON_S)

    # ------------------------------------------------------------------ faults (tests)

    def inject_fault(self, now: float, reason: str = "sensor") -> None:
        """Enter FAULT at ``now`` (C6.13): streaming stops; only HELLO and TIME_PING are served."""
        self._advance(now)
        self.fault = reason
        self._stop_streaming(flush=False)
        self._output.raw.clear()
        self._raw_next = False
        self.state = DeviceState.FAULT

    def clear_fault(self) -> None:
        """The fault is gone; the device stays in FAULT until the next HELLO (C6.2)."""
        self.fault = None

    # ------------------------------------------------------------------ time passes

    def _advance(self, now: float) -> float:
        """Capture every frame exposed up to ``now`` and queue due heartbeats; the device time."""
        d = max(self.device_seconds(now), self._last_dev)
        self._last_dev = d
        if self._epoch is None:
            self._epoch = d
        while self.state == DeviceState.STREAMING and self._next_exposure is not None:
            exposure = self._next_exposure
            if exposure > d:
                break
            frame_id = self._next_frame_id
            self._next_frame_id += 1
            self._next_exposure = self._exposure_of(self._next_frame_id)
            if d - exposure > CATCH_UP_HORIZON_S:
                self.counters["frames_skipped"] += 1
                self.counters["frames_dropped"] += 1
                for tracker in self.trackers:
                    tracker.reacquire_next = True
                continue
            self._capture(frame_id, exposure)
        if self._next_status is not None and self._next_status <= d:
            self._queue_answer(d, MessageType.STATUS, self._status_fields(), force=True)
            period = (
                STATUS_PERIOD_STREAMING_S if self.state == DeviceState.STREAMING else STATUS_PERIOD_IDLE_S
            )
            self._next_status += period
            if self._next_status <= d:
                self._next_status = d + period
        return d

    def _period(self) -> float:
        assert self._config is not None
        return 1.0 / self._config.frame_rate_hz

    def _latency(self) -> float:
        # at most a quarter period: the rest of the period is the transport's slack to start the
        # frame before it goes stale (C7.4)
        return min(self.settings.board.latency_s, 0.25 * self._period())

    def _exposure_of(self, frame_id: int) -> float:
        """Exposure time of streamed frame ``frame_id``, device s (one jitter draw per frame)."""
        period = self._period()
        jitter = min(max(self.sensor.noise.exposure_offset(), -0.25 * period), 0.25 * period)
        return self._t0 + (frame_id + 1) * period + jitter

    def _sense(self, exposure: float) -> NDArray[np.uint8]:
        """The binary frame the sensor sees at device time ``exposure``: render, noise, threshold."""
        assert self._config is not None and self._epoch is not None
        if self._viewpoint is None:
            scene_time, rays = exposure - self._epoch, self._rays
        else:
            scene_time, rays = self._viewpoint(self._to_host(exposure))
        binary = np.greater_equal(self.sensor.frame(scene_time, rays), self._config.threshold).view(np.uint8)
        self.last_binary = binary
        return binary

    def _capture(self, frame_id: int, exposure: float) -> None:
        """Expose, process and queue streamed frame ``frame_id``."""
        binary = self._sense(exposure)
        self.counters["frames_captured"] += 1
        windows = window_fields(self.trackers, self._masks, binary, frame_id)
        ready = exposure + self._latency()
        fields = {
            "frame_id": frame_id & 0xFFFFFFFF,
            "exposure_time_us": self._us(exposure),
            "windows": windows,
        }
        self._output.queue_feature(
            Outgoing(ready, MessageType.FEATURE_FRAME, fields, exposure, self._period())
        )
        if self._raw_next:
            self._raw_next = False
            self._queue_raw(binary, frame_id, ready)

    # ------------------------------------------------------------------ output

    def _queue_answer(
        self, d: float, kind: MessageType, fields: dict[str, Any], *, force: bool = False
    ) -> None:
        """Every answer the device gives goes through here (``OutputQueues.queue_answer``)."""
        self._output.queue_answer(d, kind, fields, force=force)

    def _queue_raw(self, binary: NDArray[np.uint8], frame_id: int, ready: float) -> None:
        """Every raw capture the device sends goes through here (``OutputQueues.queue_raw``)."""
        self._output.queue_raw(binary, frame_id, ready)

    def _status_fields(self) -> dict[str, Any]:
        c = self.counters
        return {
            "state": int(self.state),
            "rx_crc_errors": c["rx_crc_errors"] & 0xFFFFFFFF,
            "rx_framing_errors": c["rx_framing_errors"] & 0xFFFFFFFF,
            "frames_dropped": c["frames_dropped"] & 0xFFFFFFFF,
            "naks_sent": c["naks_sent"] & 0xFFFFFFFF,
            "overruns": c["overruns"] & 0xFFFFFFFF,
            **{name: c[name] & 0xFFFFFFFF for name in REFUSAL_COUNTER.values()},
        }

    def _nak(self, d: float, seq: int, type_id: int, code: NakCode) -> None:
        self._queue_answer(
            d, MessageType.NAK, {"offending_seq": seq, "offending_type": type_id, "code": int(code)}
        )

    def _ack(self, d: float, msg: Message) -> None:
        self._queue_answer(d, MessageType.ACK, {"acked_seq": msg.seq, "acked_type": int(msg.type)})

    def _damage_nak(self, code: NakCode, hint: tuple[int, int], d: float) -> None:
        """NAK a damaged frame, at most one per DAMAGE_NAK_INTERVAL_S (C6.12)."""
        if d - self._last_damage_nak < DAMAGE_NAK_INTERVAL_S:
            self.counters["naks_suppressed"] += 1
            return
        if self._output.answers_full():
            self.counters["overruns"] += 1
            return
        self._last_damage_nak = d
        self._nak(d, hint[0], hint[1], code)

    # ------------------------------------------------------------------ input

    def _frame(self, encoded: bytes, d: float) -> None:
        """One received frame (COBS bytes, no delimiter): decode, check, act or NAK (SPEC.md §8 order)."""
        try:
            msg = decode_frame(encoded)
        except (CobsError, CrcError, TruncatedError, OversizedError) as err:
            # damage: never trust the header (C2.3); seq and type are only a hint
            self.counters["rx_crc_errors" if isinstance(err, CrcError) else "rx_framing_errors"] += 1
            hint = (err.seq, err.type_id or 0) if err.seq is not None else _cobs_hint(encoded)
            self._damage_nak(err.code, hint, d)
            return
        except ProtocolError as err:
            if self._output.answers_full():
                self.counters["overruns"] += 1
                return
            code = err.code
            if (
                err.type_id is not None
                and err.type_id not in _HOST_TYPES
                and code != NakCode.UNSUPPORTED_VERSION
            ):
                code = NakCode.UNKNOWN_TYPE  # a device-to-host or unknown type, whatever its length (C6.11)
            self._refuse_intact(d, err.seq if err.seq is not None else 0xFFFF, err.type_id or 0, code)
            return
        if self._output.answers_full():
            self.counters["overruns"] += 1  # no room to answer: the frame is lost, as in a full rx buffer
            return
        self.counters["frames_received"] += 1
        if msg.type not in _HOST_TYPES:
            self._refuse(msg, d, NakCode.UNKNOWN_TYPE)
            return
        _HANDLERS[msg.type](self, msg, d)

    def _refuse_intact(self, d: float, seq: int, type_id: int, code: NakCode) -> None:
        """NAK an intact frame and count it in STATUS under its code (C6.11)."""
        self.counters[REFUSAL_COUNTER[code]] += 1
        self._nak(d, seq, type_id, code)

    def _refuse(self, msg: Message, d: float, code: NakCode) -> None:
        self._refuse_intact(d, msg.seq, int(msg.type), code)

    def _on_hello(self, msg: Message, d: float) -> None:
        # The header's version decided C5.1 (decode_frame); the payload's major must repeat it (C6.2).
        # protocol_minor only informs: a host's library may be newer than the host code that fills it.
        if msg["protocol_major"] != msg.version[0]:
            self._refuse(msg, d, NakCode.BAD_VALUE)  # state unchanged, keeps streaming
            return
        self._stop_streaming(flush=False)
        self._clear_configuration()
        self._output.raw.clear()
        self._raw_next = False
        if self.fault is None:
            self.state = DeviceState.IDLE
        self._queue_answer(
            d,
            MessageType.CAPABILITIES,
            {
                "protocol_major": PROTOCOL_VERSION[0],
                "protocol_minor": PROTOCOL_VERSION[1],
                "sensor_width": self.width,
                "sensor_height": self.height,
                "pixel_format": int(PixelFormat.BINARY),
                "max_frame_rate_hz": self.max_frame_rate_hz,
                "max_windows": MAX_WINDOWS,
                "moment_bytes": 4,
                "features": int(Features.SELF_WINDOW_2D | Features.SELF_WINDOW_3D | Features.RAW_FRAMES),
                "firmware_major": FIRMWARE_VERSION[0],
                "firmware_minor": FIRMWARE_VERSION[1],
                "firmware_patch": FIRMWARE_VERSION[2],
                "firmware_name": FIRMWARE_NAME,
                "board_serial": self.serial,
                "hello_seq": msg.seq,
            },
        )
        self._next_status = d + STATUS_PERIOD_IDLE_S

    def _on_configure(self, msg: Message, d: float) -> None:
        if self.state not in (DeviceState.IDLE, DeviceState.CONFIGURED):
            self._refuse(msg, d, NakCode.BAD_STATE)
            return
        windows = tuple((w["x0"], w["y0"], w["x1"], w["y1"]) for w in msg["windows"])
        problems = check_values(msg)
        if not 1 <= msg["frame_rate_hz"] <= self.max_frame_rate_hz:
            problems.append("frame rate")
        if msg["dilation_px"] > MAX_DILATION_PX:
            problems.append("dilation")
        if not 1 <= len(windows) <= MAX_WINDOWS:
            problems.append("window count")
        if any(not (x0 < x1 <= self.width and y0 < y1 <= self.height) for x0, y0, x1, y1 in windows):
            problems.append("window outside the sensor")
        if problems:
            self._refuse(msg, d, NakCode.BAD_VALUE)  # the configuration is kept (C6.4)
            return
        self._clear_configuration()
        self._config = _Config(
            msg["threshold"], msg["frame_rate_hz"], msg["self_window_mode"], msg["dilation_px"], windows
        )
        self.trackers = [
            WindowTracker(rect, self.width, self.height, self._config.mode, self._config.dilation_px)
            for rect in windows
        ]
        self._masks = [WindowMasks() for _ in windows]
        self._output.carried_flags = [0] * len(windows)
        self.state = DeviceState.CONFIGURED
        self._ack(d, msg)

    def _on_start(self, msg: Message, d: float) -> None:
        if self.state == DeviceState.STREAMING:
            self._ack(d, msg)  # idempotent: frame ids continue (C6.5)
            return
        if self.state != DeviceState.CONFIGURED:
            self._refuse(msg, d, NakCode.BAD_STATE)
            return
        self.state = DeviceState.STREAMING
        self._next_frame_id = 0
        self._t0 = d
        for tracker in self.trackers:
            tracker.reacquire_next = True  # each window starts from its configured rectangle
        self._next_exposure = self._exposure_of(0)
        self._ack(d, msg)
        first = d + STATUS_PERIOD_STREAMING_S
        self._next_status = first if self._next_status is None else min(self._next_status, first)

    def _on_stop(self, msg: Message, d: float) -> None:
        if self.state == DeviceState.STREAMING:
            self._stop_streaming(flush=True)
            self.state = DeviceState.CONFIGURED
            for masks in self._masks:
                masks.in_force, masks.epipole, masks.pending = None, None, []
        elif self.state not in (DeviceState.IDLE, DeviceState.CONFIGURED):
            self._refuse(msg, d, NakCode.BAD_STATE)
            return
        self._ack(d, msg)  # after the flushed frames: no FEATURE_FRAME follows it (C6.6, C7.5)

    def _on_time_ping(self, msg: Message, d: float) -> None:
        if self.state == DeviceState.AWAIT_HELLO:
            self._refuse(msg, d, NakCode.BAD_STATE)
            return
        self._queue_answer(
            d,
            MessageType.TIME_PONG,
            {"host_time_us": msg["host_time_us"], "device_rx_time_us": self._us(d)},
        )

    def _window_command_ok(self, msg: Message, d: float, *, mask: bool) -> bool:
        config = self._config
        if self.state not in (DeviceState.CONFIGURED, DeviceState.STREAMING) or config is None:
            self._refuse(msg, d, NakCode.BAD_STATE)
            return False
        if (mask and config.mode != SelfWindowMode.MODE_3D) or config.mode == SelfWindowMode.NONE:
            self._refuse(msg, d, NakCode.BAD_STATE)
            return False
        index = msg["window"]
        if index >= len(config.windows) and not (not mask and index == 0xFF):
            self._refuse(msg, d, NakCode.BAD_VALUE)
            return False
        return True

    def _on_mask_update(self, msg: Message, d: float) -> None:
        if not self._window_command_ok(msg, d, mask=True):
            return
        wedge = EpipolarMask(*mask_update_wedge(msg))
        if wedge.problem() is not None:
            self._refuse(msg, d, NakCode.BAD_VALUE)
            return
        pending = self._masks[msg["window"]].pending
        pending.append((msg["applies_from_frame"], wedge))
        del pending[:-PENDING_MASKS]  # bounded: a host far ahead of the frames loses its oldest

    def _on_reacquire(self, msg: Message, d: float) -> None:
        if not self._window_command_ok(msg, d, mask=False):
            return
        index = msg["window"]
        for i in range(len(self.trackers)) if index == 0xFF else (index,):
            self.trackers[i].reacquire_next = True
            masks = self._masks[i]
            masks.in_force, masks.pending = None, []

    def _on_raw_request(self, msg: Message, d: float) -> None:
        if self.state not in (DeviceState.CONFIGURED, DeviceState.STREAMING):
            self._refuse(msg, d, NakCode.BAD_STATE)
            return
        if self._output.raw or self._raw_next:
            self._refuse(msg, d, NakCode.BUSY)
            return
        if self.state == DeviceState.STREAMING:
            self._raw_next = True
        else:
            self._queue_raw(self._sense(d), RAW_CAPTURE_FRAME_ID, d)

    # ------------------------------------------------------------------ state helpers

    def _stop_streaming(self, *, flush: bool) -> None:
        """Leave STREAMING: captured frames are sent before what follows (``flush``) or dropped."""
        if self.state != DeviceState.STREAMING:
            return
        self._next_exposure = None
        self._output.end_features(flush=flush)
        if self._raw_next:  # the frame it waited for will not come: capture one now
            self._raw_next = False
            self._queue_raw(self._sense(self._last_dev), self._next_frame_id, self._last_dev)

    def _clear_configuration(self) -> None:
        self._config = None
        self.trackers = []
        self._masks = []
        self._output.carried_flags = []


_HANDLERS: dict[MessageType, Callable[[SimCpvFirmware, Message, float], None]] = {
    MessageType.HELLO: SimCpvFirmware._on_hello,
    MessageType.CONFIGURE: SimCpvFirmware._on_configure,
    MessageType.START: SimCpvFirmware._on_start,
    MessageType.STOP: SimCpvFirmware._on_stop,
    MessageType.TIME_PING: SimCpvFirmware._on_time_ping,
    MessageType.MASK_UPDATE: SimCpvFirmware._on_mask_update,
    MessageType.REACQUIRE: SimCpvFirmware._on_reacquire,
    MessageType.RAW_REQUEST: SimCpvFirmware._on_raw_request,
}


def _cobs_hint(encoded: bytes) -> tuple[int, int]:
    """(seq, type) from the first decoded bytes of a damaged frame; (0xFFFF, 0) if under 4 (C6.11)."""
    out = bytearray()
    i, n = 0, len(encoded)
    while i < n and len(out) < 4:
        code = encoded[i]
        i += 1
        if code == 0:
            break
        run = encoded[i : i + code - 1]
        out += run
        i += code - 1
        if len(run) < code - 1:
            break
        if code != 0xFF and i < n:
            out.append(0)
    if len(out) < 4:
        return 0xFFFF, 0
    return out[2] | out[3] << 8, out[1]
