"""``gazeloop sim pantilt``: simulated CiA 402 pan-tilt drives behind a simulated slcan adapter on a pty.

    gazeloop sim pantilt --slcan-pty [--nodes 1,2,3,4] [--symlink PATH]
                         [--heartbeat-lost NODE] [--tpdo-drop NODE:P] [--tpdo-delay NODE:SYNCS]
                         [--bus-off NODE] [--seed N] [--malformed-every N]

prints the pty's path (or ``--symlink``) on stdout, one line, then serves until Ctrl-C,
SIGTERM or SIGHUP.  Point the loop or the conformance suite at it with
``can://slcan/<path>?bitrate=1000000``: the host goes through python-can's own slcan driver
and a real serial link; the adapter process hosts one ``SimDrive`` per node on its internal
bus (``sim_backends.links.slcan_pty``, ``sim_backends.cia402``).  The default nodes are the
mock rig's: left head 1 (pan) and 2 (tilt), right head 3 and 4.  The fault options start a
drive with that standing fault (``FaultSettings``), for trying a host's watchdogs.
``--malformed-every N`` makes the adapter follow every N-th frame to the host with a line that is
no slcan frame (``sim_backends.links.slcan.MALFORMED_LINES``), for trying that a host drops them.
Exit status 128 + the signal's number after a stop signal (143 for SIGTERM), 0 after stdin EOF
(``--stdin-eof-stops``), 2 for bad options (one line on stderr).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Iterator, Sequence
from dataclasses import replace

from sim_backends.cia402 import AxisPhysics, DriveRack, FaultSettings
from sim_backends.cia402.direct_link import DirectLink
from sim_backends.links._server import exit_status
from sim_backends.links.slcan_pty import serve_slcan_pty

DEFAULT_NODES = (1, 2, 3, 4)


def _nodes(text: str) -> tuple[int, ...]:
    try:
        nodes = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of node ids") from None
    if not nodes or any(not 1 <= n <= 127 for n in nodes) or len(set(nodes)) != len(nodes):
        raise argparse.ArgumentTypeError(f"{text!r}: node ids must be distinct, in 1..127")
    return nodes


def _pair(text: str, kind: type[float] | type[int]) -> tuple[int, float]:
    node, sep, value = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return int(node), kind(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not NODE:VALUE") from None


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number >= 0")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gazeloop sim pantilt", description="Serve simulated CiA 402 drives behind an slcan pty."
    )
    parser.add_argument(
        "--slcan-pty", action="store_true", required=True, help="serve them behind a simulated slcan adapter"
    )
    parser.add_argument("--nodes", type=_nodes, default=DEFAULT_NODES, help="node ids (1,2,3,4)")
    parser.add_argument("--symlink", help="keep a stable symlink to the pty here (printed instead)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the TPDO drop draws (0)")
    parser.add_argument("--heartbeat-lost", type=int, action="append", default=[], metavar="NODE")
    parser.add_argument("--bus-off", type=int, action="append", default=[], metavar="NODE")
    parser.add_argument(
        "--tpdo-drop", type=lambda t: _pair(t, float), action="append", default=[], metavar="NODE:P"
    )
    parser.add_argument(
        "--tpdo-delay", type=lambda t: _pair(t, int), action="append", default=[], metavar="NODE:SYNCS"
    )
    parser.add_argument(
        "--malformed-every",
        type=_non_negative,
        default=0,
        metavar="N",
        help="the adapter sends a malformed line after every N-th frame (0: never)",
    )
    parser.add_argument("--stdin-eof-stops", action="store_true", help=argparse.SUPPRESS)
    return parser


def fault_settings(ns: argparse.Namespace) -> dict[int, FaultSettings]:
    """The standing faults the options ask for, by node; ``ValueError`` for an unknown node."""
    faults: dict[int, FaultSettings] = {}

    def change(node: int, **values: object) -> None:
        if node not in ns.nodes:
            raise ValueError(f"node {node} is not one of the served nodes {list(ns.nodes)}")
        faults[node] = replace(faults.get(node, FaultSettings(seed=ns.seed)), **values)

    for node in ns.heartbeat_lost:
        change(node, heartbeat_lost=True)
    for node in ns.bus_off:
        change(node, bus_off=True)
    for node, p in ns.tpdo_drop:
        change(node, tpdo_drop_probability=p)
    for node, syncs in ns.tpdo_delay:
        change(node, tpdo_delay_syncs=int(syncs))
    return faults


@contextlib.contextmanager
def _drives_on_a_direct_link(nodes: Sequence[int], faults: dict[int, FaultSettings]) -> Iterator[DirectLink]:
    """The adapter's internal bus: a ``DirectLink`` whose drives handle each frame in the adapter's
    own thread and push their answers to it (``push_to``).  A virtual bus would add a thread hop
    each way, a reader of the link's queue one back: a SYNC's TPDOs missed their cycle."""
    link = DirectLink()
    try:
        with DriveRack({n: AxisPhysics() for n in nodes}, bus=link.drives, faults=faults) as rack:
            link.attach(rack.network)
            yield link
    finally:
        link.close()


def serve(argv: Sequence[str]) -> int:
    """Parse ``argv`` and serve until stopped; the ``gazeloop sim pantilt`` entry point."""
    parser = _parser()
    try:
        ns = parser.parse_args(list(argv))
        faults = fault_settings(ns)
    except ValueError as err:  # a fault for a node not served, a probability out of range
        print(f"gazeloop sim pantilt: error: {err}", file=sys.stderr)
        return 2
    except SystemExit as exit_:
        return int(exit_.code or 0)

    with _drives_on_a_direct_link(ns.nodes, faults) as link:
        stopped_by = serve_slcan_pty(
            bus=link.host,
            bus_pushes=link.push_to,
            symlink=ns.symlink,
            stdin_eof_stops=ns.stdin_eof_stops,
            malformed_every=ns.malformed_every,
        )
    return exit_status(stopped_by)
