"""The simulated board made from strings, and served from the command line.

``make_device(*args)`` builds a ``SimCpvFirmware`` from ``key=value`` options (``OPTIONS``); it is the
factory the transports take by name (``sim_backends.cpv_firmware:make_device``).  ``settings_from_options``
gives the ``SimSettings`` such a board simulates, ``parse_options`` the parsed values.  A bad option is a
``ValueError`` with a one-line message.

``serve(argv)`` is ``gazeloop sim cpv`` (and ``python -m sim_backends.cpv_firmware``): it serves a fresh
board per host session on a pty or a TCP port until a signal or stdin EOF, and returns the process's exit
status; a bad argument prints one line on stderr and returns 2.  ``request_priority`` puts the serving
thread at a real-time priority.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.mock_geometry import MOCK_INTRINSICS, MOCK_MOUNTS
from sim_backends.cpv_firmware.device import DEFAULT_MAX_FRAME_RATE_HZ, SimCpvFirmware
from sim_backends.links._server import exit_status
from sim_backends.sensor import ray_mount
from sim_backends.settings import SCENARIO_NAMES, ObstacleSettings, SimSettings

# ---------------------------------------------------------------------- construction from strings


def _flag(text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected on/off, got {text!r}")


def _seed(text: str) -> int:
    value = int(text)
    if value < 0:
        raise ValueError("must be >= 0")
    return value


def _scenario(text: str) -> str:
    if text not in SCENARIO_NAMES:
        raise ValueError(f"one of {', '.join(SCENARIO_NAMES)}")
    return text


#: make_device options: name -> (parser, meaning).  ``frame_rate`` is a synonym of ``max_frame_rate``
#: (the rate itself is the host's choice, in CONFIGURE).
OPTIONS: Mapping[str, tuple[Callable[[str], Any], str]] = {
    "seed": (_seed, "seed of every random stream, int >= 0 (0)"),
    "scenario": (_scenario, f"target motion: {', '.join(SCENARIO_NAMES)} (circular)"),
    "view": (str, "mock rig view, left or right (left)"),
    "max_frame_rate": (int, f"highest frame rate declared in CAPABILITIES, Hz ({DEFAULT_MAX_FRAME_RATE_HZ})"),
    "frame_rate": (int, "synonym of max_frame_rate"),
    "drift_ppm": (float, "device clock rate error, ppm (0)"),
    "offset_s": (float, "device clock offset from the transport's clock, s (0)"),
    "obstacle": (_flag, "the occluding sphere of the mock scene, on/off (off)"),
    "flip_prob": (float, "pixel flip probability per pixel per frame (2e-4)"),
    "jitter_s": (float, "exposure jitter standard deviation, s (20e-6)"),
    "serial": (str, "board serial, <= 16 bytes (SIM-<VIEW>-<seed>)"),
    "head": (str, "file of a head's published angles (sim_backends.head_angles): see through that head"),
}


def parse_options(args: Sequence[str]) -> dict[str, Any]:
    """``["seed=3", "view=right"]`` -> ``{"seed": 3, "view": "right"}``; ``ValueError`` naming a bad one."""
    values: dict[str, Any] = {}
    for arg in args:
        key, sep, text = arg.partition("=")
        if not sep or key not in OPTIONS:
            raise ValueError(
                f"unknown device option {arg!r} (options: {', '.join(f'{k}=' for k in OPTIONS)})"
            )
        try:
            values[key] = OPTIONS[key][0](text)
        except ValueError as err:
            raise ValueError(f"device option {arg!r}: {err}") from None
    return values


def settings_from_options(args: Sequence[str]) -> SimSettings:
    """The ``SimSettings`` a board made by ``make_device(*args)`` simulates (``ValueError`` if bad)."""
    return _settings(parse_options(args))


def _settings(o: Mapping[str, Any]) -> SimSettings:
    settings = SimSettings()
    if "scenario" in o:
        settings = replace(settings, scenario=o["scenario"])
    if o.get("obstacle"):
        settings = replace(settings, obstacle=ObstacleSettings(enabled=True))
    noise = settings.noise
    if "flip_prob" in o:
        noise = replace(noise, pixel_flip_prob=o["flip_prob"])
    if "jitter_s" in o:
        noise = replace(noise, exposure_jitter_s=o["jitter_s"])
    settings = replace(settings, noise=noise)
    try:
        settings.validate()
    except Exception as err:  # ConfigurationError: one line, as for any other bad option
        raise ValueError(str(err)) from None
    return settings


def make_device(*args: str) -> SimCpvFirmware:
    """A ``SimCpvFirmware`` from string options ``key=value`` (``OPTIONS``); the transports' factory.

    ``python -m sim_backends.links.pty_server sim_backends.cpv_firmware:make_device seed=3`` serves
    one on a pty.  Raises ``ValueError`` with a one-line message for a bad option.
    """
    o = parse_options(args)
    settings = _settings(o)
    view = o.get("view", "left")
    viewpoint = _head_viewpoint(o["head"], view) if "head" in o else None
    return SimCpvFirmware(
        settings,
        seed=o.get("seed", 0),
        view=view,
        max_frame_rate_hz=o.get("max_frame_rate", o.get("frame_rate", DEFAULT_MAX_FRAME_RATE_HZ)),
        clock_offset_s=o.get("offset_s", 0.0),
        drift_ppm=o.get("drift_ppm", 0.0),
        serial=o.get("serial"),
        viewpoint=viewpoint,
    )


def _head_viewpoint(path: str, view: str) -> Callable[[float], tuple[float, NDArray[np.float64]]]:
    """Render through the mock rig head ``view`` whose angles another process publishes at ``path``.

    Each frame shows the scene at the loop time of its exposure, through the head's angles then
    (``AngleReader.angles_at``: the latest published record moved on at its rates).  The
    transport's clock must be the publisher's (both ``time.monotonic``).  The publisher writes
    the head's starting angles before the board is started.
    """
    from drivers.geometry import camera_matrix
    from sim_backends.head_angles import AngleReader

    if view not in MOCK_MOUNTS:
        raise ValueError(f"head= needs a mock rig view ({', '.join(sorted(MOCK_MOUNTS))}), not {view!r}")
    try:
        reader = AngleReader(path)
    except OSError as err:
        raise ValueError(f"head={path}: {err.strerror}") from None
    mount = ray_mount(MOCK_MOUNTS[view], MOCK_INTRINSICS)  # its camera_matrix is the ray basis

    def look(exposure_s: float) -> tuple[float, NDArray[np.float64]]:
        time, pan, tilt = reader.angles_at(exposure_s) or (0.0, 0.0, 0.0)
        return time, camera_matrix(mount, pan, tilt)[:3]

    return look


# ---------------------------------------------------------------------- command line


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(
        self, message: str
    ) -> Any:  # one line, no usage block (the CLI's contract: errors are one line)
        raise _UsageError(message)


def request_priority(priority: int) -> bool:
    """Run this thread (and threads it starts) at SCHED_FIFO ``priority``; False, with a warning, if refused.

    A board streaming at 1 kHz must start each frame within 0.75 ms of its being ready (C7.4: one
    period after exposure).  A process at normal priority beside CPU-bound ones is often woken
    several ms late, and the board drops those frames; at a real-time priority it wakes on time.  It
    needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least ``priority``; without, the board serves at
    normal priority.  The board uses ~15 % of a CPU at 1 kHz, far below the kernel's RT throttling.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as err:  # AttributeError: no sched_setscheduler on this OS
        print(
            f"gazeloop sim cpv: warning: SCHED_FIFO priority {priority} not available ({err});"
            " serving at normal priority",
            file=sys.stderr,
        )
        return False
    return True


def serve(argv: list[str]) -> int:
    """``gazeloop sim cpv --pty | --tcp HOST:PORT [key=value ...] [--rate B/s | --baud N] ...``.

    Prints the device path (pty) or ``socket://HOST:PORT`` on one line, serves a fresh board per host
    session until SIGINT, SIGTERM or SIGHUP (returns 128 + its number) or stdin EOF with
    ``--stdin-eof-stops`` (returns 0).  A bad option
    prints one line ``gazeloop sim cpv: error: ...`` on stderr and returns 2.  ``--priority N``
    serves at SCHED_FIFO priority N (``request_priority``).
    """
    parser = _Parser(prog="gazeloop sim cpv", description="Serve a simulated CPV board (SPEC.md v1).")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    where.add_argument("--tcp", metavar="HOST:PORT", help="serve on a TCP port (0: pick one)")
    rate = parser.add_mutually_exclusive_group()
    rate.add_argument("--rate", type=float, help="device -> host link rate, bytes/s (unlimited)")
    rate.add_argument("--baud", type=int, help="device -> host rate of a UART at this baud rate (8N1)")
    parser.add_argument("--rx-rate", type=float, help="host -> device link rate, bytes/s (unlimited)")
    parser.add_argument("--symlink", help="with --pty: keep a stable symlink to the pty here")
    parser.add_argument("--stdin-eof-stops", action="store_true", help="also stop when stdin closes")
    parser.add_argument(
        "--priority",
        type=int,
        default=0,
        help="serve at this SCHED_FIFO priority, 1-99 (0: normal scheduling); if refused, a warning",
    )
    parser.add_argument("options", nargs="*", help="device options key=value: " + ", ".join(OPTIONS))
    try:
        ns = parser.parse_intermixed_args(argv)
        options = tuple(ns.options)
        make_device(*options)  # fail now, with one line, rather than at the first host session
        host, port = "", 0
        if ns.tcp is not None:
            host, sep, port_text = ns.tcp.rpartition(":")
            if not sep or not host or not port_text.isdigit() or not 0 <= int(port_text) <= 0xFFFF:
                raise _UsageError(f"--tcp expects HOST:PORT, got {ns.tcp!r}")
            port = int(port_text)
        if ns.baud is not None and ns.baud <= 0:
            raise _UsageError("--baud must be > 0")
        if not 0 <= ns.priority <= 99:
            raise _UsageError(f"--priority must be 0 (normal scheduling) or 1-99, got {ns.priority}")
    except (_UsageError, ValueError) as err:
        print(f"gazeloop sim cpv: error: {err}", file=sys.stderr)
        return 2
    from sim_backends.links.rate import uart_rate  # the transports are imported on demand

    tx_rate = uart_rate(ns.baud) if ns.baud is not None else ns.rate

    def factory() -> SimCpvFirmware:
        return make_device(*options)

    if ns.priority:
        request_priority(ns.priority)
    try:
        if ns.pty:
            from sim_backends.links.pty_server import serve_pty

            stopped_by = serve_pty(
                factory,
                rate=tx_rate,
                rx_rate=ns.rx_rate,
                symlink=ns.symlink,
                stdin_eof_stops=ns.stdin_eof_stops,
            )
        else:
            from sim_backends.links.tcp_server import serve_tcp

            stopped_by = serve_tcp(
                factory, host, port, rate=tx_rate, rx_rate=ns.rx_rate, stdin_eof_stops=ns.stdin_eof_stops
            )
    except OSError as err:  # e.g. the port is taken
        print(f"gazeloop sim cpv: error: {err}", file=sys.stderr)
        return 1
    return exit_status(stopped_by)
