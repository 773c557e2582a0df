"""A software vision board: any OpenCV camera or video file as a source of CPV feature frames.

``OpenCvBoard`` is a ``VisionBoard`` that grabs frames with ``cv2.VideoCapture``
and computes on the host what the CPV chip computes on its die: one full-frame
window, thresholded, self-windowed in the rig's ``tracking.self_window`` mode
(``context.self_window``: none, 2d or 3d with the host's epipolar masks), its
moments and (3D) frontier points, by ``drivers.cpv_emulator.CpvEmulator``, the chip
algorithm of ``drivers.cpv_chip.WindowTracker`` that the simulated
boards run too.  So a lab without a CPV can run the whole pipeline from webcams
or recordings.
Registered for ``opencv://`` in ``drivers.registry.BOARD_BACKENDS`` by
``open_opencv_board``.

Addresses:

* ``opencv://0``: camera index 0 (``opencv:///dev/video2``: a camera by its device path);
* ``opencv:///path/video.mp4`` (absolute), ``opencv://clips/run1.avi`` (relative to the
  working directory), ``opencv:///data/frame_%03d.png`` (an image sequence, as
  ``cv2.VideoCapture`` reads it).

Options (``?key=value&...``; an unknown key is a ``ConfigurationError``):

* ``threshold`` (0..255, default 128): a pixel is target when its grey level is ``>= threshold``.
* ``invert`` (0 or 1, default 0): invert the grey image first (a dark target on a bright ground).
* ``dilation`` (0..255 px, default 2): the self-window's growth per frame (Chebyshev radius).
* ``loop`` (0 or 1, default 0; files only): at the end of the file, play it again.
* ``fps`` (Hz): a file plays at this rate instead of its own; a camera is asked for it.
* ``width``, ``height`` (px, both or neither): the frame size the source must deliver; a camera
  is asked for it, and any source that delivers another size fails ``configure``.

Image size.  Features are computed at the rig's intrinsics size (``context.intrinsics``),
the pixel frame the estimator's camera model describes.  A source of that size is used
as is; a source of the same aspect ratio is resized to it (``cv2.INTER_AREA`` when
shrinking); any other size is a ``ConfigurationError`` (stretching would not match the
intrinsics: calibrate at the source's size, or ask a camera for another with ``width``/``height``).

Lifecycle:

* ``configure()`` opens the source and reads its first frame (proof that it is a video,
  and its true size); raises ``DeviceNotFoundError`` (no such camera or file;
  ``DeviceAccessError`` when permission is denied) or ``ConfigurationError`` (not a
  video, wrong size, bad option), each one line naming the address.
* ``activate()`` starts the capture thread; the first frame re-acquires (full-frame window,
  REACQUIRING), as the chip's first frame after START.
* ``read(time, period)`` never blocks and reads a clock once per run: it takes the newest
  frame under a lock (or ``None``); frames replaced before a read are ``superseded``.
* ``write(time, period, request)`` never blocks: ``reacquire=True`` resets the self-window
  (and drops a 3D mask) and ``mask`` replaces the 3D mask, both from the next frame the
  capture thread processes; the requests of several cycles between two frames take effect
  together, in order.  A mask in another mode, or one whose lines miss its epipole, is
  refused and counted (``refused_masks``), as the chip does.
* ``deactivate()`` stops and joins the capture thread; ``close()`` also releases the source
  (idempotent, never raises).

The capture thread.  A camera paces itself (``read`` blocks in the driver until the
next frame; OpenCV's buffer is set to one frame so the newest is taken).  A file is
paced by the thread at its frame rate: frame ``n`` of an activation is presented at
``start + n / fps``; a thread that falls more than a frame period behind re-anchors
its schedule (counted ``late_frames``) rather than skip frames, because the
self-window needs every frame, as on the chip.  Each frame is converted to grey,
resized, inverted if asked, thresholded and run through the emulator; ``frame_id``
counts the frames the board produced (0, 1, ... continuous over loops and
re-activations).  At the end of a file the board stops (``ended``, counted
``end_of_file``; ``read`` returns the last frame if unread, then ``None``), or with
``loop=1`` rewinds (counted ``loops``) and re-acquires, since the image jumps.  A
camera whose reads fail ``CAMERA_READ_FAILURES`` times in a row has vanished: counted
``link_errors``, and every later ``read`` raises ``LinkBrokenError``; any other failure
of the thread is counted ``faults`` and raised by ``read`` as ``DeviceFaultError``.
The thread never dies with a traceback.

Time base (as ``drivers.cpv_board``).  Frames are stamped with ``time.monotonic`` on the
capture thread: a camera's frame when ``VideoCapture.read`` returns it (the driver's
latency before that is not known to OpenCV), a file's frame at its presentation time.
The run's clock is learnt from the ``read(time, ...)`` calls (``drivers.run_time``):
``exposure_time = stamp - run_offset``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time as _time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import cv2
import numpy as np

from drivers.cpv_emulator import CpvEmulator
from drivers.errors import (
    ConfigurationError,
    DeviceAccessError,
    DeviceFaultError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    GazeloopError,
    LinkBrokenError,
)
from drivers.interfaces import VisionBoard
from drivers.registry import DeviceAddress, DeviceContext
from drivers.run_time import RunTimeAxis
from drivers.types import BoardRequest, EpipolarMask, FeatureFrame, WindowFeatures, WindowFlags
from firmware_protocol import SELF_WINDOW_MODE_NAMES, SelfWindowMode

log = logging.getLogger(__name__)

OPTIONS = ("threshold", "invert", "dilation", "loop", "fps", "width", "height")
"""The ``?key=value`` options an ``opencv://`` address takes (module docstring)."""
CAMERA_READ_FAILURES = 3
"""Consecutive failed reads after which a camera counts as vanished."""
CAMERA_RETRY_S = 0.05
"""Wait between two failed camera reads (a driver may recover from one glitch)."""
JOIN_TIMEOUT_S = 2.0
"""How long ``deactivate``/``close`` wait for the capture thread (a camera read may hang in its driver)."""


class Capture(Protocol):
    """What the board uses of a ``cv2.VideoCapture`` (tests inject stand-ins through ``capture_opener``)."""

    def read(self) -> tuple[bool, Any]: ...

    def get(self, prop: int) -> float: ...

    def release(self) -> None: ...


@dataclass(frozen=True)
class OpenCvOptions:
    """The address's options, parsed and checked (see the module docstring)."""

    threshold: int = 128
    invert: bool = False
    dilation_px: int = 2
    loop: bool = False
    fps: float | None = None
    size: tuple[int, int] | None = None

    @classmethod
    def from_address(cls, address: DeviceAddress, *, camera: bool) -> OpenCvOptions:
        """``ConfigurationError`` naming the address for an unknown, malformed or inapplicable option."""
        opts = address.options
        unknown = sorted(set(opts) - set(OPTIONS))
        if unknown:
            raise ConfigurationError(
                f"{address.text!r}: unknown option {', '.join(unknown)} (known: {', '.join(OPTIONS)})"
            )

        fps = None
        if "fps" in opts:
            try:
                fps = float(opts["fps"])
            except ValueError:
                fps = math.nan
            if not (math.isfinite(fps) and 0 < fps <= 100_000):
                raise ConfigurationError(f"{address.text!r}: fps must be a rate in (0, 100000] Hz")
        size = None
        if "width" in opts or "height" in opts:
            if not ("width" in opts and "height" in opts):
                raise ConfigurationError(f"{address.text!r}: give both width and height, or neither")
            size = (
                address.integer_option("width", 0, 1, 16384),
                address.integer_option("height", 0, 1, 16384),
            )
        loop = bool(address.integer_option("loop", 0, 0, 1))
        if loop and camera:
            raise ConfigurationError(f"{address.text!r}: loop=1 applies to video files, not to cameras")
        return cls(
            threshold=address.integer_option("threshold", 128, 0, 255),
            invert=bool(address.integer_option("invert", 0, 0, 1)),
            dilation_px=address.integer_option("dilation", 2, 0, 255),
            loop=loop,
            fps=fps,
            size=size,
        )


def parse_source(address: DeviceAddress) -> tuple[int | str, bool]:
    """``(what cv2.VideoCapture opens, is a camera)`` for the address's target."""
    target = address.target
    if not target:
        raise ConfigurationError(
            f"{address.text!r}: give a camera index (opencv://0) or a video file (opencv:///path/video.mp4)"
        )
    if target.isdigit():
        return int(target), True
    if target.startswith("/dev/"):
        return target, True
    return os.path.expanduser(target), False


def check_opencv_board(address: DeviceAddress, context: DeviceContext) -> None:
    """The registry's check of ``opencv://`` addresses: the source and the options, opening nothing."""
    _, camera = parse_source(address)
    OpenCvOptions.from_address(address, camera=camera)


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """Hide OpenCV's own warnings while opening: the failure is reported as one error line instead."""
    logging_ = cv2.utils.logging
    previous = logging_.getLogLevel()
    logging_.setLogLevel(logging_.LOG_LEVEL_ERROR)
    try:
        yield
    finally:
        logging_.setLogLevel(previous)


def open_capture(address: DeviceAddress, options: OpenCvOptions) -> Capture:
    """Open the address's camera or file with ``cv2.VideoCapture``; one-line errors naming the address.

    A camera is asked for a one-frame buffer (the newest frame wins) and for the
    options' size and rate.
    """
    source, camera = parse_source(address)
    text = address.text
    if isinstance(source, str):
        pattern = not camera and "%" in source
        where = (os.path.dirname(source) or ".") if pattern else source
        if not os.path.exists(where):
            kind = "camera device" if camera else "directory" if pattern else "file"
            raise DeviceNotFoundError(f"{text}: no such {kind} {where!r}")
        if os.path.isdir(source):
            raise ConfigurationError(f"{text}: {source!r} is a directory, not a video file")
        if not pattern and not os.access(source, os.R_OK | (os.W_OK if camera else 0)):
            hint = " (is the user in the 'video' group?)" if camera else ""
            raise DeviceAccessError(f"{text}: permission denied on {source!r}{hint}")
    with _quiet_opencv():
        capture = cv2.VideoCapture(source)
    if not capture.isOpened():
        capture.release()
        if camera:
            raise DeviceNotFoundError(f"{text}: no camera {source!r} (OpenCV cannot open it)")
        if isinstance(source, str) and "%" in source:
            raise DeviceNotFoundError(f"{text}: no image file matches the sequence {source!r}")
        raise ConfigurationError(f"{text}: {source!r} is not a video OpenCV can decode")
    if camera:
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        if options.size is not None:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, options.size[0])
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, options.size[1])
        if options.fps is not None:
            capture.set(cv2.CAP_PROP_FPS, options.fps)
    return capture


def _grey(frame: np.ndarray) -> np.ndarray:
    """A captured frame (BGR, BGRA or grey, uint8) as one grey channel."""
    if frame.ndim == 2:
        return frame
    if frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY)
    if frame.shape[2] == 3:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    return frame[:, :, 0]


def _target_size(
    text: str, source: tuple[int, int], rig: tuple[int, int] | None
) -> tuple[tuple[int, int], int | None]:
    """``((width, height) features are computed at, cv2 interpolation or None for no resize)``."""
    if rig is None or rig == source:
        return source, None
    (sw, sh), (w, h) = source, rig
    if round(sh * w / sw) != h and round(sw * h / sh) != w:
        raise ConfigurationError(
            f"{text}: the source's frames are {sw}x{sh} px but the rig's intrinsics say {w}x{h}, another"
            " aspect ratio (resizing would distort: give the rig the source's intrinsics, or ask a camera"
            " for another size with width/height)"
        )
    return rig, cv2.INTER_AREA if w * h < sw * sh else cv2.INTER_LINEAR


class _Asked(NamedTuple):
    """The host's requests so far, as one value the loop's thread replaces (no lock on either side)."""

    reacquires: int = 0  # how many reacquire requests
    masks: int = 0  # how many masks
    mask: EpipolarMask | None = None  # the newest mask, None once a later reacquire dropped it


class OpenCvBoard(VisionBoard):
    """An OpenCV camera or video file as a one-window self-windowing vision board (module docstring)."""

    def __init__(
        self,
        name: str,
        address: DeviceAddress,
        *,
        sensor_size: tuple[int, int] | None,
        mode: SelfWindowMode = SelfWindowMode.MODE_2D,
        capture_opener: Callable[[], Capture] | None = None,
    ) -> None:
        """``sensor_size`` is the rig's (width, height) the features are computed at (None: the source's).

        ``mode`` is the self-windowing the emulated chip runs.

        ``capture_opener`` replaces ``open_capture`` (called at ``configure`` and, for a
        looping file, at every rewind).
        """
        super().__init__(name)
        self.address = address
        self.source, self.camera = parse_source(address)
        self.options = OpenCvOptions.from_address(address, camera=self.camera)
        self._sensor_size = sensor_size
        self.mode = mode
        self._open = capture_opener or (lambda: open_capture(address, self.options))
        self._capture: Capture | None = None
        self._capture_lock = threading.Lock()
        self._pending_frame: np.ndarray | None = None  # a file's next frame, read but not yet presented
        self.source_size: tuple[int, int] | None = None
        """(width, height) of the source's frames, known after ``configure``."""
        self.size: tuple[int, int] | None = None
        """(width, height) the features are computed at, known after ``configure``."""
        self.frame_rate: float | None = None
        """A file's playback rate (Hz) after ``configure``; None for a camera (it paces itself)."""
        self._interpolation: int | None = None
        self._emulator: CpvEmulator | None = None
        self._frame_lock = threading.Lock()
        self._latest: tuple[int, float, tuple[WindowFeatures, ...]] | None = None
        self._next_id = 0
        self._run_time = RunTimeAxis()
        self._asked = _Asked()  # replaced by the loop's thread only
        self._applied = _Asked()  # the counts the capture thread has applied (its own)
        self._fault: Callable[[], GazeloopError] | None = None
        self._ended = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False  # for the capture thread: close() gave up waiting for it
        # Each key is written by one thread only: delivered and reacquire_requests by the loop's,
        # the others by the capture thread.
        self._counts = dict.fromkeys(
            (
                "frames",
                "delivered",
                "superseded",
                "reacquisitions",
                "reacquire_requests",
                "mask_updates",
                "late_frames",
                "loops",
                "end_of_file",
                "link_errors",
                "faults",
            ),
            0,
        )

    @property
    def ended(self) -> bool:
        """True once a file (without ``loop=1``) has played to its end: no more frames will come."""
        return self._ended

    # -- lifecycle ----------------------------------------------------------------------------------

    def _configure(self) -> None:
        """Open the source, read its first frame, check its size and rate; see the module docstring."""
        capture = self._open()
        try:
            self._check_source(capture)
        except BaseException:
            capture.release()
            raise
        self._capture = capture

    def _check_source(self, capture: Capture) -> None:
        text = self.address.text
        ok, frame = capture.read()
        if not ok or frame is None:
            if self.camera:
                raise DeviceNotFoundError(f"{text}: the camera opened but delivers no frames")
            raise ConfigurationError(f"{text}: {self.source!r} holds no frame OpenCV can decode")
        if frame.dtype != np.uint8 or frame.ndim not in (2, 3):
            raise ConfigurationError(
                f"{text}: frames of {frame.dtype} with shape {frame.shape} (8-bit images only)"
            )
        height, width = frame.shape[:2]
        self.source_size = (width, height)
        asked = self.options.size
        if asked is not None and asked != self.source_size:
            raise ConfigurationError(
                f"{text}: the source delivers {width}x{height} px, the address asks {asked[0]}x{asked[1]}"
            )
        self.size, self._interpolation = _target_size(text, self.source_size, self._sensor_size)
        if not self.camera:
            fps = self.options.fps or capture.get(cv2.CAP_PROP_FPS)
            if not (math.isfinite(fps) and fps > 0):
                raise ConfigurationError(f"{text}: the file does not state its frame rate: add ?fps=")
            self.frame_rate = fps
            self._pending_frame = frame  # frame 0 of the file; a camera's is stale by activate()
        try:
            opts = self.options
            self._emulator = CpvEmulator(*self.size, opts.threshold, opts.dilation_px, self.mode)
        except ValueError as err:
            raise ConfigurationError(f"{text}: {err}") from None

    def _activate(self) -> None:
        """Start the capture thread (its first frame re-acquires).  A fault already seen is raised."""
        if self._fault is not None:
            raise self._fault()
        if self._thread is not None:  # a capture stuck in its driver at the last deactivate()
            self._thread.join(JOIN_TIMEOUT_S)
            if self._thread.is_alive():
                raise DeviceTimeoutError(f"{self.name}: the last capture is still stuck in the camera driver")
            self._thread = None
        if self._ended:
            return  # the file has played: nothing more to capture
        assert self._emulator is not None
        self._emulator.reacquire()  # as the chip's first frame after START
        self._stop.clear()
        first, self._pending_frame = self._pending_frame, None
        self._thread = threading.Thread(
            target=self._capture_main, args=(first,), name=f"{self.name} capture", daemon=True
        )
        self._thread.start()

    def _deactivate(self) -> None:
        """Stop and join the capture thread."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(JOIN_TIMEOUT_S)
            if thread.is_alive():
                log.warning("%s: the capture thread did not stop within %.1f s", self.name, JOIN_TIMEOUT_S)
            else:
                self._thread = None
        with self._frame_lock:
            if self._latest is not None and self._thread is None:
                self._counts["superseded"] += 1  # never read; the capture thread is gone, so no race
            self._latest = None

    def _close(self) -> None:
        """Release the source (the capture thread was stopped by deactivate)."""
        self._closed = True
        if self._thread is None or not self._thread.is_alive():
            self._release()
        # else the thread, stuck in the driver, releases the source when it returns (_capture_main)

    def _release(self) -> None:
        with self._capture_lock:
            capture, self._capture = self._capture, None
        if capture is not None:
            try:
                capture.release()
            except Exception as err:  # close never raises
                log.debug("%s: release: %s", self.name, err)

    # -- the cycle ----------------------------------------------------------------------------------

    def _read(self, time: float, period: float) -> FeatureFrame | None:
        """The newest frame since the last call, or None; ``LinkBrokenError`` once the camera vanished.

        Never blocks.
        """
        run_offset = self._run_time.offset(time)
        if self._fault is not None:
            raise self._fault()
        with self._frame_lock:
            item, self._latest = self._latest, None
        if item is None:
            return None
        self._counts["delivered"] += 1
        frame_id, stamp, windows = item
        return FeatureFrame(frame_id, stamp - run_offset, windows)

    def _write(self, time: float, period: float, request: BoardRequest) -> None:
        """Hand ``reacquire`` and ``mask`` to the capture thread for its next frame.  Never blocks."""
        if not request.reacquire and request.mask is None:
            return
        reacquires, masks, mask = self._asked
        if request.reacquire:
            self._counts["reacquire_requests"] += 1
            reacquires, mask = reacquires + 1, None  # a reacquire drops the mask sent before it
        if request.mask is not None:
            self._counts["mask_updates"] += 1
            masks, mask = masks + 1, request.mask
        self._asked = _Asked(reacquires, masks, mask)

    def counters(self) -> dict[str, int]:
        """``frames`` (produced), ``delivered`` (returned by ``read``), ``superseded`` (never read),
        ``reacquisitions`` (frames with a full-frame window), ``reacquire_requests``,
        ``mask_updates``, ``refused_masks``, ``late_frames`` (a file's schedule re-anchored),
        ``loops``, ``end_of_file``, ``link_errors`` (the camera vanished), ``faults`` (the capture
        failed otherwise)."""
        refused = self._emulator.refused_masks if self._emulator is not None else 0
        return {**self._counts, "refused_masks": refused}

    # -- the capture thread -------------------------------------------------------------------------

    def _capture_main(self, first: np.ndarray | None) -> None:
        try:
            self._capture_loop(first)
        except Exception as err:  # never a traceback on a thread: the loop's next read raises it
            message = f"{self.address.text}: capture failed: {type(err).__name__}: {err}".splitlines()[0]
            self._counts["faults"] += 1
            self._fault = lambda: DeviceFaultError(self.name, message)
        finally:
            if self._closed:
                self._release()  # close() gave up waiting for this thread: it releases the source

    def _capture_loop(self, frame: np.ndarray | None) -> None:
        period = 1.0 / self.frame_rate if self.frame_rate else None
        start = _time.monotonic()
        index = 0  # frames presented in this activation (a file's schedule)
        failures = 0
        while not self._stop.is_set():
            if frame is None:
                capture = self._capture
                if capture is None:
                    return
                ok, frame = capture.read()
                if not ok or frame is None:
                    frame = None
                    if self.camera:
                        failures += 1
                        if failures >= CAMERA_READ_FAILURES:
                            self._vanished()
                            return
                        self._stop.wait(CAMERA_RETRY_S)
                        continue
                    if not self.options.loop:
                        self._ended = True
                        self._counts["end_of_file"] += 1
                        return
                    frame = self._rewind()
                failures = 0
            if period is not None:
                wait = start + index * period - _time.monotonic()
                if wait > 0:
                    if self._stop.wait(wait):
                        self._pending_frame = frame  # the next activation presents it
                        return
                elif wait < -period:
                    start = _time.monotonic() - index * period  # behind: play on late, skip nothing
                    self._counts["late_frames"] += 1
                index += 1
            stamp = _time.monotonic()
            self._publish(stamp, self._features(frame))
            frame = None

    def _vanished(self) -> None:
        self._counts["link_errors"] += 1
        message = (
            f"{self.name}: camera {self.address.text} stopped delivering frames"
            f" ({CAMERA_READ_FAILURES} failed reads: unplugged?)"
        )
        log.warning("%s", message)
        self._fault = lambda: LinkBrokenError(message)

    def _rewind(self) -> np.ndarray:
        """Reopen the file at its start (more robust than seeking) and return its first frame."""
        with self._capture_lock:
            old, self._capture = self._capture, None
        if old is not None:
            old.release()
        capture = self._open()
        with self._capture_lock:
            self._capture = capture
        ok, frame = capture.read()
        if not ok or frame is None:
            raise RuntimeError("the file gave no frame after rewinding")
        self._counts["loops"] += 1
        assert self._emulator is not None
        self._emulator.reacquire()  # the image jumps back: the self-window cannot follow
        return frame

    def _features(self, frame: np.ndarray) -> tuple[WindowFeatures, ...]:
        """What the chip computes of one frame: grey, resized, thresholded, self-windowed moments."""
        grey = _grey(frame)
        if (grey.shape[1], grey.shape[0]) != self.source_size:
            raise RuntimeError(f"the source changed its frame size to {grey.shape[1]}x{grey.shape[0]}")
        if self._interpolation is not None:
            grey = cv2.resize(grey, self.size, interpolation=self._interpolation)
        if self.options.invert:
            grey = cv2.bitwise_not(grey)
        emulator = self._emulator
        assert emulator is not None
        asked, applied = self._asked, self._applied
        if asked.reacquires != applied.reacquires:
            emulator.reacquire()
        if asked.masks != applied.masks and asked.mask is not None:
            emulator.set_mask(asked.mask)
        self._applied = asked
        features = emulator.process(grey)
        if features.flags & WindowFlags.REACQUIRING:
            self._counts["reacquisitions"] += 1
        return (features,)

    def _publish(self, stamp: float, windows: tuple[WindowFeatures, ...]) -> None:
        item = (self._next_id, stamp, windows)
        self._next_id += 1
        self._counts["frames"] += 1
        with self._frame_lock:
            if self._latest is not None:
                self._counts["superseded"] += 1
            self._latest = item


def open_opencv_board(address: DeviceAddress, context: DeviceContext) -> OpenCvBoard:
    """Registry factory for ``opencv://`` (constructs and checks the options; ``configure()`` opens)."""
    intrinsics = getattr(context, "intrinsics", None)
    size = None if intrinsics is None else (int(intrinsics.width), int(intrinsics.height))
    self_window = getattr(context, "self_window", "2d")
    if self_window not in SELF_WINDOW_MODE_NAMES:
        raise ConfigurationError(f"{address.text}: unknown self-window mode {self_window!r}")
    mode = SELF_WINDOW_MODE_NAMES[self_window]
    return OpenCvBoard(f"opencv board {context.name}", address, sensor_size=size, mode=mode)
