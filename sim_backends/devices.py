"""The simulated vision boards and pan-tilt heads of the ``sim://`` scheme.

Addresses (no ``?options`` are accepted)::

    sim://board/<view>      a CPV board watching the scene from <view>'s head
    sim://head/<view>       the pan-tilt head of <view>

``<view>`` must be the name of the view the device serves
(``DeviceContext.name``).  All the devices of a run share one ``SimWorld``
kept in ``context.shared["sim.world"]``: the scene, and per view the camera
and the two servo axes, so a board sees through the pose its head is in.

Time.  Nothing here reads a clock: the world advances to the time passed to
``read``/``write``.  Everything is a pure function of (settings, seed, the
sequence of calls and their times); two worlds built alike and called alike
give bit-identical frames.

Board timing.  Streaming starts at the first ``read`` after ``activate``:
frame ``k`` is exposed at ``k / frame_rate_hz`` plus jitter, for the first
``k`` whose nominal time is at or after that read, and can be read from
``exposure + latency_s`` on.  ``frame_id`` is ``k``, so a restart shows as a
gap.  The chip processes every frame (its self-window evolves even when the
host reads nothing); a frame lost on the link is counted ``dropped``, one
overtaken by a newer frame before the host read it ``superseded``.  A
re-acquire request written at ``t`` acts on the first frame exposed after ``t``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from drivers.cpv_emulator import CpvEmulator
from drivers.errors import ConfigurationError
from drivers.geometry import CameraIntrinsics, HeadMount, Pose, camera_matrix, camera_pose, look_at_angles
from drivers.interfaces import PanTiltHead, VisionBoard
from drivers.registry import DeviceAddress, DeviceContext
from drivers.types import (
    AxisLimits,
    BoardRequest,
    FeatureFrame,
    HeadSetpoint,
    HeadState,
    TargetTruth,
)
from firmware_protocol import SELF_WINDOW_MODE_NAMES, SelfWindowMode
from sim_backends.addresses import view_name
from sim_backends.head_model import SimAxis
from sim_backends.render import Matrix
from sim_backends.scene import Scene
from sim_backends.sensor import Sensor, ray_mount
from sim_backends.settings import SimSettings

WORLD_KEY = "sim.world"


class AngleSource(Protocol):
    """Where a view's head is, when something other than the axis model moves it."""

    def angles_at(self, time: float) -> tuple[float, float]:
        """(pan, tilt) at ``time``, rad."""
        ...


class SimView:
    """One view of the simulated rig: a camera on a head with two simulated axes."""

    def __init__(
        self,
        name: str,
        intrinsics: CameraIntrinsics,
        mount: HeadMount,
        limits: tuple[AxisLimits, AxisLimits],
        period: float,
        settings: SimSettings,
        initial_angles: tuple[float, float],
    ) -> None:
        self.name = name
        self.intrinsics = intrinsics
        self.mount = mount
        self.limits = limits
        h = settings.heads
        self.pan, self.tilt = (
            SimAxis(
                lim,
                natural_freq_hz=h.natural_freq_hz,
                damping=h.damping,
                period=period,
                substeps=h.substeps,
                initial_position=angle,
                history_s=h.history_s,
            )
            for lim, angle in zip(limits, initial_angles, strict=True)
        )
        self._ray_mount = ray_mount(mount, intrinsics)
        self.external: AngleSource | None = None

    def camera_pose_at(self, time: float) -> Pose:
        """``T_rig<-cam`` at ``time`` from the axis angles interpolated at that time."""
        return camera_pose(self.mount, *self.angles_at(time))

    def ray_basis_at(self, time: float) -> Matrix:
        """``[R K^-1 | t]`` of ``T_rig<-cam`` at ``time`` (see ``render.ray_basis``), 3 x 4."""
        return camera_matrix(self._ray_mount, *self.angles_at(time))[:3]

    def angles_at(self, time: float) -> tuple[float, float]:
        """(pan, tilt) of the head at ``time``, interpolated."""
        if self.external is not None:
            return self.external.angles_at(time)
        return self.pan.state_at(time).position, self.tilt.state_at(time).position

    def follow(self, source: AngleSource) -> None:
        """See the head through ``source`` (e.g. simulated CAN drives) instead of the axis model.

        From now on ``angles_at`` asks ``source``; the world stops integrating this view's
        model axes (nothing commands them any more).
        """
        self.external = source


class SimWorld:
    """The scene plus every view's head physics; shared by all sim devices of a run."""

    def __init__(self, settings: SimSettings, seed: int) -> None:
        self.settings = settings.validate()
        self.seed = seed
        self.scene = Scene(settings, seed)
        self.views: dict[str, SimView] = {}
        self._time = -math.inf
        # view -> callable(time, pan, tilt), told after every advance (boards in other processes)
        self.angle_sinks: dict[str, Callable[[float, float, float], None]] = {}

    @property
    def time(self) -> float:
        """The latest time the world was advanced to, s (-inf before the first advance)."""
        return self._time

    def view(self, context: DeviceContext) -> SimView:
        """The view ``context.name``, created on first use with the head looking at the target."""
        view = self.views.get(context.name)
        if view is None:
            angles = look_at_angles(context.mount, self.scene.target_centre(0.0))
            view = SimView(
                context.name,
                context.intrinsics,
                context.mount,
                context.limits,
                context.period,
                self.settings,
                angles,
            )
            self.views[context.name] = view
        return view

    def advance_to(self, time: float) -> None:
        """Integrate every head up to ``time`` (never backwards)."""
        if time <= self._time:
            return
        self._time = time
        for view in self.views.values():
            if view.external is None:
                view.pan.advance_to(time)
                view.tilt.advance_to(time)
        for name, sink in self.angle_sinks.items():
            sink(time, *self.views[name].angles_at(time))


class _SimDevice:
    """What both sim devices share: the lifecycle hooks (``drivers.interfaces.Device`` checks the
    transitions; a simulated device has no link to open), their counters, and the world's ground
    truth."""

    name: str
    world: SimWorld
    _counts: dict[str, int]

    def _configure(self) -> None:
        pass  # nothing to open: the world is built with the device

    def _activate(self) -> None:
        pass

    def _deactivate(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def counters(self) -> dict[str, int]:
        return dict(self._counts)

    def target_truth(self, time: float) -> TargetTruth:
        """The target's true state at ``time`` (``GroundTruthSource``)."""
        return self.world.scene.target_truth(time)


class SimBoard(_SimDevice, VisionBoard):
    """A simulated CPV board: renders, adds noise and runs the chip emulator for each frame."""

    def __init__(
        self, name: str, world: SimWorld, view: SimView, mode: SelfWindowMode = SelfWindowMode.MODE_2D
    ) -> None:
        VisionBoard.__init__(self, name)
        self.world = world
        self.view = view
        board = world.settings.board
        self._frame_period = 1.0 / board.frame_rate_hz
        self._latency = board.latency_s
        # Older frames cannot be rendered (the head history is finite); they are skipped.
        self._skip_horizon = 0.5 * world.settings.heads.history_s
        self.sensor = Sensor(world.scene, view.intrinsics, view.name)
        self.emulator = CpvEmulator(
            view.intrinsics.width, view.intrinsics.height, board.threshold, board.dilation_px, mode
        )
        # The grey frame the chip saw last, for tests (the sensor's buffer, redrawn every frame).
        self.last_image: NDArray[np.uint8] | None = None
        self._next_index = 0
        self._next_exposure: float | None = None
        self._in_flight: deque[tuple[float, FeatureFrame, bool]] = deque()
        self._restart = True
        self._counts = dict.fromkeys(
            (
                "frames",
                "delivered",
                "dropped",
                "superseded",
                "skipped",
                "lost",
                "reacquire_requests",
                "mask_updates",
            ),
            0,
        )

    def _activate(self) -> None:
        self._restart = True

    def _read(self, time: float, period: float) -> FeatureFrame | None:
        if self._restart:
            # Streaming (re)starts now: the first frame is the first exposed at or after this time.
            self._restart = False
            self._next_index = max(self._next_index, math.ceil(time / self._frame_period - 1e-9))
            self._next_exposure = None
            self._in_flight.clear()
            self.emulator.reacquire()
        self._produce_until(time)
        newest: FeatureFrame | None = None
        while self._in_flight and self._in_flight[0][0] <= time:
            _, frame, dropped = self._in_flight.popleft()
            if dropped:
                self._counts["dropped"] += 1
                continue
            if newest is not None:
                self._counts["superseded"] += 1
            newest = frame
        if newest is not None:
            self._counts["delivered"] += 1
        return newest

    def _write(self, time: float, period: float, request: BoardRequest) -> None:
        # No frame to produce here: read(time) of this cycle already ran the chip on every
        # frame exposed up to ``time``, so a request acts from the next exposure on.
        if request.reacquire:
            self._counts["reacquire_requests"] += 1
            self.emulator.reacquire()
        if request.mask is not None:
            self._counts["mask_updates"] += 1
            self.emulator.set_mask(request.mask)

    def counters(self) -> dict[str, int]:
        return {**self._counts, "refused_masks": self.emulator.refused_masks}

    def _produce_until(self, time: float) -> None:
        """Run the chip on every frame exposed at or before ``time``."""
        while True:
            if self._next_exposure is None:
                self._next_exposure = (
                    self._next_index * self._frame_period + self.sensor.noise.exposure_offset()
                )
            exposure = self._next_exposure
            if exposure > time:
                break
            frame_id = self._next_index
            self._next_index += 1
            self._next_exposure = None
            self._counts["frames"] += 1
            if time - exposure > self._skip_horizon:
                # Not read for longer than the head history: nothing to render it from.
                self._counts["skipped"] += 1
                self.emulator.reacquire()
                continue
            self.world.advance_to(exposure)
            image = self.sensor.frame(exposure, self.view.ray_basis_at(exposure))
            features = self.emulator.process(image)
            self.last_image = image
            if features.moments.m00 == 0:
                self._counts["lost"] += 1
            dropped = self.sensor.noise.dropped()
            frame = FeatureFrame(frame_id, exposure, (features,))
            self._in_flight.append((exposure + self._latency, frame, dropped))
        self.world.advance_to(time)


class SimHead(_SimDevice, PanTiltHead):
    """A simulated pan-tilt head: two CSP servo axes with second-order dynamics."""

    def __init__(self, name: str, world: SimWorld, view: SimView) -> None:
        PanTiltHead.__init__(self, name)
        self.world = world
        self.view = view
        self._counts = {"setpoints": 0, "clamped_setpoints": 0}

    @property
    def limits(self) -> tuple[AxisLimits, AxisLimits]:
        return self.view.limits

    def _read(self, time: float, period: float) -> HeadState:
        self.world.advance_to(time)
        return HeadState(time, self.view.pan.state_at(time), self.view.tilt.state_at(time))

    def _write(self, time: float, period: float, setpoint: HeadSetpoint) -> None:
        self.world.advance_to(time)
        self._counts["setpoints"] += 1
        pan = self.view.pan.set_target(time, setpoint.pan)
        tilt = self.view.tilt.set_target(time, setpoint.tilt)
        if pan != setpoint.pan or tilt != setpoint.tilt:
            self._counts["clamped_setpoints"] += 1


def _world_of(context: DeviceContext) -> SimWorld:
    settings = context.settings_as(SimSettings, "sim")
    world = context.shared.get(WORLD_KEY)
    if world is None:
        world = SimWorld(settings, context.seed)
        context.shared[WORLD_KEY] = world
    elif world.seed != context.seed or world.settings != settings:
        raise ConfigurationError(
            f"{context.name}: the shared sim world was built with other settings or another seed"
        )
    return world


def open_sim_board(address: DeviceAddress, context: DeviceContext) -> SimBoard:
    """The registry factory for ``sim://board/<view>``."""
    view_name(address, "board", context)
    world = _world_of(context)
    mode = SELF_WINDOW_MODE_NAMES[context.self_window]
    return SimBoard(f"sim board {context.name}", world, world.view(context), mode)


def open_sim_head(address: DeviceAddress, context: DeviceContext) -> SimHead:
    """The registry factory for ``sim://head/<view>``."""
    view_name(address, "head", context)
    world = _world_of(context)
    return SimHead(f"sim head {context.name}", world, world.view(context))
