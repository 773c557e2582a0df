"""The hand-packed CDR of a recording is byte for byte what rosbags serialises, and decodes back."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.types import (
    AxisState,
    BoardRequest,
    EpipolarMask,
    FeatureFrame,
    HeadState,
    Moments,
    TargetTruth,
    WindowFeatures,
    WindowFlags,
)
from runtime.recording import cdr
from runtime.recording.schemas import typestore

STORE = typestore()
T = STORE.types
FRAME_IDS = ("", "r", "rig", "left_camera", "a_much_longer_frame_id")


def _header(seconds: float, frame_id: str):
    sec, nanosec = cdr.stamp(seconds)
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id
    )


def _rosbags(typename: str, **fields) -> bytes:
    return bytes(STORE.serialize_cdr(T[typename](**fields), typename))


def _window(w: WindowFeatures):
    f = w.frontier or (-1, -1, -1, -1)
    m = w.moments
    return T["gazeloop_msgs/msg/Window"](
        m00=m.m00, m10=m.m10, m01=m.m01, m20=m.m20, m11=m.m11, m02=m.m02, flags=int(w.flags),
        has_frontier=w.frontier is not None, f_max_u=f[0], f_max_v=f[1], f_min_u=f[2], f_min_v=f[3],
    )  # fmt: skip


windows = st.builds(
    WindowFeatures,
    st.builds(Moments, *[st.integers(-(2**63), 2**63 - 1)] * 6),
    st.sampled_from(list(WindowFlags)),
    st.none() | st.tuples(*[st.integers(-1, 127)] * 4),
)
frames = st.none() | st.builds(
    FeatureFrame,
    st.integers(0, 2**40),
    st.floats(-1e3, 1e6),
    st.tuples() | st.lists(windows, max_size=4).map(tuple),
)


@given(frame=frames, frame_id=st.sampled_from(FRAME_IDS), cycle=st.integers(0, 2**40))
def test_feature_frames(frame: FeatureFrame | None, frame_id: str, cycle: int) -> None:
    mine = cdr.FeatureFrameEncoder(frame_id).encode(1.5, cycle, frame)
    reference = _rosbags(
        "gazeloop_msgs/msg/FeatureFrame",
        header=_header(1.5, frame_id),
        cycle=cycle,
        present=frame is not None,
        frame_id=0 if frame is None else frame.frame_id,
        exposure_time=0.0 if frame is None else frame.exposure_time,
        windows=[] if frame is None else [_window(w) for w in frame.windows],
    )
    assert mine == reference
    assert cdr.decode_feature_frame(mine) == (cycle, frame)


@pytest.mark.parametrize("frame_id", FRAME_IDS)
@pytest.mark.parametrize("fault", [None, "", "x", "overcurrent on the pan axis"])
def test_head_states(frame_id: str, fault: str | None) -> None:
    state = HeadState(0.25, AxisState(0.1, -0.2), AxisState(0.3, 0.4), fault)
    mine = cdr.HeadStateEncoder(frame_id).encode(2.0, 5, state)
    assert mine == _rosbags(
        "gazeloop_msgs/msg/HeadState", header=_header(2.0, frame_id), cycle=5, stamp=0.25,
        pan_position=0.1, pan_velocity=-0.2, tilt_position=0.3, tilt_velocity=0.4,
        has_fault=fault is not None, fault=fault or "",
    )  # fmt: skip
    assert cdr.decode_head_state(mine) == (5, state)


@pytest.mark.parametrize("frame_id", FRAME_IDS)
@pytest.mark.parametrize(
    "request_",
    [
        BoardRequest(),
        BoardRequest(True),
        BoardRequest(False, EpipolarMask((1.0, 2.0), (3.0, 4.0, 5.0), (6.0, 7.0, 8.0), 2)),
    ],
)
def test_board_requests(frame_id: str, request_: BoardRequest) -> None:
    mask = request_.mask
    assert cdr.BoardRequestEncoder(frame_id).encode(0.5, 9, request_) == _rosbags(
        "gazeloop_msgs/msg/BoardRequest", header=_header(0.5, frame_id), cycle=9,
        reacquire=request_.reacquire, has_mask=mask is not None,
        epipole=np.array(mask.epipole if mask else (0.0, 0.0)),
        line1=np.array(mask.line1 if mask else (0.0,) * 3),
        line2=np.array(mask.line2 if mask else (0.0,) * 3),
        dilation_px=mask.dilation_px if mask else 0,
    )  # fmt: skip


@pytest.mark.parametrize("frame_id", FRAME_IDS)
@pytest.mark.parametrize("names", [["left_pan", "left_tilt", "right_pan", "right_tilt"], ["a", "bb", "ccc"]])
def test_joint_states(frame_id: str, names: list[str]) -> None:
    encoder = cdr.JointStateEncoder(frame_id, names)
    positions = [0.1 * i for i in range(len(names))]
    for velocities in ((), [1.0 + i for i in range(len(names))]):
        assert encoder.encode(3.0, positions, velocities) == _rosbags(
            "sensor_msgs/msg/JointState", header=_header(3.0, frame_id), name=names,
            position=np.array(positions),
            velocity=np.array(velocities, dtype=float), effort=np.array([], dtype=float),
        )  # fmt: skip


@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_estimates_truth_and_timing(frame_id: str) -> None:
    estimate = (0.25, 0.1, 0.2, 0.8, 1e-4, 0.1, 0.05, 0.0, 0.6, 0.8)
    filtered, centroids = (0.0, 0.0, 1.0, 0.1, 0.05), (60.0, 61.0, 62.0, 63.0)
    covariance = (0.2, 0.1, 0.2, 0.8, *[1e-6 * i for i in range(9)])
    for cov in (None, covariance):
        mine = cdr.TargetEstimateEncoder(frame_id).encode(12, estimate, filtered, 7, centroids, cov)
        c = cov or (0.0,) * 13
        assert mine == _rosbags(
            "gazeloop_msgs/msg/TargetEstimate", header=_header(0.25, frame_id), cycle=12, time=0.25,
            position=np.array(estimate[1:4]), ray_gap=1e-4, semi_axes=np.array(estimate[5:7]),
            axis_cam1=np.array(estimate[7:10]), filtered_axis=np.array(filtered[0:3]),
            filtered_semi_axes=np.array(filtered[3:5]), filtered_samples=7, centroids_px=np.array(centroids),
            has_covariance=cov is not None, covariance_time=c[0], covariance_position=np.array(c[1:4]),
            position_covariance=np.array(c[4:13]),
        )  # fmt: skip
        assert cdr.decode_target_estimate(mine) == (12, estimate)
    truth = TargetTruth((1.0, 2.0, 3.0), (0.0, 0.0, 1.0), (0.1, 0.05))
    mine = cdr.TargetTruthEncoder(frame_id).encode(0.5, truth)
    assert mine == _rosbags(
        "gazeloop_msgs/msg/TargetTruth", header=_header(0.5, frame_id), time=0.5,
        position=np.array(truth.position),
        axis=np.array(truth.axis), semi_axes=np.array(truth.semi_axes),
    )  # fmt: skip
    assert cdr.decode_target_truth(mine) == (0.5, truth)
    mine = cdr.CycleTimingEncoder(frame_id).encode(0.5, 9, -1, 2, 3, True)
    assert mine == _rosbags(
        "gazeloop_msgs/msg/CycleTiming", header=_header(0.5, frame_id), cycle=9, lateness_ns=-1, compute_ns=2,
        cycle_ns=3, missed_deadline=True,
    )  # fmt: skip
    assert cdr.decode_cycle_timing(mine) == (9, -1, 2, 3, True)


@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.6, 0.8), (0.36, 0.48, 0.8)])
def test_poses_point_x_along_the_axis(axis: tuple[float, float, float]) -> None:
    mine = cdr.PoseEncoder("rig", covariance=False).encode(1.0, (0.1, 0.2, 0.3), axis)
    pose = STORE.deserialize_cdr(mine, "geometry_msgs/msg/PoseStamped").pose
    assert (
        bytes(
            STORE.serialize_cdr(
                STORE.deserialize_cdr(mine, "geometry_msgs/msg/PoseStamped"), "geometry_msgs/msg/PoseStamped"
            )
        )
        == mine
    )
    q = pose.orientation
    # x rotated by q: the first column of its rotation matrix
    x = (1 - 2 * (q.y**2 + q.z**2), 2 * (q.x * q.y + q.w * q.z), 2 * (q.x * q.z - q.w * q.y))
    assert all(math.isclose(a, b, abs_tol=1e-12) for a, b in zip(x, axis, strict=True))
    cov = [float(i) for i in range(9)]
    with_cov = cdr.PoseEncoder("rig", covariance=True).encode(1.0, (0.1, 0.2, 0.3), axis, cov)
    message = STORE.deserialize_cdr(with_cov, "geometry_msgs/msg/PoseWithCovarianceStamped")
    matrix = np.asarray(message.pose.covariance).reshape(6, 6)
    assert matrix[:3, :3].ravel().tolist() == cov and matrix[3, 3] == matrix[5, 5] == 1e6


def test_stamps_round_to_the_nanosecond_and_carry_into_seconds() -> None:
    assert cdr.stamp(1.5) == (1, 500_000_000)
    assert cdr.stamp(0.9999999999) == (1, 0)
    assert cdr.stamp(-0.25) == (-1, 750_000_000)
