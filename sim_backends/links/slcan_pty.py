"""Run the simulated slcan adapter (``sim_backends.links.slcan``) as a process of its own.

``serve_slcan_pty`` runs it in the current process until SIGTERM or SIGINT
(or stdin EOF): the internal bus with ``on_bus``'s nodes, the adapter on a
new pty, the pty path printed on stdout.  Host opens and closes of the pty
do not end it (a host may reopen, as with an adapter that stays plugged in).
``spawn_slcan_pty`` starts that in a child process and yields the path.

Command line (what ``spawn_slcan_pty`` runs)::

    python -m sim_backends.links.slcan_pty [package.module:on_bus [ARG ...]]
        [--channel NAME] [--tx-queue FRAMES] [--malformed-every N] [--symlink PATH]
        [--stdin-eof-stops]

prints the pty path (or ``--symlink``) on stdout, one line, then serves
until SIGTERM or SIGINT (or, with ``--stdin-eof-stops``, until its stdin
closes, so it cannot outlive a parent that dies), and exits with status 0.
``on_bus`` is called as ``on_bus(bus, *ARGS)`` (the ``ARG``\\ s as strings)
and must return a context manager hosting nodes on ``bus``; without it the
bus has no other node.  Logs go to stderr: stdout carries only the path.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import cast

import can

from sim_backends.links._server import STOP_SIGNALS, exit_status, serve_until_stopped
from sim_backends.links.device import resolve_factory
from sim_backends.links.faults import LinkSchedule
from sim_backends.links.pty_server import DeviceProcess, spawn_device_process
from sim_backends.links.slcan import DEFAULT_TX_QUEUE_FRAMES, OnBus, SlcanPtyServer, virtual_can


def serve_slcan_pty(
    on_bus: OnBus | None = None,
    *,
    channel: str | None = None,
    tx_queue_frames: int = DEFAULT_TX_QUEUE_FRAMES,
    link: LinkSchedule | None = None,
    symlink: str | os.PathLike[str] | None = None,
    on_ready: Callable[[str], None] | None = None,
    stop_signals: Sequence[int] = STOP_SIGNALS,
    stdin_eof_stops: bool = False,
    bus: can.BusABC | None = None,
    bus_pushes: Callable[[Callable[[can.Message], None] | None], None] | None = None,
    malformed_every: int = 0,
) -> int | None:
    """Serve an slcan adapter on a new pty, ``on_bus``'s nodes on its internal bus, until stopped.

    ``on_bus(bus)`` is entered before the pty exists and exited after it is
    gone, so the nodes are up whenever a host can open the port.
    ``on_ready(path)`` is called once the pty exists (default: print the
    path on stdout, one line, flushed).  ``stop_signals`` get handlers that
    stop the server (restored on return), so this must run in the main thread
    unless ``stop_signals`` is empty.  ``channel``: see ``virtual_can``;
    ``link`` (an unplug schedule) and ``symlink``: see ``PtyServer``.  ``bus``: the
    internal bus, already with its nodes, instead of a ``virtual_can`` with ``on_bus``'s.
    ``bus_pushes(receiver)``: ``bus`` hands its frames to ``receiver`` itself (``DirectLink.push_to``)
    instead of being read by a thread of the server's (called with None once the server is gone).
    ``malformed_every``: the adapter follows every N-th frame to the host with a malformed line
    (``SlcanAdapter``; 0: never).
    Returns the stop signal's number (None after stdin EOF); errors of the server or the nodes
    propagate.
    """
    internal = contextlib.nullcontext(bus) if bus is not None else virtual_can(on_bus, channel=channel)
    pushed = bus_pushes is not None
    with internal as port:
        server = SlcanPtyServer(
            port,
            tx_queue_frames=tx_queue_frames,
            link=link,
            symlink=symlink,
            pushed=pushed,
            malformed_every=malformed_every,
        )
        if bus_pushes is not None:
            bus_pushes(server.from_bus)
        try:
            return serve_until_stopped(
                server,
                server.open,
                on_ready=on_ready,
                stop_signals=stop_signals,
                stdin_eof_stops=stdin_eof_stops,
            )
        finally:
            if bus_pushes is not None:
                bus_pushes(None)


def spawn_slcan_pty(
    on_bus: str | None = None,
    *on_bus_args: str,
    channel: str | None = None,
    tx_queue_frames: int | None = None,
    malformed_every: int | None = None,
    symlink: str | os.PathLike[str] | None = None,
    python: str = sys.executable,
    timeout: float = 10.0,
    cwd: str | os.PathLike[str] | None = None,
) -> contextlib.AbstractContextManager[DeviceProcess]:
    """``python -m sim_backends.links.slcan_pty on_bus ARGS...`` in a child; yields its ``DeviceProcess``.

    ``on_bus`` is ``"package.module:callable"``, importable in the child (from
    ``cwd``, or the installed packages).  The child stops at SIGTERM or when
    our end of its stdin closes, so it dies with this process however this
    process ends; leaving the ``with`` block sends SIGTERM and reaps it
    (``spawn_device_process`` says what is raised if it misbehaves or
    exits with a non-zero status, which a killed child does).
    """
    argv = [python, "-m", "sim_backends.links.slcan_pty"]
    if on_bus is not None:
        argv += [on_bus, *on_bus_args]
    elif on_bus_args:
        raise ValueError("on_bus_args given without on_bus")
    if channel is not None:
        argv += ["--channel", channel]
    if tx_queue_frames is not None:
        argv += ["--tx-queue", str(tx_queue_frames)]
    if malformed_every is not None:
        argv += ["--malformed-every", str(malformed_every)]
    if symlink is not None:
        argv += ["--symlink", os.fspath(symlink)]
    argv.append("--stdin-eof-stops")
    return spawn_device_process(argv, timeout=timeout, cwd=cwd)


def main(argv: Sequence[str] | None = None) -> int:
    """The command line described in the module docstring; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m sim_backends.links.slcan_pty",
        description="Serve a simulated slcan (Lawicel) USB-CAN adapter on a pty.",
    )
    parser.add_argument("on_bus", nargs="?", help="package.module:callable(bus, *args) -> context manager")
    parser.add_argument("args", nargs="*", help="on_bus arguments, as strings")
    parser.add_argument("--channel", help="name of the internal virtual CAN channel")
    parser.add_argument("--tx-queue", type=int, default=DEFAULT_TX_QUEUE_FRAMES, help="TX queue, in lines")
    parser.add_argument(
        "--malformed-every", type=int, default=0, metavar="N", help="a malformed line after every N-th frame"
    )
    parser.add_argument("--symlink", help="keep a stable symlink to the pty here (printed instead)")
    parser.add_argument("--stdin-eof-stops", action="store_true", help="stop when stdin is closed")
    ns = parser.parse_intermixed_args(argv)
    if ns.args and ns.on_bus is None:
        parser.error("arguments given without on_bus")
    if ns.tx_queue < 1:
        parser.error("--tx-queue must be >= 1")
    if ns.malformed_every < 0:
        parser.error("--malformed-every must be >= 0")
    on_bus: OnBus | None = None
    if ns.on_bus is not None:
        try:
            factory = resolve_factory(ns.on_bus)
        except (ValueError, ImportError, AttributeError, TypeError) as err:
            parser.error(f"cannot load on_bus: {err}")
        args = tuple(ns.args)

        def on_bus(bus: can.BusABC) -> contextlib.AbstractContextManager[object]:
            # resolve_factory is typed for device factories; this one returns a context manager.
            return cast(contextlib.AbstractContextManager[object], factory(bus, *args))

    try:
        stopped_by = serve_slcan_pty(
            on_bus,
            channel=ns.channel,
            tx_queue_frames=ns.tx_queue,
            malformed_every=ns.malformed_every,
            symlink=ns.symlink,
            stdin_eof_stops=ns.stdin_eof_stops,
        )
    except BrokenPipeError:
        # stdout closed under us before the path was printed: nobody to serve.
        return 1
    return exit_status(stopped_by)


if __name__ == "__main__":
    sys.exit(main())
