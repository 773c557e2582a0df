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

from drivers.geometry import camera_pose
from runtime.clock import VirtualClock
from runtime.config import mock_rig
from runtime.pipeline import TrackingTask
from runtime.safety import SetpointLimiter
from runtime.scheduler import Cycle, Scheduler, Task
from runtime.session import active_devices
from runtime.tracking.ellipse import ellipse_from_moments, normalise_ellipse
from runtime.tracking.gaze import GazeController, angular_error
from runtime.tracking.spheroid import estimate_spheroid

BUDGET_US = 1000.0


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
