"""The mock rig's vision boards behind a real transport: ``sim+pty://board/VIEW``.

Such a board is the simulated CPV firmware (``sim_backends.cpv_firmware``)
running in a process of its own, served on a pseudo-terminal, and read here
through the real board driver
(``drivers.cpv_board.CpvBoard``): every byte goes through the protocol
codec, a kernel transport and the driver's reader thread.  The firmware sees
through the head this process simulates: after every advance the sim world
publishes the head's angles to a memory-mapped file
(``sim_backends.head_angles``) that the firmware reads for each frame.  The
scene is the same analytic function of time in both processes, so ground
truth stays exact; a frame's content is at most one loop period older than
its exposure stamp.

A process of its own, because rendering and encoding in this one would
compete with the loop for the interpreter lock.  The firmware streams on the
wall clock: run such rigs with ``--clock realtime``.  The busy-waiting loop
holds the interpreter lock; the driver's reader thread gets it within
``realtime.gil_switch_us`` (100 us; CPython's own 5 ms gave frames in
bursts, one cycle in five).  On a 2-core machine the two firmware processes
and the spinning loop still compete for the CPUs: measured in
``docs/benchmarks.md``.  The mock rig's camera geometry
and the ``[sim]`` settings the firmware's command line takes (scenario,
obstacle, pixel flips, exposure jitter) are supported; anything else is
refused when the board is opened, saying what differs.
"""

from __future__ import annotations

import contextlib
import sys

import numpy as np

from drivers.cpv_board import BoardOptions, CpvBoard
from drivers.errors import ConfigurationError, DeviceNotFoundError, LifecycleError
from drivers.interfaces import VisionBoard
from drivers.mock_geometry import MOCK_INTRINSICS, MOCK_MOUNTS
from drivers.registry import DeviceAddress, DeviceContext, parse_address
from drivers.types import BoardRequest, FeatureFrame, TargetTruth
from sim_backends.addresses import view_name
from sim_backends.cpv_firmware import settings_from_options
from sim_backends.devices import SimWorld, _world_of
from sim_backends.head_angles import AnglePublisher
from sim_backends.links.pty_server import DeviceProcess, spawn_device_process
from sim_backends.settings import SimSettings

# Only the pty so far: through pyserial's socket:// the driver received its frames in
# bursts in this set-up (most cycles without a pair), which is not yet understood.
TRANSPORTS = {"pty": "--pty"}


class TransportedBoard(VisionBoard):
    """A ``CpvBoard`` reading a simulated firmware that runs in a child process it owns."""

    def __init__(
        self, name: str, world: SimWorld, view: str, argv: list[str], period: float, options: BoardOptions
    ) -> None:
        super().__init__(name)
        self.world = world
        self.view = view
        self.argv = argv
        self.period = period
        self.options = options  # the driver's: the rig's threshold, dilation and self-window mode
        self.board: CpvBoard | None = None
        self.firmware: DeviceProcess | None = None
        """The simulated firmware's process, once configured."""
        self._resources = contextlib.ExitStack()

    def _configure(self) -> None:
        """Start the firmware process, then configure the driver on the device it prints."""
        publisher = AnglePublisher(self.view)
        self._resources.callback(publisher.close)
        publisher.publish(0.0, *self.world.views[self.view].angles_at(0.0), running=False)
        self.world.angle_sinks[self.view] = publisher.publish
        self._resources.callback(self.world.angle_sinks.pop, self.view, None)
        try:
            child = self._resources.enter_context(
                spawn_device_process([*self.argv, f"head={publisher.path}", "--stdin-eof-stops"])
            )
        except RuntimeError as err:
            raise DeviceNotFoundError(f"{self.name}: the simulated firmware did not start: {err}") from None
        self.firmware = child
        address = parse_address(f"serial://{child.path}")
        self.board = CpvBoard(
            self.name, address, sensor_size=(128, 128), period=self.period, options=self.options
        )
        self.board.configure()

    # configured and active only after the driver is: ``self.board`` is set from here on

    def _activate(self) -> None:
        self._driver().activate()

    def _read(self, time: float, period: float) -> FeatureFrame | None:
        return self._driver().read(time, period)

    def _write(self, time: float, period: float, request: BoardRequest) -> None:
        self._driver().write(time, period, request)

    def _deactivate(self) -> None:
        self._driver().deactivate()

    def _driver(self) -> VisionBoard:
        board = self.board
        if board is None:  # unreachable through the lifecycle: configure() set it
            raise LifecycleError(f"{self.name}: the driver is not configured")
        return board

    def _close(self) -> None:
        if self.board is not None:
            self.board.close()
        with contextlib.suppress(RuntimeError):  # the child's exit status is of no use at close
            self._resources.close()

    def counters(self) -> dict[str, int]:
        return self.board.counters() if self.board is not None else {}

    def outage(self) -> str | None:
        """The driver's lost link, and the firmware process's exit status if it has ended."""
        outage = self.board.outage() if self.board is not None else None
        if outage is None or self.firmware is None:
            return outage
        status = self.firmware.process.poll()
        return outage if status is None else f"{outage}; the simulated firmware exited with status {status}"

    def target_truth(self, time: float) -> TargetTruth:
        """The target's true state at ``time`` (``GroundTruthSource``)."""
        return self.world.scene.target_truth(time)


def _firmware_options(s: SimSettings, context: DeviceContext) -> list[str]:
    """The firmware's command-line options for the ``[sim]`` settings ``s``; refuse what it cannot
    reproduce (other settings, another rig's cameras or mounts)."""
    options = [
        f"seed={context.seed}",
        f"view={context.name}",
        f"scenario={s.scenario}",
        f"obstacle={'on' if s.obstacle.enabled else 'off'}",
        f"flip_prob={s.noise.pixel_flip_prob!r}",
        f"jitter_s={s.noise.exposure_jitter_s!r}",
    ]
    if settings_from_options(options) != s:
        raise ConfigurationError(
            f"{context.name}: sim+pty boards take only [sim] scenario, obstacle.enabled,"
            " noise.pixel_flip_prob and noise.exposure_jitter_s; use sim://board for other settings"
        )
    mount = MOCK_MOUNTS.get(context.name)
    pairs = () if mount is None else (
        (mount.base.rotation, context.mount.base.rotation),
        (mount.base.translation, context.mount.base.translation),
        (mount.hand_eye.rotation, context.mount.hand_eye.rotation),
        (mount.hand_eye.translation, context.mount.hand_eye.translation),
    )  # fmt: skip
    if mount is None or context.intrinsics != MOCK_INTRINSICS or not all(np.allclose(*p) for p in pairs):
        raise ConfigurationError(
            f"{context.name}: sim+pty boards simulate the mock rig's cameras and mounts only"
        )
    return options


def _transport(address: DeviceAddress) -> str:
    """The transport named by the address's scheme (``pty`` of ``sim+pty``)."""
    transport = address.scheme.partition("+")[2]
    if transport not in TRANSPORTS:
        raise ConfigurationError(f"{address.text!r}: the transport must be one of {', '.join(TRANSPORTS)}")
    return transport


def _driver_options(address: DeviceAddress, context: DeviceContext, settings: SimSettings) -> BoardOptions:
    """The serial driver's options: the address's, with the simulated board's threshold and
    dilation (``[sim.board]``) as the defaults, so that host and firmware agree."""
    board = settings.board
    return BoardOptions.from_address(address, context, threshold=board.threshold, dilation=board.dilation_px)


def check_transported_board(address: DeviceAddress, context: DeviceContext) -> None:
    """The registry's check of ``sim+pty://board/<view>``: the address, the driver's options and
    the ``[sim]`` settings the firmware must reproduce, starting nothing."""
    _transport(address)
    view_name(address, "board", context)
    settings = context.settings_as(SimSettings, "sim+pty")
    _driver_options(address, context, settings)
    _firmware_options(settings, context)


def open_transported_board(address: DeviceAddress, context: DeviceContext) -> TransportedBoard:
    """The registry factory for ``sim+pty://board/<view>``."""
    transport = _transport(address)
    view_name(address, "board", context)
    world = _world_of(context)
    world.view(context)  # created now, so the head opened next shares it
    argv = [sys.executable, "-m", "sim_backends.cpv_firmware", TRANSPORTS[transport]]
    argv += _firmware_options(world.settings, context)
    options = _driver_options(address, context, world.settings)
    return TransportedBoard(
        f"{address.scheme} board {context.name}", world, context.name, argv, context.period, options
    )
