"""The sim:// devices through the registry: addresses, lifecycle, timing, counters, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.errors import ConfigurationError
from drivers.interfaces import GroundTruthSource, PanTiltHead, VisionBoard
from drivers.registry import open_board, open_head
from drivers.types import BoardRequest, HeadSetpoint, WindowFlags
from sim_backends.devices import WORLD_KEY, SimWorld
from sim_backends.settings import NoiseSettings, SimSettings
from tests.sim_contexts import MOCK_INTRINSICS, mock_context

PERIOD = 1e-3


def open_view(view="left", *, seed=0, settings=None, shared=None, start=True):
    shared = {} if shared is None else shared
    board = open_board(f"sim://board/{view}", mock_context(view, seed=seed, settings=settings, shared=shared))
    head = open_head(f"sim://head/{view}", mock_context(view, seed=seed, settings=settings, shared=shared))
    if start:
        for device in (board, head):
            device.configure()
            device.activate()
    return board, head, shared


def centroid(frame):
    m = frame.windows[0].moments
    return m.m10 / m.m00, m.m01 / m.m00


def test_factories_build_the_interfaces_and_share_one_world():
    shared = {}
    board, head, _ = open_view("left", shared=shared, start=False)
    right_board, _, _ = open_view("right", shared=shared, start=False)
    assert isinstance(board, VisionBoard) and isinstance(head, PanTiltHead)
    assert isinstance(board, GroundTruthSource) and isinstance(head, GroundTruthSource)
    world = shared[WORLD_KEY]
    assert isinstance(world, SimWorld)
    assert board.world is head.world is right_board.world is world
    assert board.view is head.view and right_board.view is not board.view
    assert set(world.views) == {"left", "right"}
    assert head.limits == mock_context("left").limits
    assert board.target_truth(0.4) == world.scene.target_truth(0.4)


@pytest.mark.parametrize(
    "address, match",
    [
        ("sim://head/left", "not a sim board address"),
        ("sim://board/", "not a sim board address"),
        ("sim://board/left/extra", "not a sim board address"),
        ("sim://board/left?fps=10", "no options"),
        ("sim://board/right", "names view 'right'"),
    ],
)
def test_bad_board_addresses_are_configuration_errors(address, match):
    with pytest.raises(ConfigurationError, match=match):
        open_board(address, mock_context("left"))


def test_settings_must_be_sim_settings_and_match_the_shared_world():
    with pytest.raises(ConfigurationError, match="SimSettings"):
        open_board("sim://board/left", mock_context("left", settings={"scenario": "static"}))  # type: ignore[arg-type]
    shared = {}
    open_board("sim://board/left", mock_context("left", seed=1, shared=shared))
    with pytest.raises(ConfigurationError, match="seed"):
        open_head("sim://head/left", mock_context("left", seed=2, shared=shared))
    with pytest.raises(ConfigurationError, match=r'^scenario = "nope": unknown scenario'):
        SimSettings(scenario="nope")  # a SimSettings is checked when constructed


def test_target_in_view_at_start_and_frames_arrive_after_the_latency():
    board, head, _ = open_view(settings=SimSettings(noise=NoiseSettings(pixel_flip_prob=0.0)))
    assert board.read(0.0, PERIOD) is None  # frame 0 is exposed at ~0 and readable from ~0.5 ms
    for k in range(1, 50):
        t = k * PERIOD
        frame = board.read(t, PERIOD)
        head.read(t, PERIOD)
        assert frame is not None and frame.frame_id == k - 1
        # exposure at the nominal time +- 3 sigma of jitter, readable latency later
        assert abs(frame.exposure_time - (k - 1) * PERIOD) <= 60e-6
        assert frame.exposure_time + 0.5e-3 <= t
        features = frame.windows[0]
        assert features.moments.m00 > 300
        assert features.flags == (WindowFlags.REACQUIRING if k == 1 else WindowFlags.NONE)
    u, v = centroid(frame)
    # the heads were pointed at the target: it starts (and, the motion being slow, stays) central
    assert abs(u - MOCK_INTRINSICS.cx) < 3 and abs(v - MOCK_INTRINSICS.cy) < 3
    assert board.counters()["delivered"] == 49 and board.counters()["superseded"] == 0


def test_slow_reads_get_the_newest_frame_and_count_the_superseded():
    board, _, _ = open_view()
    board.read(0.0, PERIOD)
    frame = board.read(0.0101, PERIOD)
    assert frame.frame_id == 9  # exposed at ~9 ms, readable at ~9.5 ms; frame 10 not yet
    assert board.counters()["superseded"] == 9
    assert board.read(0.0101, PERIOD) is None  # nothing new


def test_dropped_frames_leave_gaps_and_are_counted():
    board, _, _ = open_view(settings=SimSettings(noise=NoiseSettings(drop_prob=0.3)))
    ids = [f.frame_id for k in range(1, 501) if (f := board.read(k * PERIOD, PERIOD)) is not None]
    counters = board.counters()
    assert counters["dropped"] == pytest.approx(150, abs=40)
    # every readable frame (1..499) was delivered, dropped or superseded
    assert counters["delivered"] == len(ids)
    assert counters["delivered"] + counters["dropped"] + counters["superseded"] == 499
    # streaming started at the first read (1 ms): frames 1..500 ran, 500 is not readable yet
    assert counters["frames"] == 500
    assert len(ids) < ids[-1] + 1 and ids == sorted(ids)


def run(seed: int, cycles: int = 60, settings: SimSettings | None = None):
    """A fixed call sequence with a crude gaze loop; returns every frame and image."""
    board, head, _ = open_view(seed=seed, settings=settings)
    frames, images = [], []
    for k in range(cycles):
        t = k * PERIOD
        frame = board.read(t, PERIOD)
        state = head.read(t, PERIOD)
        frames.append(frame)
        images.append(board.last_image.copy() if board.last_image is not None else None)
        head.write(t, PERIOD, HeadSetpoint(state.pan.position + 0.001, state.tilt.position))
        board.write(t, PERIOD, BoardRequest(reacquire=k == 30))
    return frames, images


def test_same_seed_and_calls_give_bit_identical_frames():
    settings = SimSettings(scenario="random_walk", noise=NoiseSettings(pixel_flip_prob=1e-3, drop_prob=0.05))
    a_frames, a_images = run(11, settings=settings)
    b_frames, b_images = run(11, settings=settings)
    c_frames, _ = run(12, settings=settings)
    assert a_frames == b_frames
    assert all(
        (x is None and y is None) or np.array_equal(x, y) for x, y in zip(a_images, b_images, strict=True)
    )
    assert a_frames != c_frames
    # the reacquire request at 30 ms acts on the first frame exposed after it
    flagged = [f.frame_id for f in a_frames if f is not None and f.windows[0].flags & WindowFlags.REACQUIRING]
    assert flagged[0] == 0 and flagged[1:] in ([30], [31])
    first_after = next(f for f in a_frames if f is not None and f.frame_id == flagged[1])
    assert first_after.exposure_time > 0.030


def test_board_sees_through_its_heads_pose():
    """Panning right (positive pan) moves the target left in the image, by f * tan(angle)."""
    static = SimSettings(scenario="static", noise=NoiseSettings(pixel_flip_prob=0.0, exposure_jitter_s=0.0))
    board, head, _ = open_view(settings=static)
    board.read(0.0, PERIOD)
    start = head.read(0.0, PERIOD)
    u0, _ = centroid(board.read(PERIOD, PERIOD))
    head.write(PERIOD, PERIOD, HeadSetpoint(start.pan.position + 0.01, start.tilt.position))
    for k in range(2, 200):
        frame = board.read(k * PERIOD, PERIOD)
        state = head.read(k * PERIOD, PERIOD)
    assert state.pan.position == pytest.approx(start.pan.position + 0.01, abs=1e-5)
    u1, _ = centroid(frame)
    assert u1 - u0 == pytest.approx(-MOCK_INTRINSICS.fx * math.tan(0.01), abs=0.3)


def test_two_heads_track_the_moving_target_in_closed_loop():
    """End to end: a proportional gaze loop on each view keeps the circling target centred."""
    shared = {}
    views = {name: open_view(name, shared=shared)[:2] for name in ("left", "right")}
    setpoints = {
        name: (head.read(0.0, PERIOD).pan.position, head.read(0.0, PERIOD).tilt.position)
        for name, (_, head) in views.items()
    }
    gain = 60.0  # 1/s
    errors = []
    for k in range(2000):
        t = k * PERIOD
        for name, (board, head) in views.items():
            frame = board.read(t, PERIOD)
            head.read(t, PERIOD)
            pan, tilt = setpoints[name]
            if frame is not None:
                assert not frame.windows[0].flags & WindowFlags.LOST, (name, k)
                u, v = centroid(frame)
                eu = math.atan((u - MOCK_INTRINSICS.cx) / MOCK_INTRINSICS.fx)
                ev = math.atan((v - MOCK_INTRINSICS.cy) / MOCK_INTRINSICS.fy)
                pan, tilt = pan + gain * eu * PERIOD, tilt + gain * ev * PERIOD
                errors.append(math.hypot(u - MOCK_INTRINSICS.cx, v - MOCK_INTRINSICS.cy))
            setpoints[name] = (pan, tilt)
            head.write(t, PERIOD, HeadSetpoint(pan, tilt))
    assert max(errors[-200:]) < 3.0  # px


def test_world_never_rewinds():
    _, head, shared = open_view()
    head.read(0.5, PERIOD)
    world = shared[WORLD_KEY]
    assert world.time == 0.5
    head.read(0.45, PERIOD)  # an older time within the history: answered, the physics is not rewound
    assert world.time == 0.5
    with pytest.raises(ValueError, match="history"):
        head.read(0.2, PERIOD)


def test_fast_ray_basis_equals_the_drivers_geometry_pose():
    from drivers.ellipsoid_image import ray_basis

    _, head, _ = open_view("right")
    head.write(0.0, PERIOD, HeadSetpoint(0.3, -0.2))
    head.read(0.02, PERIOD)
    view = head.view
    for t in (0.0, 0.0031, 0.0117, 0.02):
        expected = ray_basis(MOCK_INTRINSICS.inverse_matrix(), view.camera_pose_at(t))
        assert np.allclose(view.ray_basis_at(t), expected, rtol=0, atol=1e-12)
