"""A simulated CPV vision board that speaks the wire protocol of ``firmware_protocol/SPEC.md`` byte for byte.

``SimCpvFirmware`` is a ``sim_backends.links.ByteDevice``: served by ``PtyServer``, ``TcpServer`` or
``SimUsbDevice`` (a simulated board on real transports), or driven in process.  It is the
device side of SPEC.md: the state machine of §6 (AWAIT_HELLO -> IDLE -> CONFIGURED -> STREAMING,
FAULT), the answers and NAKs of §6/§8, the timing of §7 and the mask and frontier semantics of
C4.6 / `docs/tracking-math.md` section 9.  What it sees is the mock rig's scene (``Scene``) rendered by
``FrameRenderer`` from a fixed camera, with ``BoardNoise`` pixel flips and exposure jitter, and the
chip's per-window self-windowing of ``drivers.cpv_chip`` (the semantics of
``CpvEmulator``, extended to configured rectangles, several windows and the 3D wedge mask).

Time.  The device never reads a clock.  Every call gets ``now`` (the transport's monotonic clock, s);
the device clock is ``(now + clock_offset_s) * (1 + drift_ppm * 1e-6)`` seconds, sent as whole
microseconds (floor; never negative).  Frames are exposed on that clock: after START at device time
``t0``, frame ``k`` is exposed at ``t0 + (k + 1) / rate`` plus jitter (clipped to a quarter period,
so exposures strictly increase) and its FEATURE_FRAME may leave ``min(latency_s, period / 4)`` later.
The scene runs on the device clock too: scene time = device time since the device's first call.

Output.  ``transmit(now, budget)`` never returns more than ``budget`` bytes; a frame may span several
calls (the link is a byte stream).  At each frame boundary the next frame is chosen: first the
answer queue (ACK, NAK, CAPABILITIES, TIME_PONG, STATUS, in order), then FEATURE_FRAMEs and
RAW_CHUNKs, alternating when both wait.  Header time and seq are assigned when a frame starts to
leave (C3.3, C3.4), so seq has no gaps.  When the link is slower than the frame rate, whole
FEATURE_FRAMEs are dropped, never queued without bound (C7.9): at most ``FEATURE_QUEUE`` wait, and a
frame that could not start before ``exposure + period`` (C7.4) is dropped; both count in
``frames_dropped``.  A frame already started is always finished.  A dropped frame's REACQUIRING flags
go out on the next FEATURE_FRAME sent (C4.5), so a reset is never lost with the frame that showed it.

Defined behaviour beyond SPEC.md (a firmware engineer's choices, documented):

* STATUS every 50 ms while streaming, every 500 ms otherwise (half of C7.6's limits).
* NAKs of damaged frames (BAD_CRC, OVERSIZED, short BAD_LENGTH) are limited to one per ms of device
  time (C6.12); every such frame is still counted.  The NAK of an oversized frame carries the seq
  and type decoded from its first bytes.
* More than ``ANSWER_QUEUE`` unsent answers: a further host frame is discarded unanswered and counted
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

import argparse
import math
import os
import sys
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.cpv_chip import WindowTracker, pack_rows
from drivers.geometry import CameraIntrinsics, HeadMount, Pose, camera_pose, look_at_angles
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
    WindowFlags,
    check_values,
    decode_frame,
    encode,
)
from firmware_protocol.clauses import RAW_CAPTURE_FRAME_ID
from firmware_protocol.errors import (
    CobsError,
    CrcError,
    OversizedError,
    ProtocolError,
    TruncatedError,
)
from sim_backends.links._server import exit_status
from sim_backends.noise import BoardNoise
from sim_backends.render import FrameRenderer, ray_basis, sphere_shape
from sim_backends.scene import Scene
from sim_backends.settings import MAX_DILATION_PX, SCENARIO_NAMES, ObstacleSettings, SimSettings

FIRMWARE_NAME = "gazeloop-sim"
FIRMWARE_VERSION = (0, 1, 0)

#: the mock rig's camera (``runtime.config.CameraSettings`` defaults), repeated here because
#: ``sim_backends`` may not import ``runtime`` (docs/architecture.md); a test checks they agree.
MOCK_INTRINSICS = CameraIntrinsics(200.0, 200.0, 63.5, 63.5, 0.0, 128, 128)
#: the mock rig's heads: bases 5 cm either side of the rig origin, camera at the head's origin.
MOCK_MOUNTS: Mapping[str, HeadMount] = {
    "left": HeadMount(Pose.from_euler((-0.05, 0.0, 0.0), (0.0, 0.0, 0.0)), Pose.identity()),
    "right": HeadMount(Pose.from_euler((0.05, 0.0, 0.0), (0.0, 0.0, 0.0)), Pose.identity()),
}

STATUS_PERIOD_STREAMING_S = 0.050
STATUS_PERIOD_IDLE_S = 0.500
DAMAGE_NAK_INTERVAL_S = 1e-3
FEATURE_QUEUE = 2
ANSWER_QUEUE = 64
PENDING_MASKS = 8
CATCH_UP_HORIZON_S = 0.100
DEFAULT_MAX_FRAME_RATE_HZ = 1000

# Returned times are nudged this much later (s) so that float round trips between the transport's
# clock and the device clock never make a transport call a hair too early and find nothing.
_EVENT_EPSILON_S = 1e-8
_READY_EPSILON_S = 1e-9

_HOST_TYPES = frozenset(t for t in MessageType if int(t) < 0x40)
_REACQUIRING = int(WindowFlags.REACQUIRING)


@dataclass(frozen=True)
class _Config:
    """A validated CONFIGURE."""

    threshold: int
    frame_rate_hz: int
    mode: int
    dilation_px: int
    windows: tuple[tuple[int, int, int, int], ...]


@dataclass
class _WindowMasks:
    """The 3D masks of one window: the one in force, and those received but not yet due."""

    in_force: EpipolarMask | None = None
    epipole: tuple[float, float] | None = None
    pending: list[tuple[int, EpipolarMask]] = field(
        default_factory=list
    )  # (applies_from_frame, wedge), by receipt

    def for_frame(self, frame_id: int) -> EpipolarMask | None:
        """The mask for ``frame_id``: the newest received one that is due replaces every older one."""
        due = [i for i, (first, _) in enumerate(self.pending) if first <= frame_id]
        if due:
            last = due[-1]
            self.in_force = self.pending[last][1]
            self.epipole = self.in_force.epipole
            del self.pending[: last + 1]
        return self.in_force


@dataclass
class _Out:
    """A message waiting to be sent: encoded (seq, header time) only when it starts to leave."""

    ready_at: float  # device time, s
    kind: MessageType
    fields: dict[str, Any]
    exposure_s: float | None = None  # FEATURE_FRAMEs: device exposure time, for the staleness rule
    period_s: float = 0.0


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
        viewpoint: Callable[[float], tuple[float, NDArray[np.float64]]] | None = None,
    ) -> None:
        self.settings = (settings or SimSettings()).validate()
        self._viewpoint = viewpoint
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
        board = self.settings.board
        self.scene = Scene(self.settings, seed)
        pan, tilt = look_at_angles(mount, self.scene.target_centre(0.0))
        self.camera = camera_pose(mount, pan, tilt)
        self._rays = ray_basis(intrinsics.inverse_matrix(), self.camera)
        self.renderer = FrameRenderer(intrinsics, board.target_level, board.background_level)
        self.noise = BoardNoise(self.settings.noise, board, seed, view, pixels=self.width * self.height)
        self._image = np.empty((self.height, self.width), dtype=np.uint8)
        self.last_binary: NDArray[np.uint8] | None = None
        """The binary frame (0/1) of the last capture, for tests."""
        self.trackers: list[WindowTracker] = []
        """The chip's windows of the current configuration (for tests)."""

        self.state = DeviceState.AWAIT_HELLO
        self.fault: str | None = None
        self._config: _Config | None = None
        self._masks: list[_WindowMasks] = []
        self._epoch: float | None = None  # device time of the first call: scene time 0
        self._last_dev = 0.0
        # streaming
        self._next_frame_id = 0
        self._t0 = 0.0
        self._next_exposure: float | None = None
        self._raw_next = False
        # output
        self._answers: deque[_Out] = deque()
        self._features: deque[_Out] = deque()
        self._raw: deque[_Out] = deque()
        # per window: REACQUIRING of dropped frames, carried to the next FEATURE_FRAME sent (C4.5)
        self._carried_flags: list[int] = []
        self._last_was_feature = False
        self._wire = memoryview(b"\x00")  # C6.1: one 0x00 after reset ends a receiver's partial frame
        self._seq = 0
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

    # ------------------------------------------------------------------ clocks

    def device_seconds(self, now: float) -> float:
        """The device clock at transport time ``now``, s (never below 0)."""
        return max(0.0, (now + self.clock_offset_s) * self._rate)

    def _to_host(self, device_s: float) -> float:
        return device_s / self._rate - self.clock_offset_s

    @staticmethod
    def _us(device_s: float) -> int:
        return math.floor(device_s * 1e6)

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
        d = self._advance(now)
        out = bytearray()
        while len(out) < budget:
            if not self._wire and not self._start_next(d):
                break
            take = min(budget - len(out), len(self._wire))
            out += self._wire[:take]
            self._wire = self._wire[take:]
        return bytes(out)

    def next_event(self, now: float) -> float | None:
        """When ``transmit`` next has bytes: ``now`` if now, a later transport time, or None."""
        d = self._advance(now)
        if self._wire or self._ready_now(d):
            return now
        times = [q[0].ready_at for q in (self._answers, self._features, self._raw) if q]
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
        self._raw.clear()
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
        jitter = min(max(self.noise.exposure_offset(), -0.25 * period), 0.25 * period)
        return self._t0 + (frame_id + 1) * period + jitter

    def _sense(self, exposure: float) -> NDArray[np.uint8]:
        """The binary frame the sensor sees at device time ``exposure``: render, noise, threshold."""
        assert self._config is not None and self._epoch is not None
        if self._viewpoint is None:
            t, rays = exposure - self._epoch, self._rays
        else:
            t, rays = self._viewpoint(self._to_host(exposure))
        objects = [self.scene.target_shape(t)]
        obstacle = self.scene.obstacle_at(t)
        if obstacle is not None:
            objects.append((obstacle[0], sphere_shape(obstacle[1])))
        image = self.renderer.render_rays(rays, objects, self._image)
        self.noise.flip_pixels(image)
        binary = np.greater_equal(image, self._config.threshold).view(np.uint8)
        self.last_binary = binary
        return binary

    def _capture(self, frame_id: int, exposure: float) -> None:
        """Expose, process and queue streamed frame ``frame_id``."""
        binary = self._sense(exposure)
        self.counters["frames_captured"] += 1
        windows = []
        for tracker, masks in zip(self.trackers, self._masks, strict=True):
            wedge = masks.for_frame(frame_id) if tracker.mode == SelfWindowMode.MODE_3D else None
            flags, m, f = tracker.process(binary, wedge, masks.epipole)
            windows.append(
                {
                    "flags": int(flags),
                    "m00": m[0],
                    "m10": m[1],
                    "m01": m[2],
                    "m20": m[3],
                    "m11": m[4],
                    "m02": m[5],
                    "f_max_u": f[0],
                    "f_max_v": f[1],
                    "f_min_u": f[2],
                    "f_min_v": f[3],
                }
            )
        ready = exposure + self._latency()
        if len(self._features) >= FEATURE_QUEUE:
            self._drop(self._features.popleft())  # the link is behind: the oldest waiting frame (C7.9)
        fields = {
            "frame_id": frame_id & 0xFFFFFFFF,
            "exposure_time_us": self._us(exposure),
            "windows": windows,
        }
        self._features.append(_Out(ready, MessageType.FEATURE_FRAME, fields, exposure, self._period()))
        if self._raw_next:
            self._raw_next = False
            self._queue_raw(binary, frame_id, ready)

    def _queue_raw(self, binary: NDArray[np.uint8], frame_id: int, ready: float) -> None:
        """RAW_CHUNKs of ``binary`` (C4.7): as many whole rows per chunk as the payload allows."""
        row_bytes = (self.width + 7) // 8
        packed = pack_rows(binary)
        per_chunk = max(1, min(255, 245 // row_bytes))
        for first in range(0, self.height, per_chunk):
            rows = min(per_chunk, self.height - first)
            fields = {
                "frame_id": frame_id & 0xFFFFFFFF,
                "first_row": first,
                "rows": rows,
                "width_px": self.width,
                "data": packed[first * row_bytes : (first + rows) * row_bytes],
            }
            self._raw.append(_Out(ready, MessageType.RAW_CHUNK, fields))

    # ------------------------------------------------------------------ output

    def _queue_answer(
        self, d: float, kind: MessageType, fields: dict[str, Any], *, force: bool = False
    ) -> None:
        if len(self._answers) >= ANSWER_QUEUE and not force:
            return  # callers check _answer_room first; heartbeats (force) are never lost
        self._answers.append(_Out(d, kind, fields))

    def _stale(self, item: _Out, d: float) -> bool:
        return item.exposure_s is not None and d > item.exposure_s + item.period_s

    def _drop_stale(self, queue: deque[_Out], d: float) -> None:
        while queue and self._stale(queue[0], d):
            self._drop(queue.popleft())

    def _drop(self, item: _Out) -> None:
        """A FEATURE_FRAME not sent (C7.9): counted, and its REACQUIRING flags carried (C4.5)."""
        self.counters["frames_dropped"] += 1
        for i, window in enumerate(item.fields["windows"][: len(self._carried_flags)]):
            self._carried_flags[i] |= window["flags"] & _REACQUIRING

    def _carry_flags(self, item: _Out) -> None:
        """Put the REACQUIRING flags of frames dropped since the last one sent on ``item`` (C4.5)."""
        for i, window in enumerate(item.fields["windows"][: len(self._carried_flags)]):
            window["flags"] |= self._carried_flags[i]
            self._carried_flags[i] = 0

    def _ready_now(self, d: float) -> bool:
        for queue in (self._answers, self._features, self._raw):
            self._drop_stale(queue, d)
            if queue and queue[0].ready_at <= d + _READY_EPSILON_S:
                return True
        return False

    def _start_next(self, d: float) -> bool:
        """Put the next due message on the wire; False if none is due."""
        self._drop_stale(self._answers, d)
        self._drop_stale(self._features, d)
        due = d + _READY_EPSILON_S
        item: _Out | None = None
        if self._answers and self._answers[0].ready_at <= due:
            item = self._answers.popleft()
        else:
            feature = bool(self._features) and self._features[0].ready_at <= due
            raw = bool(self._raw) and self._raw[0].ready_at <= due
            if feature and (not raw or not self._last_was_feature):
                item = self._features.popleft()
                self._last_was_feature = True
            elif raw:
                item = self._raw.popleft()
                self._last_was_feature = False
        if item is None:
            return False
        # Built directly, not through message(): the fields are ours and in range, and encode() still
        # packs every value with struct (which refuses anything out of range).  Saves ~40 us a frame.
        msg = Message(item.kind, item.fields, self._seq, self._us(d))
        self._seq = (self._seq + 1) & 0xFFFF
        if item.kind == MessageType.FEATURE_FRAME:
            self._carry_flags(item)
            self.counters["frames_sent"] += 1
        elif item.kind == MessageType.NAK:
            self.counters["naks_sent"] += 1
        self._wire = memoryview(encode(msg))
        return True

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
        if len(self._answers) >= ANSWER_QUEUE:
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
            if len(self._answers) >= ANSWER_QUEUE:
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
        if len(self._answers) >= ANSWER_QUEUE:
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
        self._raw.clear()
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
        self._masks = [_WindowMasks() for _ in windows]
        self._carried_flags = [0] * len(windows)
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
            d, MessageType.TIME_PONG, {"host_time_us": msg["host_time_us"], "device_rx_time_us": self._us(d)}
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
        wedge = EpipolarMask(
            (msg["epipole_u"], msg["epipole_v"]),
            (msg["line1_a"], msg["line1_b"], msg["line1_c"]),
            (msg["line2_a"], msg["line2_b"], msg["line2_c"]),
            msg["dilation_px"],
        )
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
        if self._raw or self._raw_next:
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
        if flush:
            self._answers.extend(self._features)
        else:
            self.counters["frames_dropped"] += len(self._features)
        self._features.clear()
        if self._raw_next:  # the frame it waited for will not come: capture one now
            self._raw_next = False
            self._queue_raw(self._sense(self._last_dev), self._next_frame_id, self._last_dev)

    def _clear_configuration(self) -> None:
        self._config = None
        self.trackers = []
        self._masks = []
        self._carried_flags = []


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


# ---------------------------------------------------------------------- construction from strings


def _flag(text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected on/off, got {text!r}")


def _seed(text: str) -> int:
    value = int(text)
    if value < 0:
        raise ValueError("must be >= 0")
    return value


def _scenario(text: str) -> str:
    if text not in SCENARIO_NAMES:
        raise ValueError(f"one of {', '.join(SCENARIO_NAMES)}")
    return text


#: make_device options: name -> (parser, meaning).  ``frame_rate`` is a synonym of ``max_frame_rate``
#: (the rate itself is the host's choice, in CONFIGURE).
OPTIONS: Mapping[str, tuple[Callable[[str], Any], str]] = {
    "seed": (_seed, "seed of every random stream, int >= 0 (0)"),
    "scenario": (_scenario, f"target motion: {', '.join(SCENARIO_NAMES)} (circular)"),
    "view": (str, "mock rig view, left or right (left)"),
    "max_frame_rate": (int, f"highest frame rate declared in CAPABILITIES, Hz ({DEFAULT_MAX_FRAME_RATE_HZ})"),
    "frame_rate": (int, "synonym of max_frame_rate"),
    "drift_ppm": (float, "device clock rate error, ppm (0)"),
    "offset_s": (float, "device clock offset from the transport's clock, s (0)"),
    "obstacle": (_flag, "the occluding sphere of the mock scene, on/off (off)"),
    "flip_prob": (float, "pixel flip probability per pixel per frame (2e-4)"),
    "jitter_s": (float, "exposure jitter standard deviation, s (20e-6)"),
    "serial": (str, "board serial, <= 16 bytes (SIM-<VIEW>-<seed>)"),
    "head": (str, "file of a head's published angles (sim_backends.head_angles): see through that head"),
}


def parse_options(args: Sequence[str]) -> dict[str, Any]:
    """``["seed=3", "view=right"]`` -> ``{"seed": 3, "view": "right"}``; ``ValueError`` naming a bad one."""
    values: dict[str, Any] = {}
    for arg in args:
        key, sep, text = arg.partition("=")
        if not sep or key not in OPTIONS:
            raise ValueError(
                f"unknown device option {arg!r} (options: {', '.join(f'{k}=' for k in OPTIONS)})"
            )
        try:
            values[key] = OPTIONS[key][0](text)
        except ValueError as err:
            raise ValueError(f"device option {arg!r}: {err}") from None
    return values


def settings_from_options(args: Sequence[str]) -> SimSettings:
    """The ``SimSettings`` a board made by ``make_device(*args)`` simulates (``ValueError`` if bad)."""
    return _settings(parse_options(args))


def _settings(o: Mapping[str, Any]) -> SimSettings:
    settings = SimSettings()
    if "scenario" in o:
        settings = replace(settings, scenario=o["scenario"])
    if o.get("obstacle"):
        settings = replace(settings, obstacle=ObstacleSettings(enabled=True))
    noise = settings.noise
    if "flip_prob" in o:
        noise = replace(noise, pixel_flip_prob=o["flip_prob"])
    if "jitter_s" in o:
        noise = replace(noise, exposure_jitter_s=o["jitter_s"])
    settings = replace(settings, noise=noise)
    try:
        settings.validate()
    except Exception as err:  # ConfigurationError: one line, as for any other bad option
        raise ValueError(str(err)) from None
    return settings


def make_device(*args: str) -> SimCpvFirmware:
    """A ``SimCpvFirmware`` from string options ``key=value`` (``OPTIONS``); the transports' factory.

    ``python -m sim_backends.links.pty_server sim_backends.cpv_firmware:make_device seed=3`` serves
    one on a pty.  Raises ``ValueError`` with a one-line message for a bad option.
    """
    o = parse_options(args)
    settings = _settings(o)
    view = o.get("view", "left")
    viewpoint = _head_viewpoint(o["head"], view) if "head" in o else None
    return SimCpvFirmware(
        settings,
        seed=o.get("seed", 0),
        view=view,
        max_frame_rate_hz=o.get("max_frame_rate", o.get("frame_rate", DEFAULT_MAX_FRAME_RATE_HZ)),
        clock_offset_s=o.get("offset_s", 0.0),
        drift_ppm=o.get("drift_ppm", 0.0),
        serial=o.get("serial"),
        viewpoint=viewpoint,
    )


def _head_viewpoint(path: str, view: str) -> Callable[[float], tuple[float, NDArray[np.float64]]]:
    """Render through the mock rig head ``view`` whose angles another process publishes at ``path``.

    Each frame shows the scene at the loop time of its exposure, through the head's angles then
    (``AngleReader.angles_at``: the latest published record moved on at its rates).  The
    transport's clock must be the publisher's (both ``time.monotonic``).  The publisher writes
    the head's starting angles before the board is started.
    """
    from drivers.geometry import camera_matrix
    from sim_backends.head_angles import AngleReader

    if view not in MOCK_MOUNTS:
        raise ValueError(f"head= needs a mock rig view ({', '.join(sorted(MOCK_MOUNTS))}), not {view!r}")
    try:
        reader = AngleReader(path)
    except OSError as err:
        raise ValueError(f"head={path}: {err.strerror}") from None
    mount = MOCK_MOUNTS[view]
    k_inv = MOCK_INTRINSICS.inverse_matrix()
    # camera_matrix with the hand-eye rotation times K^-1 gives [R K^-1 | t] directly
    ray_mount = HeadMount(mount.base, Pose(mount.hand_eye.rotation @ k_inv, mount.hand_eye.translation))

    def look(exposure_s: float) -> tuple[float, NDArray[np.float64]]:
        time, pan, tilt = reader.angles_at(exposure_s) or (0.0, 0.0, 0.0)
        return time, camera_matrix(ray_mount, pan, tilt)[:3]

    return look


# ---------------------------------------------------------------------- command line


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(
        self, message: str
    ) -> Any:  # one line, no usage block (the CLI's contract: errors are one line)
        raise _UsageError(message)


def request_priority(priority: int) -> bool:
    """Run this thread (and threads it starts) at SCHED_FIFO ``priority``; False, with a warning, if refused.

    A board streaming at 1 kHz must start each frame within 0.75 ms of its being ready (C7.4: one
    period after exposure).  A process at normal priority beside CPU-bound ones is often woken
    several ms late, and the board drops those frames; at a real-time priority it wakes on time.  It
    needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least ``priority``; without, the board serves at
    normal priority.  The board uses ~15 % of a CPU at 1 kHz, far below the kernel's RT throttling.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as err:  # AttributeError: no sched_setscheduler on this OS
        print(
            f"gazeloop sim cpv: warning: SCHED_FIFO priority {priority} not available ({err});"
            " serving at normal priority",
            file=sys.stderr,
        )
        return False
    return True


def serve(argv: list[str]) -> int:
    """``gazeloop sim cpv --pty | --tcp HOST:PORT [key=value ...] [--rate B/s | --baud N] ...``.

    Prints the device path (pty) or ``socket://HOST:PORT`` on one line, serves a fresh board per host
    session until SIGINT, SIGTERM or SIGHUP (returns 128 + its number) or stdin EOF with
    ``--stdin-eof-stops`` (returns 0).  A bad option
    prints one line ``gazeloop sim cpv: error: ...`` on stderr and returns 2.  ``--priority N``
    serves at SCHED_FIFO priority N (``request_priority``).
    """
    parser = _Parser(prog="gazeloop sim cpv", description="Serve a simulated CPV board (SPEC.md v1).")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    where.add_argument("--tcp", metavar="HOST:PORT", help="serve on a TCP port (0: pick one)")
    rate = parser.add_mutually_exclusive_group()
    rate.add_argument("--rate", type=float, help="device -> host link rate, bytes/s (unlimited)")
    rate.add_argument("--baud", type=int, help="device -> host rate of a UART at this baud rate (8N1)")
    parser.add_argument("--rx-rate", type=float, help="host -> device link rate, bytes/s (unlimited)")
    parser.add_argument("--symlink", help="with --pty: keep a stable symlink to the pty here")
    parser.add_argument("--stdin-eof-stops", action="store_true", help="also stop when stdin closes")
    parser.add_argument(
        "--priority",
        type=int,
        default=0,
        help="serve at this SCHED_FIFO priority, 1-99 (0: normal scheduling); if refused, a warning",
    )
    parser.add_argument("options", nargs="*", help="device options key=value: " + ", ".join(OPTIONS))
    try:
        ns = parser.parse_intermixed_args(argv)
        options = tuple(ns.options)
        make_device(*options)  # fail now, with one line, rather than at the first host session
        host, port = "", 0
        if ns.tcp is not None:
            host, sep, port_text = ns.tcp.rpartition(":")
            if not sep or not host or not port_text.isdigit() or not 0 <= int(port_text) <= 0xFFFF:
                raise _UsageError(f"--tcp expects HOST:PORT, got {ns.tcp!r}")
            port = int(port_text)
        if ns.baud is not None and ns.baud <= 0:
            raise _UsageError("--baud must be > 0")
        if not 0 <= ns.priority <= 99:
            raise _UsageError(f"--priority must be 0 (normal scheduling) or 1-99, got {ns.priority}")
    except (_UsageError, ValueError) as err:
        print(f"gazeloop sim cpv: error: {err}", file=sys.stderr)
        return 2
    from sim_backends.links.rate import uart_rate  # the transports are imported on demand

    tx_rate = uart_rate(ns.baud) if ns.baud is not None else ns.rate

    def factory() -> SimCpvFirmware:
        return make_device(*options)

    if ns.priority:
        request_priority(ns.priority)
    try:
        if ns.pty:
            from sim_backends.links.pty_server import serve_pty

            stopped_by = serve_pty(
                factory,
                rate=tx_rate,
                rx_rate=ns.rx_rate,
                symlink=ns.symlink,
                stdin_eof_stops=ns.stdin_eof_stops,
            )
        else:
            from sim_backends.links.tcp_server import serve_tcp

            stopped_by = serve_tcp(
                factory, host, port, rate=tx_rate, rx_rate=ns.rx_rate, stdin_eof_stops=ns.stdin_eof_stops
            )
    except OSError as err:  # e.g. the port is taken
        print(f"gazeloop sim cpv: error: {err}", file=sys.stderr)
        return 1
    return exit_status(stopped_by)


if __name__ == "__main__":
    sys.exit(serve(sys.argv[1:]))
