"""The opencv:// software vision board against real video files written here with cv2.VideoWriter.

The videos are MJPG .avi (it writes and reads back in opencv-python-headless; lossy, so the
references decode the same file with a separate ``cv2.VideoCapture``).  A bright ellipse
moves one pixel per frame (within the 2 px self-window); a bright square that appears
later, far from it, must stay outside the self-window until the host re-acquires.  Camera
behaviour that needs no camera (a vanishing one, a failing one) uses a stand-in capture;
a real camera is tried only when one is present.  Waiting is by bounded polls.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.errors import (
    ConfigurationError,
    DeviceAccessError,
    DeviceFaultError,
    DeviceNotFoundError,
    LinkBrokenError,
)
from drivers.geometry import CameraIntrinsics, HeadMount, Pose
from drivers.opencv_board import OpenCvBoard, OpenCvOptions, open_capture
from drivers.registry import DeviceContext, open_board, parse_address
from drivers.types import AxisLimits, BoardRequest, EpipolarMask, FeatureFrame, WindowFlags

pytestmark = pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")

LIMITS = AxisLimits(-1.0, 1.0, 1.0, 1.0)
RUN_BASE = time.monotonic() - 1000.0  # the run's clock in these tests: monotonic time minus this
FPS = 100.0
SQUARE = (100, 100, 116, 116)  # x0, y0, x1, y1 of the late distractor, far from the ellipse's path
SQUARE_FROM = 12  # the first frame showing it


def _context(width: int = 128, height: int = 128, self_window: str = "2d") -> DeviceContext:
    intrinsics = CameraIntrinsics(200.0, 200.0, (width - 1) / 2, (height - 1) / 2, width=width, height=height)
    mount = HeadMount(Pose.identity(), Pose.identity())
    context = DeviceContext("left", intrinsics, mount, (LIMITS, LIMITS), 1e-3, 0)
    return dataclasses.replace(context, self_window=self_window)


def _centre(i: int) -> tuple[int, int]:
    """The ellipse's centre in frame i: a triangle wave along u, one pixel per frame."""
    k = i % 80
    return (30 + (k if k < 40 else 80 - k), 60)


def _frame(i: int, size: tuple[int, int] = (128, 128), scale: int = 1, square: bool = True) -> np.ndarray:
    img = np.zeros((size[1], size[0]), np.uint8)
    u, v = _centre(i)
    cv2.ellipse(img, (u * scale, v * scale), (12 * scale, 6 * scale), 20, 0, 360, 255, -1)
    if square and i >= SQUARE_FROM:
        x0, y0, x1, y1 = SQUARE
        img[y0 * scale : y1 * scale, x0 * scale : x1 * scale] = 255
    return img


def _write(path: Path, frames: list[np.ndarray], fps: float = FPS) -> str:
    height, width = frames[0].shape
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    assert writer.isOpened(), "MJPG .avi cannot be written here"
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    writer.release()
    return str(path)


def _decoded_binary(path: str, threshold: int = 128) -> list[np.ndarray]:
    """The file's frames as the board's reference sees them: decoded, grey, ``>= threshold`` as 0/1."""
    capture = cv2.VideoCapture(path)
    out = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        out.append((cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) >= threshold).astype(np.uint8))
    capture.release()
    return out


def _moments(binary: np.ndarray) -> tuple[int, ...]:
    m = cv2.moments(binary, binaryImage=True)
    values = tuple(m[k] for k in ("m00", "m10", "m01", "m20", "m11", "m02"))
    assert all(float(x).is_integer() for x in values)
    return tuple(int(x) for x in values)


def _without_square(binary: np.ndarray) -> np.ndarray:
    out = binary.copy()
    x0, y0, x1, y1 = SQUARE
    out[y0 - 3 : y1 + 3, x0 - 3 : x1 + 3] = 0
    return out


def _now() -> float:
    return time.monotonic() - RUN_BASE


@pytest.fixture(autouse=True)
def _no_capture_thread_left() -> Iterator[None]:
    yield
    left = [t.name for t in threading.enumerate() if t.name.endswith(" capture") and t.is_alive()]
    assert not left, f"capture threads still running: {left}"


@contextmanager
def _running(address: str, context: DeviceContext | None = None) -> Iterator[OpenCvBoard]:
    board = open_board(address, context or _context())
    assert isinstance(board, OpenCvBoard)
    try:
        board.configure()
        board.activate()
        yield board
    finally:
        board.close()


def _collect(
    board: OpenCvBoard, done: Callable[[list[FeatureFrame]], bool] | None = None, timeout: float = 10.0
) -> list[FeatureFrame]:
    """Read as a loop would until ``done(frames)`` after a frame, or (None) the end of the file.

    Frame ids and exposure times must increase, and no frame is exposed after its read.
    """
    frames: list[FeatureFrame] = []
    deadline = time.monotonic() + timeout
    while True:
        if time.monotonic() > deadline:
            pytest.fail(f"gave up after {timeout} s with {len(frames)} frames; {board.counters()}")
        ended = board.ended  # set after the last frame is published: an empty read after it is the end
        now = _now()
        frame = board.read(now, 1e-3)
        if frame is None:
            if done is None and ended:
                return frames
            time.sleep(5e-4)
            continue
        assert frame.exposure_time <= now + 1e-3
        if frames:
            assert frame.frame_id > frames[-1].frame_id
            assert frame.exposure_time > frames[-1].exposure_time
        frames.append(frame)
        if done is not None and done(frames):
            return frames


@pytest.fixture(scope="module")
def square_video(tmp_path_factory: pytest.TempPathFactory) -> str:
    return _write(tmp_path_factory.mktemp("video") / "ellipse.avi", [_frame(i) for i in range(40)])


# -- moments, centroid, end of file -----------------------------------------------------------------


def test_moments_equal_cv2_moments_of_the_thresholded_frame_within_the_self_window(square_video: str) -> None:
    reference = _decoded_binary(square_video)
    with _running(f"opencv://{square_video}") as board:
        assert (board.size, board.source_size, board.frame_rate) == ((128, 128), (128, 128), FPS)
        frames = _collect(board)
        counts = board.counters()
    assert counts["frames"] == 40 and counts["end_of_file"] == 1
    assert counts["delivered"] + counts["superseded"] == 40 and counts["delivered"] == len(frames) >= 5
    assert frames[-1].frame_id == 39  # the last frame waits to be read: nothing supersedes it
    for frame in frames:
        (window,) = frame.windows
        binary = reference[frame.frame_id]
        # frame 0 re-acquires the whole frame; the square appears later, outside the self-window
        windowed = binary if frame.frame_id < SQUARE_FROM else _without_square(binary)
        assert tuple(window.moments) == _moments(windowed), frame.frame_id
        assert window.flags == (WindowFlags.REACQUIRING if frame.frame_id == 0 else WindowFlags.NONE)
        m = window.moments
        u, v = _centre(frame.frame_id)
        assert abs(m.m10 / m.m00 - u) < 0.5 and abs(m.m01 / m.m00 - v) < 0.5
    assert any(f.frame_id >= SQUARE_FROM for f in frames)


def test_a_file_plays_at_its_frame_rate_or_the_one_asked(square_video: str) -> None:
    for query, rate in (("", FPS), ("?fps=250", 250.0)):
        with _running(f"opencv://{square_video}{query}") as board:
            assert board.frame_rate == rate
            frames = _collect(board, lambda f: len(f) >= 2 and f[-1].frame_id >= 15)
        first, last = frames[0], frames[-1]
        # frame n is never presented before n / rate after the first (a lower bound: no timing limit)
        assert last.exposure_time - first.exposure_time >= (last.frame_id - first.frame_id) / rate - 2e-3


def test_reacquire_takes_in_what_the_self_window_kept_out(tmp_path: Path) -> None:
    path = _write(tmp_path / "long.avi", [_frame(i) for i in range(300)])
    reference = _decoded_binary(path)
    with _running(f"opencv://{path}") as board:
        before = _collect(board, lambda f: bool(f) and f[-1].frame_id >= SQUARE_FROM + 3)
        board.write(_now(), 1e-3, BoardRequest(reacquire=True))
        after = _collect(board, lambda f: board.counters()["reacquisitions"] == 2 and len(f) >= 5)
        assert board.counters()["reacquire_requests"] == 1
    for frame in before:
        windowed = reference[frame.frame_id]
        if frame.frame_id >= SQUARE_FROM:
            windowed = _without_square(windowed)
        assert tuple(frame.windows[0].moments) == _moments(windowed)
    # after the request: windowed frames until the re-acquisition, the square in every one from then on
    kinds = []
    for frame in after:
        full = _moments(reference[frame.frame_id])
        moments = tuple(frame.windows[0].moments)
        assert moments in (full, _moments(_without_square(reference[frame.frame_id])))
        kinds.append(moments == full)
    assert kinds[-1] and kinds == sorted(kinds)


def test_loop_rewinds_and_reacquires(tmp_path: Path) -> None:
    path = _write(tmp_path / "short.avi", [_frame(i, square=False) for i in range(10)])
    reference = _decoded_binary(path)
    with _running(f"opencv://{path}?loop=1&fps=200") as board:
        frames = _collect(board, lambda f: bool(f) and f[-1].frame_id >= 25)
        assert board.counters()["loops"] >= 2 and not board.ended
    for frame in frames:
        (window,) = frame.windows
        assert tuple(window.moments) == _moments(reference[frame.frame_id % 10])
        assert bool(window.flags & WindowFlags.REACQUIRING) == (frame.frame_id % 10 == 0)


def test_deactivate_stops_and_activate_resumes_with_a_reacquisition(square_video: str) -> None:
    with _running(f"opencv://{square_video}") as board:
        first = _collect(board, lambda f: bool(f) and f[-1].frame_id >= 5)
        board.deactivate()
        board.activate()
        rest = _collect(board)
        counts = board.counters()
    assert rest[0].frame_id > first[-1].frame_id
    assert counts["reacquisitions"] == 2 and counts["frames"] == 40 and counts["end_of_file"] == 1


def test_a_source_of_the_same_aspect_ratio_is_resized_to_the_rig(tmp_path: Path) -> None:
    path = _write(tmp_path / "big.avi", [_frame(i, (256, 256), scale=2, square=False) for i in range(6)])
    with _running(f"opencv://{path}") as board:
        assert (board.size, board.source_size) == ((128, 128), (256, 256))
        frames = _collect(board)
    for frame in frames:
        m = frame.windows[0].moments
        u, v = _centre(frame.frame_id)
        # source pixel centre 2u + 0.5 (the drawn centre is at 2u) maps to u: half a pixel at most
        assert abs(m.m10 / m.m00 - (u - 0.25)) < 0.5 and abs(m.m01 / m.m00 - (v - 0.25)) < 0.5
        assert 0.8 < m.m00 / (np.pi * 12 * 6) < 1.2


def test_another_aspect_ratio_is_refused(tmp_path: Path) -> None:
    path = _write(tmp_path / "wide.avi", [np.zeros((120, 160), np.uint8)] * 3)
    with _running(f"opencv://{path}", _context(128, 96)) as board:
        assert (board.size, board.source_size) == ((128, 96), (160, 120))
    board = open_board(f"opencv://{path}", _context(128, 128))
    with pytest.raises(ConfigurationError, match=r"160x120 px but the rig's intrinsics say 128x128"):
        board.configure()
    board.close()


def test_image_sequence_with_invert_finds_a_dark_target(tmp_path: Path) -> None:
    for i in range(4):
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), 255 - _frame(i, square=False))
    with _running(f"opencv://{tmp_path}/frame_%03d.png?invert=1&threshold=100&fps=100") as board:
        frames = _collect(board)
        assert board.counters()["frames"] == 4
    for frame in frames:
        drawn = _frame(frame.frame_id, square=False)
        assert tuple(frame.windows[0].moments) == _moments((drawn >= 100).astype(np.uint8))


# -- self-window modes --------------------------------------------------------------------------------

# Lines through an epipole far left of the image, 0.5 px/px either way: their wedge holds the whole image.
WIDE = EpipolarMask((-1000.0, 64.0), (0.5, -1.0, 564.0), (-0.5, -1.0, -436.0), 2)
MISSES = EpipolarMask((-1000.0, 64.0), (0.5, -1.0, 0.0), (-0.5, -1.0, -436.0), 2)


def test_mode_none_keeps_every_target_pixel(square_video: str) -> None:
    reference = _decoded_binary(square_video)
    with _running(f"opencv://{square_video}", _context(self_window="none")) as board:
        frames = _collect(board)
    for frame in frames:
        assert tuple(frame.windows[0].moments) == _moments(reference[frame.frame_id])
        assert frame.windows[0].flags == WindowFlags.NONE


def test_3d_mode_applies_masks_and_reports_frontier_points(tmp_path: Path) -> None:
    path = _write(tmp_path / "long.avi", [_frame(i, square=False) for i in range(300)])
    reference = _decoded_binary(path)
    with _running(f"opencv://{path}", _context(self_window="3d")) as board:
        _collect(board, lambda f: len(f) >= 2)
        board.write(_now(), 1e-3, BoardRequest(mask=MISSES))
        refused = _collect(board, lambda f: board.counters()["refused_masks"] == 1)
        board.write(_now(), 1e-3, BoardRequest(mask=WIDE))
        frames = _collect(board, lambda f: bool(f[-1].windows[0].flags & WindowFlags.MASKED))
        assert board.counters()["mask_updates"] == 2
    assert not any(f.windows[0].flags & WindowFlags.MASKED for f in refused)  # the refused mask never applied
    masked = frames[-1].windows[0]
    assert tuple(masked.moments) == _moments(reference[frames[-1].frame_id])  # the wide wedge cuts nothing
    assert masked.frontier is not None


def test_2d_mode_refuses_masks(square_video: str) -> None:
    with _running(f"opencv://{square_video}") as board:
        _collect(board, lambda f: len(f) >= 1)
        board.write(_now(), 1e-3, BoardRequest(mask=WIDE))
        frames = _collect(board, lambda f: board.counters()["refused_masks"] == 1 and len(f) >= 1)
    assert not any(f.windows[0].flags & WindowFlags.MASKED for f in frames)


# -- cameras ------------------------------------------------------------------------------------------


class StandInCamera:
    """A ``Capture`` that delivers the given frames, then fails every read (an unplugged camera)."""

    def __init__(self, frames: list[np.ndarray]) -> None:
        self.frames = list(frames)
        self.reads = 0
        self.released = False

    def read(self) -> tuple[bool, np.ndarray | None]:
        self.reads += 1
        if self.frames:
            return True, cv2.cvtColor(self.frames.pop(0), cv2.COLOR_GRAY2BGR)
        return False, None

    def get(self, prop: int) -> float:
        return -1.0

    def release(self) -> None:
        self.released = True


def _stand_in_board(camera: StandInCamera) -> OpenCvBoard:
    address = parse_address("opencv://0")
    return OpenCvBoard("stand-in", address, sensor_size=(128, 128), capture_opener=lambda: camera)


def test_a_camera_that_vanishes_raises_link_broken_on_the_next_read() -> None:
    camera = StandInCamera([_frame(i) for i in range(6)])
    board = _stand_in_board(camera)
    try:
        board.configure()
        assert board.frame_rate is None  # a camera paces itself
        board.activate()
        deadline = time.monotonic() + 10.0
        while board.counters()["link_errors"] == 0:
            assert time.monotonic() < deadline, board.counters()
            time.sleep(1e-3)
        for _ in range(2):  # and on every read after
            with pytest.raises(LinkBrokenError, match=r"^stand-in: camera opencv://0 stopped delivering"):
                board.read(_now(), 1e-3)
        counts = board.counters()
        assert counts["frames"] == 5 and counts["link_errors"] == 1  # frame 0 was configure's
    finally:
        board.close()
    board.close()
    assert camera.released


def test_a_failing_capture_is_a_counted_fault_not_a_traceback() -> None:
    camera = StandInCamera([_frame(0), _frame(1), np.zeros((64, 64), np.uint8)])
    board = _stand_in_board(camera)
    try:
        board.configure()
        board.activate()
        deadline = time.monotonic() + 10.0
        while board.counters()["faults"] == 0:
            assert time.monotonic() < deadline, board.counters()
            time.sleep(1e-3)
        with pytest.raises(DeviceFaultError, match=r"opencv://0: capture failed: .* frame size to 64x64"):
            board.read(_now(), 1e-3)
    finally:
        board.close()


def test_a_camera_without_frames_is_not_found() -> None:
    board = _stand_in_board(StandInCamera([]))
    with pytest.raises(DeviceNotFoundError, match="opencv://0: the camera opened but delivers no frames"):
        board.configure()
    board.close()


def test_a_real_camera_delivers_frames() -> None:
    address = parse_address("opencv://0")
    board = OpenCvBoard("camera 0", address, sensor_size=None)
    try:
        board.configure()
    except DeviceNotFoundError as err:
        board.close()
        pytest.skip(f"no camera on this machine: {err}")
    try:
        board.activate()
        frames = _collect(board, lambda f: len(f) >= 3)
        assert all(len(f.windows) == 1 for f in frames)
    finally:
        board.close()


# -- addresses and lifecycle --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("address", "match"),
    [
        ("opencv://", "give a camera index"),
        ("opencv://0?loop=1", "loop=1 applies to video files"),
        ("opencv:///v.avi?threshold=300", r"threshold=300 is outside 0\.\.255"),
        ("opencv:///v.avi?invert=yes", "invert must be an integer"),
        ("opencv:///v.avi?fps=0", "fps must be a rate"),
        ("opencv:///v.avi?fps=fast", "fps must be a rate"),
        ("opencv:///v.avi?width=640", "both width and height"),
        ("opencv:///v.avi?treshold=1", "unknown option treshold"),
    ],
)
def test_malformed_addresses_fail_at_open(address: str, match: str) -> None:
    with pytest.raises(ConfigurationError, match=match) as info:
        open_board(address, _context())
    assert address in str(info.value) and "\n" not in str(info.value)


def _bad_sources(tmp: Path, video: str) -> list[tuple[str, type[Exception], str]]:
    (tmp / "garbage.mp4").write_bytes(np.random.default_rng(1).integers(0, 256, 20000, np.uint8).tobytes())
    (tmp / "data.json").write_text('{"a": 1}\n')
    (tmp / "dir.avi").mkdir(exist_ok=True)
    return [
        (f"opencv://{tmp}/missing.avi", DeviceNotFoundError, "no such file"),
        (f"opencv://{tmp}/nodir/frame_%03d.png", DeviceNotFoundError, "no such directory"),
        (f"opencv://{tmp}/none_%03d.png", DeviceNotFoundError, "no image file matches the sequence"),
        (f"opencv://{tmp}/dir.avi", ConfigurationError, "is a directory"),
        (f"opencv://{tmp}/garbage.mp4", ConfigurationError, "is not a video OpenCV can decode"),
        (f"opencv://{tmp}/data.json", ConfigurationError, "is not a video OpenCV can decode"),
        (f"opencv://{video}?width=64&height=64", ConfigurationError, "delivers 128x128 px, the address asks"),
        ("opencv://97", DeviceNotFoundError, "no camera 97"),
        ("opencv:///dev/video97", DeviceNotFoundError, "no such camera device"),
    ]


def test_unopenable_sources_fail_configure_with_one_line(tmp_path: Path, square_video: str) -> None:
    for address, error, match in _bad_sources(tmp_path, square_video):
        board = open_board(address, _context())
        with pytest.raises(error, match=match) as info:
            board.configure()
        board.close()
        assert address in str(info.value) and "\n" not in str(info.value), info.value


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file: no permission error to see")
def test_an_unreadable_file_is_an_access_error(tmp_path: Path, square_video: str) -> None:
    path = tmp_path / "locked.avi"
    path.write_bytes(Path(square_video).read_bytes())
    path.chmod(0)
    with pytest.raises(DeviceAccessError, match="permission denied"):
        open_capture(parse_address(f"opencv://{path}"), OpenCvOptions())


def test_a_rig_with_an_opencv_board_refuses_the_virtual_clock() -> None:
    """A camera paces itself: a virtual clock would outrun it, so the run is refused up front."""
    from dataclasses import replace

    from runtime.config import mock_rig

    rig = mock_rig()
    left, right = rig.view
    with pytest.raises(
        ConfigurationError, match=r'^view\[0\]\.board = "opencv://0": .*run this rig with --clock realtime$'
    ):
        replace(rig, view=(replace(left, board="opencv://0"), right))
