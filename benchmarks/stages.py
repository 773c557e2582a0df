"""Host compute per cycle, stage by stage, on frames recorded from a mock run.

Each stage is timed over the same recorded inputs (best of several repeats,
per call), so the table shows what each part of the 1 ms budget costs.
The full ``TrackingTask.step`` is timed too: the sum of its stages plus the
glue between them.  The simulator's own stages (render, noise, emulator) are
listed separately: on a lab rig they run on the chip, not the host.
"""

from __future__ import annotations

import timeit
from collections.abc import Callable

from drivers.cpv_emulator import CpvEmulator
from drivers.geometry import camera_pose
from firmware_protocol import SelfWindowMode
from runtime.clock import VirtualClock
from runtime.config import mock_rig, with_overrides
from runtime.pipeline import TrackingTask
from runtime.safety import SetpointLimiter
from runtime.scheduler import Cycle, Scheduler, Task
from runtime.session import active_devices
from runtime.tracking.ellipse import ellipse_from_moments, normalise_ellipse
from runtime.tracking.gaze import GazeController, angular_error
from runtime.tracking.spheroid import estimate_spheroid

BUDGET_US = 1000.0
#: The reference paper's Table 1: the CPV chip's whole 3D self-windowing chain and moments take under 0.5 ms.
PAPER_CHIP_US = 500.0


def _record_cycles(n: int) -> list[Cycle]:
    """Run the mock rig for ``n`` cycles and keep a copy of each cycle's inputs."""
    rig = mock_rig()
    kept: list[Cycle] = []

    def keep(c: Cycle) -> None:
        kept.append(Cycle(c.index, c.time, c.period, dict(c.frames), dict(c.head_states)))

    with active_devices(rig, seed=0) as (boards, heads):
        task = TrackingTask(rig, rig.loop.period_ns * 1e-9)
        tasks = [Task("tracking", task.step), Task("keep", keep)]
        Scheduler(VirtualClock(), rig.loop.period_ns, boards, heads, tasks).run(n)
    return kept[10:]  # skip the first full-frame acquisitions


def _per_call_us(loop: Callable[[], object], calls: int) -> float:
    """Best of five timed passes of ``loop`` (which makes ``calls`` calls), per call."""
    return min(timeit.repeat(loop, number=1, repeat=5)) / calls * 1e6


def run(cycles: int = 500) -> dict[str, object]:
    rig = mock_rig()
    left, right = rig.view
    recorded = [c for c in _record_cycles(cycles) if c.frames[left.name] and c.frames[right.name]]
    n = len(recorded)
    k = left.camera.intrinsics()
    k_inv = k.inverse_matrix().tolist()
    mounts = left.mount.mount(), right.mount.mount()
    moments = [c.frames[left.name].windows[0].moments for c in recorded]
    ellipses = [ellipse_from_moments(m) for m in moments]
    heads = [(c.head_states[left.name], c.head_states[right.name]) for c in recorded]
    # the 3D stage's inputs, built the way TrackingTask builds them
    stereo = []
    for c, (hl, hr) in zip(recorded, heads, strict=True):
        p1 = camera_pose(mounts[0], hl.pan.position, hl.tilt.position)
        p2 = camera_pose(mounts[1], hr.pan.position, hr.tilt.position)
        e1, e2 = (
            normalise_ellipse(ellipse_from_moments(c.frames[v.name].windows[0].moments), k_inv)
            for v in rig.view
        )
        stereo.append(
            (e1, e2, p2.rotation.T @ p1.rotation, p2.rotation.T @ (p1.translation - p2.translation))
        )
    controller = GazeController(rig.control.kp, rig.control.kd, True, derivative_tau=0.01)
    limiter = SetpointLimiter(left.pan.limits(), 1e-3, 0.0)

    def over_cycles(fn: Callable[[int], object]) -> Callable[[], None]:
        def loop() -> None:
            for i in range(n):
                fn(i)

        return loop

    def gaze(i: int) -> object:
        return controller.update(angular_error(ellipses[i].u, ellipses[i].v, k), i * 1e-3)

    stages = {
        "ellipse_from_moments": over_cycles(lambda i: ellipse_from_moments(moments[i])),
        "normalise_ellipse": over_cycles(lambda i: normalise_ellipse(ellipses[i], k_inv)),
        "angular_error + PD": over_cycles(gaze),
        "setpoint limiter (1 axis)": over_cycles(lambda i: limiter.limit(1e-4 * (i % 7))),
        "camera_pose (head kinematics)": over_cycles(
            lambda i: camera_pose(mounts[0], heads[i][0].pan.position, heads[i][0].tilt.position)
        ),
        "estimate_spheroid (3D)": over_cycles(lambda i: estimate_spheroid(*stereo[i])),
    }
    per_call = {name: _per_call_us(loop, n) for name, loop in stages.items()}
    # per cycle: each view runs ellipse, normalise, gaze and kinematics; four axes are limited; one 3D solve
    per_view = (
        "ellipse_from_moments",
        "normalise_ellipse",
        "angular_error + PD",
        "camera_pose (head kinematics)",
    )
    stage_sum = 2 * sum(per_call[s] for s in per_view) + 4 * per_call["setpoint limiter (1 axis)"]
    stage_sum += per_call["estimate_spheroid (3D)"]

    task = TrackingTask(rig, rig.loop.period_ns * 1e-9)
    step = _per_call_us(over_cycles(lambda i: task.step(recorded[i])), n)
    return {
        "per_call_us": {name: round(us, 2) for name, us in per_call.items()},
        "sum_of_stages_per_cycle_us": round(stage_sum, 1),
        "tracking_task_step_us": round(step, 1),
        "budget_us": BUDGET_US,
        "cycles_replayed": n,
    }


def _record_3d_cycles(n: int) -> tuple[list[Cycle], list[tuple[object, object]]]:
    """``n`` cycles of the occlusion scenario in 3D mode: the cycles' inputs, and per cycle the left
    board's grey frame with the mask the host sent that cycle (or None)."""
    rig = with_overrides(mock_rig(), scenario="occlusion", self_window="3d")
    kept: list[Cycle] = []
    frames: list[tuple[object, object]] = []
    with active_devices(rig, seed=0) as (boards, heads):
        task = TrackingTask(rig, rig.loop.period_ns * 1e-9)
        left = boards[rig.view[0].name]

        def keep(c: Cycle) -> None:
            kept.append(Cycle(c.index, c.time, c.period, dict(c.frames), dict(c.head_states)))
            image = left.last_image  # type: ignore[attr-defined]
            frames.append((None if image is None else image.copy(), c.requests[rig.view[0].name].mask))

        tasks = [Task("tracking", task.step), Task("keep", keep)]
        Scheduler(VirtualClock(), rig.loop.period_ns, boards, heads, tasks).run(n)
    return kept[10:], frames[10:]


def run_3d(cycles: int = 500) -> dict[str, object]:
    """What 3D self-windowing costs: on the host, TrackingTask.step in 3D against 2D on the same
    recorded cycles; on the chip (here the emulator), a frame with the wedge and frontier points
    against a 2D frame."""
    recorded, frames = _record_3d_cycles(cycles)
    n = len(recorded)
    steps = {}
    for mode in ("2d", "3d"):
        rig = with_overrides(mock_rig(), scenario="occlusion", self_window=mode)
        task = TrackingTask(rig, rig.loop.period_ns * 1e-9)
        steps[mode] = _per_call_us(lambda task=task: [task.step(c) for c in recorded], n)
    images = [(image, mask) for image, mask in frames if image is not None]
    board = mock_rig().sim.board
    chip = {}
    for mode in (SelfWindowMode.MODE_2D, SelfWindowMode.MODE_3D):

        def frames_through_the_chip(mode: SelfWindowMode = mode) -> None:
            emulator = CpvEmulator(128, 128, board.threshold, board.dilation_px, mode)
            for image, mask in images:
                emulator.process(image)
                if mask is not None:
                    emulator.set_mask(mask)

        chip[mode.name] = _per_call_us(frames_through_the_chip, len(images))
    return {
        "tracking_task_step_us": {mode: round(us, 1) for mode, us in steps.items()},
        "masks_per_cycle_us": round(steps["3d"] - steps["2d"], 1),
        "chip_frame_us": {"2d": round(chip["MODE_2D"], 1), "3d": round(chip["MODE_3D"], 1)},
        "budget_us": BUDGET_US,
        "paper_chip_us": PAPER_CHIP_US,
        "cycles_replayed": n,
    }


def table(r: dict) -> str:
    rows = [f"host compute (us per call), {r['cycles_replayed']} replayed mock cycles"]
    rows += [f"  {name:<40} {us:8.2f}" for name, us in r["per_call_us"].items()]
    rows.append(f"  {'sum per cycle (2 views, 4 axes, one 3D)':<40} {r['sum_of_stages_per_cycle_us']:8.1f}")
    share = 100 * r["tracking_task_step_us"] / r["budget_us"]
    rows.append(
        f"  {'TrackingTask.step, whole cycle':<40} {r['tracking_task_step_us']:8.1f}"
        f"   ({share:.1f} % of the 1 ms budget)"
    )
    return "\n".join(rows)


def table_3d(r: dict) -> str:
    step, chip = r["tracking_task_step_us"], r["chip_frame_us"]
    return "\n".join(
        [
            f"3D self-windowing (us), {r['cycles_replayed']} replayed cycles of the occlusion scenario",
            f"  {'host: TrackingTask.step, 2D / 3D':<40} {step['2d']:8.1f} / {step['3d']:.1f}"
            f"   (masks: +{r['masks_per_cycle_us']:.1f} per cycle, of the {r['budget_us']:.0f} us budget)",
            f"  {'chip (emulated): one frame, 2D / 3D':<40} {chip['2d']:8.1f} / {chip['3d']:.1f}"
            f"   (the reference paper's CPV: < {r['paper_chip_us']:.0f} us for the whole 3D chain)",
        ]
    )
