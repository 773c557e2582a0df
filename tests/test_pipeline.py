"""The tracking task's glue: encoder interpolation, pairing of views, faults, re-acquisition."""

from __future__ import annotations

import json
from collections import deque
from dataclasses import replace as with_

import pytest

from drivers import registry
from drivers.errors import DeviceFaultError
from drivers.registry import DeviceAddress, DeviceContext
from drivers.types import AxisState, FeatureFrame, HeadState, Moments, WindowFeatures, WindowFlags
from runtime.cli import main
from runtime.config import mock_rig
from runtime.pipeline import NO_ESTIMATE_CAUSES, TrackingTask, interpolate_head
from runtime.scheduler import Cycle
from runtime.session import RunOptions, run_rig
from runtime.tracking.gate import REJECTIONS
from sim_backends.devices import SimHead, open_sim_head


def _head(t: float, pan: float, tilt: float = 0.0, fault: str | None = None) -> HeadState:
    return HeadState(t, AxisState(pan, 0.0), AxisState(tilt, 0.0), fault)


def test_interpolation_between_samples_and_at_the_ends() -> None:
    history = deque([_head(0.000, 0.0), _head(0.001, 0.1), _head(0.002, 0.3)])
    assert interpolate_head(history, 0.0005)[0] == pytest.approx(0.05)
    assert interpolate_head(history, 0.0015)[0] == pytest.approx(0.2)
    assert interpolate_head(history, 0.002)[0] == pytest.approx(0.3)
    assert interpolate_head(history, 0.0025)[0] == pytest.approx(0.4)  # extrapolated ...
    assert interpolate_head(history, 0.010)[0] == pytest.approx(0.5)  # ... by one interval at most
    assert interpolate_head(history, -1.0)[0] == 0.0  # before the oldest: the oldest holds
    assert interpolate_head(deque([_head(0.0, 0.7)]), 0.5)[0] == 0.7


def _frame(frame_id: int, exposure: float, u: int = 60) -> FeatureFrame:
    # a 3 x 2 block of pixels at columns u..u+2, rows 60..61
    pixels = [(uu, vv) for uu in range(u, u + 3) for vv in (60, 61)]
    m = Moments(
        len(pixels),
        sum(p[0] for p in pixels),
        sum(p[1] for p in pixels),
        sum(p[0] ** 2 for p in pixels),
        sum(p[0] * p[1] for p in pixels),
        sum(p[1] ** 2 for p in pixels),
    )
    return FeatureFrame(frame_id, exposure, (WindowFeatures(m),))


def _cycle(index: int, frames: dict, pans: dict) -> Cycle:
    t = index * 1e-3
    heads = {n: _head(t, p) for n, p in pans.items()}
    return Cycle(index, t, 1e-3, frames, heads)


def _solved(task: TrackingTask) -> int:
    """Pairs that reached the two-view solution: estimates, and the pairs it or the gate refused."""
    return task.estimates + sum(task.missed[k] for k in ("no_solution", "rejected_ray_gap", *REJECTIONS))


def test_views_are_paired_by_exposure_time_across_cycles() -> None:
    """A frame that arrives a cycle later than its partner is still paired, once."""
    task = TrackingTask(mock_rig(), 1e-3)
    pans = {"left": 0.0625, "right": -0.0625}
    task.step(_cycle(10, {"left": _frame(9, 0.009), "right": None}, pans))
    assert _solved(task) == 0 and task.missed["no_frame"] == 1  # the right frame has not arrived yet
    task.step(_cycle(11, {"left": None, "right": _frame(9, 0.009, u=64)}, pans))
    assert _solved(task) == 1
    task.step(_cycle(12, {"left": None, "right": None}, pans))
    assert _solved(task) == 1 and task.missed["no_frame"] == 2  # no pair used twice


def _empty(frame_id: int, exposure: float) -> FeatureFrame:
    return FeatureFrame(frame_id, exposure, (WindowFeatures(Moments(0, 0, 0, 0, 0, 0), WindowFlags.LOST),))


def test_each_cycle_without_a_pair_is_counted_once_by_its_cause() -> None:
    task = TrackingTask(mock_rig(), 1e-3)
    pans = {"left": 0.0625, "right": -0.0625}
    steps = [
        ({"left": None, "right": None}, "no_frame"),
        ({"left": _frame(1, 0.001), "right": _empty(1, 0.001)}, "lost_target"),
        ({"left": _empty(2, 0.002), "right": None}, "lost_target"),  # a lost target says more
        # both views see the target, in frames exposed 1 ms apart (max_pair_skew_s is 0.6 ms)
        ({"left": _frame(3, 0.0025), "right": _frame(3, 0.0035, u=64)}, "unpaired"),
    ]
    for k, (frames, cause) in enumerate(steps):
        before = dict(task.missed)
        task.step(_cycle(k, frames, pans))
        assert {c: n - before[c] for c, n in task.missed.items() if n != before[c]} == {cause: 1}, k
    counts = task.counters()
    assert counts["estimates"] + sum(counts[c] for c in NO_ESTIMATE_CAUSES) == len(steps)


def test_every_cycle_of_a_mock_run_is_an_estimate_or_a_counted_cause(capsys) -> None:
    status = main(["run", "--mock", "--duration", "1", "--scenario", "occlusion", "--json"])
    summary = json.loads(capsys.readouterr().out)
    counts = summary["counters"]["tracking"]
    assert counts["estimates"] + sum(counts[c] for c in NO_ESTIMATE_CAUSES) == summary["cycles"]
    assert status == (0 if summary["ok"] else 1)


def test_a_faulted_head_stops_the_task() -> None:
    task = TrackingTask(mock_rig(), 1e-3)
    cycle = Cycle(
        0,
        0.0,
        1e-3,
        {"left": None, "right": None},
        {"left": _head(0, 0), "right": _head(0, 0, 0, "EMCY 0x8611")},
    )
    with pytest.raises(DeviceFaultError, match="head right: EMCY 0x8611"):
        task.step(cycle)


def test_lost_target_asks_for_reacquisition_after_n_frames() -> None:
    rig = mock_rig()
    task = TrackingTask(rig, 1e-3)
    empty = _empty(0, 0.0)
    requests = []
    for k in range(2 * rig.tracking.reacquire_after_frames):
        cycle = _cycle(k, {"left": empty, "right": None}, {"left": 0.0, "right": 0.0})
        task.step(cycle)
        requests.append(cycle.requests["left"].reacquire)
    n = rig.tracking.reacquire_after_frames
    assert requests == ([False] * (n - 1) + [True]) * 2


def _faulting_head(address: DeviceAddress, context: DeviceContext) -> SimHead:
    """A simulated head that reports a drive fault from t = 0.1 s on."""
    head = open_sim_head(address, context)
    read = head.read

    def faulty_read(time: float, period: float) -> HeadState:
        state = read(time, period)
        return state._replace(fault="following error") if time >= 0.1 else state

    head.read = faulty_read  # type: ignore[method-assign]
    return head


def test_a_head_fault_fails_the_run_cleanly(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    sim = registry.HEADS["sim"]
    faulting = with_(sim, module="tests.test_pipeline", factory="_faulting_head")  # its check: sim's
    monkeypatch.setitem(registry.HEADS, "sim", faulting)
    status = main(["run", "--mock", "--duration", "1", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert status == 1 and not summary["ok"]
    assert summary["error"] == "head left: following error"
    assert summary["cycles"] == 100  # cycles 0..99 completed; cycle 100 (t = 0.1 s) stopped in compute
    assert len(summary["digest"]) == 64


def test_3d_masks_go_to_the_other_board_and_never_carry_nan() -> None:
    """In 3D mode a sighting in one view sends the other board a mask (lines through its epipole);
    encoders reading NaN make F non-finite: no mask is sent, the skip is counted."""
    rig = mock_rig()
    task = TrackingTask(with_(rig, tracking=with_(rig.tracking, self_window="3d")), 1e-3)
    pans = {"left": 0.0625, "right": -0.0625}
    cycle = _cycle(10, {"left": _frame(9, 0.009), "right": _frame(9, 0.009, u=64)}, pans)
    task.step(cycle)
    masks = {name: request.mask for name, request in cycle.requests.items()}
    assert masks["left"] is not None and masks["right"] is not None
    for mask in masks.values():
        eu, ev = mask.epipole
        for a, b, c in (mask.line1, mask.line2):
            assert abs(a * eu + b * ev + c) / (a * a + b * b) ** 0.5 < 1e-6 * (abs(eu) + abs(ev))
    sent = task.masker.masks_sent
    bad = _cycle(11, {"left": _frame(10, 0.010), "right": _frame(10, 0.010, u=64)}, pans)
    bad.head_states["left"] = _head(0.011, float("nan"))
    task.step(bad)
    assert all(request.mask is None for request in bad.requests.values())
    assert task.masker.masks_sent == sent and task.masker.masks_skipped >= 1


def test_a_frame_older_than_the_encoder_history_is_not_used() -> None:
    """A link that fell behind delivers a frame exposed before the oldest head sample kept: its
    pose is unknown, so it is counted and dropped, never posed with the oldest sample held."""
    from runtime.pipeline import HISTORY

    task = TrackingTask(mock_rig(), 1e-3)
    pans = {"left": 0.0625, "right": -0.0625}
    for k in range(HISTORY):
        task.step(_cycle(k, {"left": None, "right": None}, pans))
    k = HISTORY
    oldest = (k - HISTORY + 1) * 1e-3  # the history now spans cycles 1 .. HISTORY
    task.step(_cycle(k, {"left": _frame(1, oldest - 1e-4), "right": _frame(1, oldest - 1e-4, u=64)}, pans))
    left, right = task.views
    assert left.unposed_frames == right.unposed_frames == 1
    assert not left.sightings and not right.sightings and task.estimates == 0
    assert task.missed["unposed_frame"] == 1  # the cycle's cause
    task.step(
        _cycle(k + 1, {"left": _frame(2, oldest + 1e-3), "right": _frame(2, oldest + 1e-3, u=64)}, pans)
    )
    assert len(left.sightings) == len(right.sightings) == 1  # a frame inside the history is used
    assert task.counters()["left.unposed_frames"] == 1


def _rig(
    pan: tuple[float, float],
    amplitude_m: tuple[float, float, float] | None = None,
    scenario: str = "circular",
):
    """The mock rig with both pan axes limited to ``pan`` and the target's motion widened."""
    rig = mock_rig()
    views = tuple(with_(v, pan=with_(v.pan, min_rad=pan[0], max_rad=pan[1])) for v in rig.view)
    motion = rig.sim.motion if amplitude_m is None else with_(rig.sim.motion, amplitude_m=amplitude_m)
    return with_(rig, view=views, sim=with_(rig.sim, scenario=scenario, motion=motion))


def test_heads_that_look_parallel_fail_the_run_naming_no_solution() -> None:
    """Heads that cannot turn look straight ahead, in parallel: under weak perspective both views
    then see the target's axis alike, and the solution was noise (56 % position error, semi-axes
    of kilometres) in a run that said ok; now there is no solution, and the run says so."""
    result = run_rig(_rig((-0.001, 0.001)), RunOptions(duration_s=0.5))
    summary = result.summary
    assert not result.ok
    assert summary["error"].startswith("3D estimates in only 0 of 500 cycles, most often no_solution"), (
        summary
    )
    assert summary["counters"]["tracking"]["no_solution"] >= 490


def test_a_head_held_at_its_pan_limit_gives_no_wrong_estimates() -> None:
    """The target swings 0.3 m to each side, the heads may pan 0.2 rad: at the limit it runs to the
    image edge (a truncated blob) and the heads look near parallel.  Those pairs gave semi-axes of
    kilometres and a 32 % RMS position error in a run that said ok; the gate and the vergence
    bound reject them, counted by reason, and the estimates kept are as good as the mock rig's."""
    summary = run_rig(_rig((-0.5, 0.2), (0.3, 0.03, 0.02)), RunOptions(duration_s=2.5)).summary
    counts = summary["counters"]["tracking"]
    assert counts["rejected_border"] > 100 and counts["no_solution"] > 100, counts
    assert summary["position_max_error_m"] < 0.02, counts  # 7.9 mm; 1.48 m before the gate
    assert summary["position_rms_error_pct"] < 1.0  # 0.28 %
    assert counts["estimates"] + sum(counts[c] for c in NO_ESTIMATE_CAUSES) == summary["cycles"]
