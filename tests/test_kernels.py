"""The rules of drivers.kernels hold: every compiled loop is compiled by the time its module is
imported (never at a first call inside a cycle), and numba is used through drivers.kernels only."""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
from numba.core.registry import CPUDispatcher

from drivers.cpv_chip import WindowTracker, frontier_points
from drivers.geometry import CameraIntrinsics, Pose
from drivers.types import EpipolarMask
from runtime.tracking.uncertainty import PixelNoise, moment_covariance
from sim_backends.cia402.motion import Segment
from sim_backends.cia402.physics import Axis, FollowingErrorMonitor, servo_period
from sim_backends.render import FrameRenderer, sphere_shape
from sim_backends.settings import AxisPhysics

ROOT = Path(__file__).resolve().parents[1]
KERNEL_MODULES = (
    "drivers.cpv_chip",
    "drivers.ellipsoid_image",
    "sim_backends.render",
    "runtime.tracking.uncertainty",
    "sim_backends.cia402.physics",
    "sim_backends.cia402.motion",
)


def compiled() -> dict[str, int]:
    """How many compiled versions each kernel of the kernel modules has."""
    counts = {}
    for name in KERNEL_MODULES:
        for key, value in vars(importlib.import_module(name)).items():
            if isinstance(value, CPUDispatcher):
                counts[f"{name}.{key}"] = len(value.overloads)
    return counts


def test_using_the_kernels_compiles_nothing_after_import() -> None:
    """A kernel called from Python without a signature would compile at its first call, which in a
    real-time run is inside a cycle (~1 s): the modules' entry points, in every mode, must not."""
    before = compiled()
    assert len(before) >= 10
    frame = np.zeros((64, 64), dtype=np.uint8)
    frame[20:30, 25:40] = 200
    wedge = EpipolarMask((32.0, -500.0), (1.0, 0.02, -42.0), (1.0, -0.02, -18.0), 1)
    for mode in (0, 1, 2):
        tracker = WindowTracker((0, 0, 64, 64), 64, 64, mode, 2, 100)
        for _ in range(3):
            tracker.process(frame, wedge if mode == 2 else None, wedge.epipole)
    frontier_points(frame, 0, 0, (32.0, 25.0), wedge.epipole)
    renderer = FrameRenderer(CameraIntrinsics(100.0, 100.0, 32.0, 32.0, width=64, height=64), 200, 20)
    target = np.array([0.0, 0.0, 1.0])
    shared = sphere_shape(0.1)
    shared.flags.writeable = False  # as the scene hands out its constant shapes
    renderer.render(Pose.identity(), [(target, shared), (target + 0.05, np.diag([100.0, 50.0, 80.0]))])
    moments = (150.0, 150.0 * 32, 150.0 * 25, 150.0 * 32**2 + 600, 150.0 * 32 * 25 + 40, 150.0 * 25**2 + 300)
    for dilation in (0, 3, 64):
        moment_covariance(moments, PixelNoise(1e-3, 2e-3), dilation_px=dilation, width=64, height=64)
    axis, monitor = Axis(AxisPhysics()), FollowingErrorMonitor()
    inputs = np.zeros(1, dtype=np.int64)
    for segment in (Segment(0.0, 5.0), Segment(0.0, 1.0, -2.0, 0.5), None):
        servo_period(axis, monitor, inputs, segment, 0.0, 0, 8, 1.25e-4, 1, 0.0, True)  # faults at once
        servo_period(axis, monitor, inputs, segment, 0.0, 0, 8, 1.25e-4, 1 << 20, 1.0, False)
    axis.step(0.1, 0.0, 1.25e-4, powered=True)
    monitor.update(5.0, 1e-3, 2, 0.0)
    after = compiled()
    grown = sorted(k for k, n in after.items() if n != before.get(k))
    assert not grown, f"compiled at a first call, not at import: {grown}"


def test_numba_is_used_through_drivers_kernels_only() -> None:
    sources = {
        str(path.relative_to(ROOT)): path.read_text()
        for package in ("runtime", "drivers", "sim_backends", "firmware_protocol")
        for path in (ROOT / package).rglob("*.py")
    }
    del sources["drivers/kernels.py"]
    offenders = sorted(p for p, text in sources.items() if "njit" in text or "numba import jit" in text)
    assert not offenders, f"compile through drivers.kernels.kernel: {offenders}"
    users = sorted(p for p, text in sources.items() if "from drivers.kernels import kernel" in text)
    assert users == sorted(f"{m.replace('.', '/')}.py" for m in KERNEL_MODULES)
