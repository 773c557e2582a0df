"""The host's side of one drive under test: the ``RemoteNode`` on the network, its recorder, the
report, and the helpers every step uses (recording checks, ``step``, SDO reads and writes, NMT).

``NodeSuiteBase`` is the base of the step mixins (``configuration``, ``pdo_mapping``,
``state_machine``, ``cyclic``, ``csp``, ``fault``) that ``runner.Cia402Conformance`` composes; a
step of one calls another's helpers through ``self`` (``_cyclic``, ``_to_switch_on_disabled``, ...).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.cia402.statemachine import POLL_S, State, decode_statusword
from drivers.errors import GazeloopError
from runtime.conformance.cia402.objects import (
    ABORT_NO_OBJECT,
    ABORT_NO_SUBINDEX,
    SYNC_COB_ID,
    drive_object_dictionary,
)
from runtime.conformance.cia402.options import SuiteOptions
from runtime.conformance.cia402.recording import _Recorder
from runtime.conformance.cia402_clauses import CLAUSES
from runtime.conformance.report import Check, ConformanceReport, Status

SUITE_NAME = "cia402-conformance"

# ---------------------------------------------------------------- the suite


class _Abort(Exception):
    """The run cannot go on (the node stopped answering, the bus failed); the message says why."""


@dataclass
class _Ctx:
    """What the run learnt, for the later steps."""

    csp: bool = False  # D3.1 passed
    heartbeat_s: float | None = None  # the configured heartbeat period
    pdo_ok: bool = False  # D4.1 and D4.2 passed
    saved: dict[tuple[int, int], int] = field(default_factory=dict)  # object -> value to restore
    host_sync_jitter_us: float = math.nan


class NodeSuiteBase:
    """What every step of ``Cia402Conformance`` works on: ``node``, ``rec``, ``ctx``, ``report``."""

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        options: SuiteOptions,
        *,
        device: str,
        suite: str = SUITE_NAME,
    ) -> None:
        self.network = network
        self.options = options.validate()
        self.node_id = node_id
        self.node = canopen.RemoteNode(node_id, drive_object_dictionary())
        network.add_node(self.node)
        self.rec = _Recorder(network, node_id)
        self.ctx = _Ctx()
        self.report = ConformanceReport(suite, device, [(c.id, c.title) for c in CLAUSES])
        self.report.properties["node"] = str(node_id)
        self.report.properties["loop period"] = f"{options.period_s * 1e6:g} us ({1 / options.period_s:g} Hz)"
        self._t0 = time.monotonic()

    def close(self) -> None:
        """Unsubscribe from the network (the caller disconnects it)."""
        self.rec.close()
        del self.network[self.node_id]

    # -- recording checks ---------------------------------------------------

    def check(self, name: str, clauses: Sequence[str], ok: bool, measured: str, problem: str = "") -> Check:
        return self.report.add(
            Check(
                name,
                tuple(clauses),
                Status.PASS if ok else Status.FAIL,
                measured,
                "" if ok else (problem or "failed"),
                time.monotonic() - self._t0,
            )
        )

    def _mark(self, status: Status, clauses: Sequence[str], reason: str) -> None:
        """A NOT_RUN / NOT_TESTABLE check for each of ``clauses`` that no check has judged yet."""
        judged = {c for check in self.report.checks for c in check.clause_ids}
        for cid in clauses:
            if cid not in judged:
                self.report.add(Check(reason, (cid,), status, reason, reason))

    def not_run(self, clauses: Sequence[str], reason: str) -> None:
        self._mark(Status.NOT_RUN, clauses, reason)

    def not_testable(self, clauses: Sequence[str], reason: str) -> None:
        self._mark(Status.NOT_TESTABLE, clauses, reason)

    @contextmanager
    def step(self, name: str, clauses: Sequence[str]) -> Iterator[None]:
        """A check's body: an SDO refusal fails ``clauses``, a missing answer is an error of them.

        A node that then does not answer a read of 0x1000 either has gone: ``_Abort``.
        """
        self._t0 = time.monotonic()
        try:
            yield
        except SdoAbortedError as err:
            self.report.add(
                Check(name, tuple(clauses), Status.FAIL, "", f"SDO abort: {err}", time.monotonic() - self._t0)
            )
        except SdoCommunicationError as err:
            self.report.add(
                Check(
                    name,
                    tuple(clauses),
                    Status.ERROR,
                    "",
                    f"no SDO answer: {err}",
                    time.monotonic() - self._t0,
                )
            )
            if not self.answers():
                raise _Abort(f"node {self.node_id} stopped answering SDO") from None
        except GazeloopError as err:  # a walk that stuck (DeviceTimeoutError, DeviceFaultError)
            self.report.add(
                Check(name, tuple(clauses), Status.FAIL, "", str(err), time.monotonic() - self._t0)
            )
        except can.CanError as err:
            raise _Abort(f"the CAN bus failed: {err}") from None

    def answers(self) -> bool:
        """Whether the node answers an SDO read of 0x1000 (an abort is an answer too).

        ``_Abort`` if the bus itself fails.
        """
        try:
            self.node.sdo[0x1000].raw  # noqa: B018 - the read is the probe
        except SdoAbortedError:
            return True
        except SdoCommunicationError:
            return False
        except can.CanError as err:
            raise _Abort(f"the CAN bus failed: {err}") from None
        return True

    # -- SDO helpers ----------------------------------------------------------

    def read(self, index: int, sub: int | None = None) -> int:
        obj = self.node.sdo[index] if sub is None else self.node.sdo[index][sub]
        return int(obj.raw)

    def write(self, index: int, value: int, sub: int | None = None) -> None:
        obj = self.node.sdo[index] if sub is None else self.node.sdo[index][sub]
        obj.raw = value

    def read_optional(self, index: int) -> int | None:
        """``read(index)``, None if the drive has no such object."""
        try:
            return self.read(index)
        except SdoAbortedError as err:
            if err.code in (ABORT_NO_OBJECT, ABORT_NO_SUBINDEX):
                return None
            raise

    def save(self, index: int, sub: int, value: int) -> None:
        """Remember an object's original value, restored when the run ends (the first one counts)."""
        self.ctx.saved.setdefault((index, sub), value)

    def statusword(self) -> tuple[int, State | None]:
        sw = self.read(0x6041)
        return sw, decode_statusword(sw)

    def await_state(self, goals: Sequence[State], timeout: float) -> tuple[int, State | None, float]:
        """Read the statusword until it shows one of ``goals`` or ``timeout`` s passed: (sw, state, s)."""
        t0 = time.monotonic()
        while True:
            sw, state = self.statusword()
            elapsed = time.monotonic() - t0
            if state in goals or elapsed > timeout:
                return sw, state, elapsed
            self.pause(POLL_S)

    def pause(self, seconds: float) -> None:
        """The pause between two statusword polls, with a SYNC first.

        The SYNC keeps the drive's clock going as a host's loop would: a CSP drive may run its stop
        ramps and fault reaction on SYNC (the simulated one does), so without it a quick stop or a
        fault reaction of a moving axis would never end.  The sleep only paces the polling.
        """
        self.network.send_message(SYNC_COB_ID, b"")
        time.sleep(seconds)

    def nmt(self, command: int) -> None:
        self.node.nmt.send_command(command)
