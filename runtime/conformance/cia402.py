"""Conformance of CANopen CiA 402 servo drives, tested from the host over their CAN bus.

``run_cia402_conformance("can://INTERFACE/CHANNEL?node=N[&node=M...]")`` opens the bus
(``drivers.cia402.address``), plays the host's part with the canopen library (a ``Network``, one
``RemoteNode`` per drive on an object dictionary built here, ``node.nmt``, ``node.sdo``,
``node.rpdo``/``node.tpdo``, ``node.emcy``) and returns one ``ConformanceReport`` per node, with a
verdict for every clause of ``runtime.conformance.cia402_clauses``.  ``main`` is the
``gazeloop conformance`` command for ``can://`` addresses.

How a run goes, per node, in this order (each step names the clauses it tests):

1. NMT reset communication, boot-up (D1.1); identity (D2); the host's configuration by SDO, each
   value written and read back (D3: CSP mode, interpolation period, position limits around the
   present position, heartbeat time); the heartbeat at that period (D1.2) and through NMT start,
   stop and pre-operational (D1.3).
2. PDO remap by the CiA 301 sequence, read back (D4.1, D4.2); the state machine walked by SDO
   controlwords, one transition per clause, the statusword decoded after each (D5.1-D5.6).
3. NMT operational: a burst of SYNCs, each answered by TPDO1 and TPDO2 (D4.3); then the CSP run
   at the loop rate: the host sends RPDO1 (controlword, target) and a SYNC at absolute deadlines,
   enables the drive by RPDO, holds, runs a raised-cosine trajectory, holds, disables (D6, D7).
4. A provoked fault: a tiny following error window (0x6065/0x6066) and a target step beyond it
   (D8.1), then the fault reset (D5.7, D8.2).  A drive that does not fault makes these clauses
   "not testable from host", with the reason: the suite cannot make it fault.

Whatever happens (a failed clause, a drive that stops answering, Ctrl-C) the drive is left in
NMT pre-operational and 'switch on disabled', with the objects the suite narrowed for its tests
(0x607D, 0x6065, 0x6066) restored; the table says where it was left.

Judging.  The timing of heartbeats and PDOs is measured on the time stamps of the received
frames against the host time taken just before each SYNC is sent: both are on the wall clock
(``time.time``) with python-can's socketcan, slcan and virtual interfaces.  A TPDO answers the
last SYNC sent before it arrived, unless that SYNC got two and the one before none (then the
first answered the earlier SYNC: it was late, or the host, catching up a late cycle, sent the
next SYNC early); it is late when it arrives after the next SYNC and a period after its own (a
host that sent the next SYNC late does not make it late).  Link-level faults
are judged once: lost TPDOs fail D4.3 and D7.1, late ones D7.2; the CSP clauses judge only the
TPDOs that arrived, so a lossy bus does not fail the following error by accident.  A drive that
sends every TPDO one SYNC late cannot be told by timing from one that answers at once: it shows
as a longer setpoint -> position delay (D6.2) and, when the SYNCs stop, as the last SYNC's answer
missing (D4.3).
"""

from __future__ import annotations

import bisect
import contextlib
import itertools
import logging
import math
import statistics
import struct
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from urllib.parse import parse_qsl

import can
import canopen
from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable, datatypes
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.cia402.address import CanAddress, open_bus, parse_can_address
from drivers.cia402.emcy import Emcy
from drivers.cia402.statemachine import (
    DISABLE_VOLTAGE,
    ENABLE_OPERATION,
    FAULT_RESET,
    FAULT_STATES,
    POLL_S,
    QUICK_STOP,
    SHUTDOWN,
    STATUS_FAULT,
    SWITCH_ON,
    State,
    decode_statusword,
    next_command,
    walk,
)
from drivers.errors import ConfigurationError, DeviceNotFoundError, GazeloopError, LinkBrokenError
from drivers.registry import DeviceAddress, parse_address
from runtime.clock import RealTimeClock
from runtime.conformance.cia402_clauses import (
    BOOT_UP_S,
    CLAUSES,
    FAULT_REPORT_S,
    FAULT_STEP_COUNTS,
    FAULT_TIMEOUT_MS,
    FAULT_WINDOW_COUNTS,
    HEARTBEAT_INTERVALS,
    HEARTBEAT_MAX_FACTOR,
    HEARTBEAT_MEAN_TOLERANCE,
    HEARTBEAT_SLACK_S,
    IN_CYCLE_FRACTION,
    MAX_DELAY_CYCLES,
    MAX_FOLLOWING_ERROR_COUNTS,
    NMT_STATE_PERIODS,
    PDO_CHECK_SYNCS,
    POSITION_AGREEMENT_COUNTS,
    STATE_TRANSITION_S,
)
from runtime.conformance.report import Check, ConformanceReport, Status, format_table, junit_tree, write_junit

SUITE_NAME = "cia402-conformance"

# NMT commands (CiA 301) and the heartbeat states they lead to
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x82
HB_BOOT_UP, HB_STOPPED, HB_OPERATIONAL, HB_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
SYNC_COB_ID = 0x080
PDO_NOT_VALID = 1 << 31
ABORT_NO_OBJECT = 0x06020000
ABORT_NO_SUBINDEX = 0x06090011
MODE_CSP = 8
CSP_SUPPORTED_BIT = 1 << 7  # 0x6502

RPDO1_OBJECTS = ((0x6040, 0, 16), (0x607A, 0, 32))
TPDO1_OBJECTS = ((0x6041, 0, 16), (0x6064, 0, 32))
TPDO2_OBJECTS = ((0x606C, 0, 32),)

PDO_CHECK_PERIOD_S = 0.005  # D4.3 checks the mapping, not the timing: a relaxed SYNC rate
HOLD_CYCLES = 10  # setpoint held before and after the trajectory
DRAIN_S = 0.02  # wait for the TPDOs of the last SYNCs, beyond three periods
MAX_DELAY_SEARCH = 20  # cycles searched for the setpoint -> position delay


# ---------------------------------------------------------------- options and addresses


@dataclass(frozen=True)
class SuiteOptions:
    """What the command line sets: the loop, the test trajectory and the CSP limits."""

    period_s: float = 0.001  # SYNC period of the CSP run (the loop rate)
    duration_s: float = 1.0  # length of the test trajectory
    amplitude_counts: int = 2000  # travel of the trajectory (raised cosine, out and back)
    heartbeat_ms: int = 100  # written to 0x1017
    max_following_error_counts: int = MAX_FOLLOWING_ERROR_COUNTS
    max_delay_cycles: int = MAX_DELAY_CYCLES

    def validate(self) -> SuiteOptions:
        """Raise ``ConfigurationError`` naming the first bad option; returns self."""
        if not 100e-6 <= self.period_s <= 0.1:
            raise ConfigurationError(f"--period must lie in [0.0001, 0.1] s, got {self.period_s:g}")
        if not 0 < self.duration_s <= 60:
            raise ConfigurationError(f"--duration must lie in (0, 60] s, got {self.duration_s:g}")
        if self.duration_s / self.period_s < 10:
            raise ConfigurationError("--duration must cover at least 10 periods")
        if not 1 <= self.amplitude_counts <= 1_000_000:
            raise ConfigurationError(
                f"--amplitude must lie in 1..1000000 counts, got {self.amplitude_counts}"
            )
        if not 1 <= self.heartbeat_ms <= 0xFFFF:
            raise ConfigurationError(f"--heartbeat-ms must lie in 1..65535, got {self.heartbeat_ms}")
        if self.max_following_error_counts < 0:
            raise ConfigurationError("--max-following-error must be >= 0")
        if not 0 <= self.max_delay_cycles <= MAX_DELAY_SEARCH:
            raise ConfigurationError(f"--max-delay must lie in 0..{MAX_DELAY_SEARCH} cycles")
        interpolation_period(self.period_s)
        return self


def parse_conformance_address(text: str) -> tuple[CanAddress, tuple[int, ...]]:
    """``can://INTERFACE/CHANNEL?node=N[&node=M...]&...`` -> (the bus address, the node ids).

    ``node`` may repeat (``drivers.registry.parse_address`` keeps one value per key, and
    ``parse_can_address`` refuses keys that are not Bus parameters, so it is taken out here); the
    other options go to ``parse_can_address``.  ``ConfigurationError`` for a malformed address, a
    missing, repeated or out-of-range node id.
    """
    address = parse_address(text)
    query = text.partition("?")[2]
    pairs = parse_qsl(query, keep_blank_values=True)
    nodes: list[int] = []
    for key, value in pairs:
        if key != "node":
            continue
        try:
            node = int(value, 0)
        except ValueError:
            raise ConfigurationError(f"{text!r}: node must be an integer, got {value!r}") from None
        if not 1 <= node <= 127:
            raise ConfigurationError(f"{text!r}: node {node} is outside 1..127")
        if node in nodes:
            raise ConfigurationError(f"{text!r}: node {node} is given twice")
        nodes.append(node)
    if not nodes:
        raise ConfigurationError(f"{text!r}: name the drive(s) to test with ?node=N[&node=M...]")
    options = {k: v for k, v in pairs if k != "node"}
    can_address = parse_can_address(DeviceAddress(address.scheme, address.target, options, text))
    return can_address, tuple(nodes)


# ---------------------------------------------------------------- the object dictionary


def drive_object_dictionary() -> ObjectDictionary:
    """The objects of a CiA 402 drive this suite uses, as a master's dictionary for ``RemoteNode``.

    Built here rather than loaded from a vendor's EDS: the suite tests what the profile requires,
    whatever else a drive has.  PDO channels 1-4 (communication sub 0-2, mapping sub 0-8).
    """
    od = ObjectDictionary()

    def var(name: str, index: int, sub: int, kind: int, access: str) -> ODVariable:
        v = ODVariable(name, index, sub)
        v.data_type, v.access_type = kind, access
        return v

    def record(name: str, index: int, members: Sequence[tuple[str, int, str]]) -> None:
        rec = ODRecord(name, index)
        for sub, (member, kind, access) in enumerate(members):
            rec.add_member(var(member, index, sub, kind, access))
        od.add_object(rec)

    u8, u16, u32 = datatypes.UNSIGNED8, datatypes.UNSIGNED16, datatypes.UNSIGNED32
    i8, i16, i32 = datatypes.INTEGER8, datatypes.INTEGER16, datatypes.INTEGER32
    for name, index, kind, access in (
        ("Device type", 0x1000, u32, "ro"),
        ("Error register", 0x1001, u8, "ro"),
        ("Producer heartbeat time", 0x1017, u16, "rw"),
        ("Error code", 0x603F, u16, "ro"),
        ("Controlword", 0x6040, u16, "rw"),
        ("Statusword", 0x6041, u16, "ro"),
        ("Quick stop option code", 0x605A, i16, "rw"),
        ("Modes of operation", 0x6060, i8, "rw"),
        ("Modes of operation display", 0x6061, i8, "ro"),
        ("Position actual value", 0x6064, i32, "ro"),
        ("Following error window", 0x6065, u32, "rw"),
        ("Following error time out", 0x6066, u16, "rw"),
        ("Velocity actual value", 0x606C, i32, "ro"),
        ("Target position", 0x607A, i32, "rw"),
        ("Supported drive modes", 0x6502, u32, "ro"),
    ):
        od.add_object(var(name, index, 0, kind, access))
    record(
        "Identity object",
        0x1018,
        [("Highest sub-index", u8, "ro")]
        + [(n, u32, "ro") for n in ("Vendor-ID", "Product code", "Revision number", "Serial number")],
    )
    record(
        "Software position limit",
        0x607D,
        [("Highest sub-index", u8, "ro"), ("Min", i32, "rw"), ("Max", i32, "rw")],
    )
    record(
        "Interpolation time period",
        0x60C2,
        [("Highest sub-index", u8, "ro"), ("Value", u8, "rw"), ("Index", i8, "rw")],
    )
    for n in range(4):
        for comm, mapping, kind in ((0x1400, 0x1600, "RPDO"), (0x1800, 0x1A00, "TPDO")):
            record(
                f"{kind}{n + 1} communication parameter",
                comm + n,
                [("Highest sub-index", u8, "ro"), ("COB-ID", u32, "rw"), ("Transmission type", u8, "rw")],
            )
            record(
                f"{kind}{n + 1} mapping parameter",
                mapping + n,
                [("Number of mapped objects", u8, "rw")]
                + [(f"Mapped object {i}", u32, "rw") for i in range(1, 9)],
            )
    return od


def interpolation_period(period_s: float) -> tuple[int, int]:
    """``period_s`` as 0x60C2 (value 1..255, index -7..0, period = value * 10^index s), exactly.

    ``ConfigurationError`` if no such pair is exact to 1 ns (e.g. 1/3 ms).
    """
    for index in range(0, -8, -1):
        value = round(period_s / 10.0**index)
        if 1 <= value <= 255 and abs(value * 10.0**index - period_s) < 1e-9:
            return value, index
    raise ConfigurationError(f"--period {period_s:g} s is not value * 10^index s with value 1..255 (0x60C2)")


# ---------------------------------------------------------------- recording


class _Recorder:
    """Heartbeats and TPDO1/TPDO2 of one node, each with its frame's time stamp, in arrival order."""

    def __init__(self, network: canopen.Network, node_id: int) -> None:
        self._network = network
        self._cond = threading.Condition()
        self.heartbeats: list[tuple[float, int]] = []  # (time, state without the toggle bit)
        self.tpdo1: list[tuple[float, bytes]] = []
        self.tpdo2: list[tuple[float, bytes]] = []
        self._subscriptions = (
            (0x700 + node_id, self._on_heartbeat),
            (0x180 + node_id, self._on_tpdo1),
            (0x280 + node_id, self._on_tpdo2),
        )
        for cob_id, callback in self._subscriptions:
            network.subscribe(cob_id, callback)

    def _append(self, items: list, item: tuple) -> None:
        with self._cond:
            items.append(item)
            self._cond.notify_all()

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if data:
            self._append(self.heartbeats, (timestamp, data[0] & 0x7F))

    def _on_tpdo1(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._append(self.tpdo1, (timestamp, bytes(data)))

    def _on_tpdo2(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._append(self.tpdo2, (timestamp, bytes(data)))

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait until ``predicate()`` (called under the recorder's lock) holds; False after ``timeout`` s."""
        with self._cond:
            return self._cond.wait_for(predicate, max(timeout, 0.0))

    def first_state(self, since: int, state: int) -> float | None:
        """Time stamp of the first heartbeat from index ``since`` on that shows ``state``."""
        return next((t for t, s in self.heartbeats[since:] if s == state), None)

    def close(self) -> None:
        for cob_id, callback in self._subscriptions:
            self._network.unsubscribe(cob_id, callback)


def _tpdo1_fields(data: bytes) -> tuple[int, int] | None:
    """(statusword, position) of a TPDO1 payload, None if it is shorter than the mapping."""
    return struct.unpack_from("<Hi", data) if len(data) >= 6 else None


@dataclass
class CyclicRun:
    """One run of the SYNC loop: what was sent each cycle, and the TPDOs received for it."""

    period_s: float
    sync_at: list[float] = field(default_factory=list)  # host time just before each SYNC
    tpdo1: list[tuple[float, bytes]] = field(default_factory=list)
    tpdo2: list[tuple[float, bytes]] = field(default_factory=list)

    def per_cycle(self, frames: Sequence[tuple[float, bytes]]) -> list[list[tuple[float, bytes]]]:
        """``frames`` by the cycle of the last SYNC sent before each arrived (earlier ones dropped)."""
        out: list[list[tuple[float, bytes]]] = [[] for _ in self.sync_at]
        for frame in frames:
            k = bisect.bisect_right(self.sync_at, frame[0]) - 1
            if k >= 0:
                out[k].append(frame)
        return out

    def answers(self, frames: Sequence[tuple[float, bytes]]) -> list[list[tuple[float, bytes]]]:
        """``frames`` as the answers of each SYNC, in order.

        Each frame goes to the last SYNC sent before it arrived; then, where a SYNC got none and the
        next one more than one, the first of those moves back: it answered the earlier SYNC and
        arrived after the next one was sent (late, or the host sent that SYNC early, catching up).
        """
        out = self.per_cycle(frames)
        moved = True
        while moved:
            moved = False
            for k in range(len(out) - 1, 0, -1):
                if len(out[k]) > 1 and not out[k - 1]:
                    out[k - 1].append(out[k].pop(0))
                    moved = True
        return out

    def due(self, k: int) -> float:
        """When the answer to SYNC ``k`` is late: after the next SYNC, or a period after SYNC ``k``
        where the host, catching up, sent the next one early."""
        nominal = self.sync_at[k] + self.period_s
        return max(self.sync_at[k + 1], nominal) if k + 1 < len(self.sync_at) else nominal

    def positions(self) -> list[int | None]:
        """Per cycle the position of its TPDO1 (None if it got none, or more than one)."""
        out: list[int | None] = []
        for frames in self.answers(self.tpdo1):
            fields = _tpdo1_fields(frames[0][1]) if len(frames) == 1 else None
            out.append(None if fields is None else fields[1])
        return out


# ---------------------------------------------------------------- statistics


def _pct(values: Sequence[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def _rms(values: Sequence[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else math.nan


def _errors_at(targets: Sequence[int], positions: Sequence[int | None], start: int, delay: int) -> list[int]:
    """target[k] - position[k + delay] for the trajectory cycles k from ``start`` that have both."""
    out = []
    for k, target in enumerate(targets):
        j = start + k + delay
        if j < len(positions) and positions[j] is not None:
            out.append(target - positions[j])
    return out


def estimate_delay(
    targets: Sequence[int], positions: Sequence[int | None], start: int, max_delay: int = MAX_DELAY_SEARCH
) -> tuple[int, list[int]]:
    """The delay (cycles) at which ``positions`` best follow ``targets`` (least rms), and the errors there.

    ``targets`` are the setpoints of cycles ``start, start + 1, ...``; ``positions`` is per cycle
    of the whole run.  Delays with less than half the targets matched are not considered.
    """
    best: tuple[float, int, list[int]] | None = None
    for delay in range(max_delay + 1):
        errors = _errors_at(targets, positions, start, delay)
        if len(errors) * 2 < len(targets):
            continue
        rms = _rms(errors)
        if best is None or rms < best[0]:
            best = (rms, delay, errors)
    if best is None:
        return -1, []
    return best[1], best[2]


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


class Cia402Conformance:
    """The suite for one node on an open, connected ``Network``; ``run()`` fills and returns ``report``."""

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

    # -- the run --------------------------------------------------------------

    def probe(self) -> None:
        """Raise ``DeviceNotFoundError`` if nothing of the node is heard: no SDO answer, no heartbeat."""
        try:
            if self.answers() or self.rec.heartbeats:
                return
        except _Abort as err:
            raise LinkBrokenError(f"{self.report.device}: {err}") from None
        raise DeviceNotFoundError(
            f"{self.report.device}: no CANopen node {self.node_id} answers"
            " (no SDO answer to 0x1000, no heartbeat)"
        )

    def run(self) -> ConformanceReport:
        """Every step in order (module docstring); the drive is left safe whatever happens."""
        started = time.monotonic()
        try:
            self._boot_up()
            self._identity()
            self._configure()
            self._heartbeat()
            self._pdo_mapping()
            self._state_machine()
            self._operational()
        except _Abort as err:
            self.report.fatal = str(err)
        except can.CanError as err:
            self.report.fatal = f"the CAN bus failed: {err}"
        finally:
            self._leave()
            self.report.duration_s = time.monotonic() - started
        return self.report

    # 1 ---------------------------------------------------------------- NMT, identity, configuration

    def _boot_up(self) -> None:
        with self.step("boot-up after NMT reset communication", ("D1.1",)):
            mark = len(self.rec.heartbeats)
            sent = time.time()
            self.nmt(NMT_RESET_COMMUNICATION)
            self.rec.wait_for(lambda: self.rec.first_state(mark, HB_BOOT_UP) is not None, BOOT_UP_S)
            at = self.rec.first_state(mark, HB_BOOT_UP)
            self.check(
                "boot-up after NMT reset communication",
                ("D1.1",),
                at is not None,
                f"boot-up {(at - sent) * 1e3:.1f} ms after reset communication"
                if at is not None
                else f"no boot-up within {BOOT_UP_S:g} s",
                f"no boot-up message within {BOOT_UP_S:g} s of NMT reset communication",
            )

    def _identity(self) -> None:
        with self.step("device type", ("D2.1",)):
            device_type = self.read(0x1000)
            self.report.properties["device type"] = f"0x{device_type:08X}"
            profile = device_type & 0xFFFF
            self.check(
                "device type",
                ("D2.1",),
                profile == 0x0192,
                f"0x1000 = 0x{device_type:08X} (profile {profile},"
                f" additional information 0x{device_type >> 16:04X})",
                f"device profile {profile}, not 402",
            )
        with self.step("identity object", ("D2.2",)):
            count = self.read(0x1018, 0)
            names = ("vendor", "product", "revision", "serial")
            values = [f"{name} 0x{self.read(0x1018, i):08X}" for i, name in enumerate(names[:count], 1)]
            text = ", ".join(values)
            self.report.properties["identity"] = text
            self.check(
                "identity object",
                ("D2.2",),
                count >= 4,
                f"0x1018 sub 0 = {count}: {text}",
                f"0x1018 has {count} entries, not 4",
            )

    def _configure(self) -> None:
        opts = self.options
        with self.step("CSP mode", ("D3.1",)):
            modes = self.read(0x6502)
            if not modes & CSP_SUPPORTED_BIT:
                self.check(
                    "CSP mode", ("D3.1",), False, f"0x6502 = 0x{modes:08X}", "0x6502 bit 7 (CSP) is clear"
                )
            else:
                self.write(0x6060, MODE_CSP)
                back = self.read(0x6060)
                display = self._await_mode(MODE_CSP)
                self.ctx.csp = back == MODE_CSP and display == MODE_CSP
                self.check(
                    "CSP mode",
                    ("D3.1",),
                    self.ctx.csp,
                    f"0x6502 = 0x{modes:08X}; 0x6060 <- 8, reads {back}; 0x6061 shows {display}",
                    f"0x6060 reads {back} and 0x6061 shows {display} after writing 8",
                )
        with self.step("interpolation period", ("D3.2",)):
            value, index = interpolation_period(opts.period_s)
            self.write(0x60C2, value, 1)
            self.write(0x60C2, index, 2)
            back = (self.read(0x60C2, 1), self.read(0x60C2, 2))
            self.check(
                "interpolation period",
                ("D3.2",),
                back == (value, index),
                f"0x60C2 <- {value} x 10^{index} s, reads {back[0]} x 10^{back[1]} s",
                f"0x60C2 reads {back} after writing {(value, index)}",
            )
        with self.step("software position limits", ("D3.3",)):
            self._position_limits()
        with self.step("heartbeat time", ("D3.4",)):
            self.write(0x1017, opts.heartbeat_ms)
            back = self.read(0x1017)
            self.ctx.heartbeat_s = back / 1e3 if back else None
            self.report.properties["heartbeat"] = f"{back} ms"
            self.check(
                "heartbeat time",
                ("D3.4",),
                back == opts.heartbeat_ms,
                f"0x1017 <- {opts.heartbeat_ms} ms, reads {back} ms",
                f"0x1017 reads {back} after writing {opts.heartbeat_ms}",
            )

    def _await_mode(self, mode: int) -> int:
        """0x6061 once it shows ``mode`` (a mode change may take the drive a moment), or after the timeout."""
        t0 = time.monotonic()
        while (display := self.read(0x6061)) != mode and time.monotonic() - t0 < STATE_TRANSITION_S:
            time.sleep(POLL_S)
        return display

    def _position_limits(self) -> None:
        """Write limits around the present position, wide enough for every motion of the run.

        Inside the drive's own limits where it has valid ones (min < max), so the test never widens
        a real head's travel; the originals are restored when the run ends.
        """
        position = self.read(0x6064)
        lo0, hi0 = self.read(0x607D, 1), self.read(0x607D, 2)
        margin = 8 * (self.options.amplitude_counts + FAULT_STEP_COUNTS)
        lo, hi = max(position - margin, -(2**31)), min(position + margin, 2**31 - 1)
        if lo0 < hi0:
            lo, hi = max(lo, lo0), min(hi, hi0)
        self.save(0x607D, 1, lo0)
        self.save(0x607D, 2, hi0)
        # A drive may check min < max at each write: move the bound first that keeps it true.
        if lo > hi0:
            self.write(0x607D, hi, 2)
            self.write(0x607D, lo, 1)
        else:
            self.write(0x607D, lo, 1)
            self.write(0x607D, hi, 2)
        back = (self.read(0x607D, 1), self.read(0x607D, 2))
        self.check(
            "software position limits",
            ("D3.3",),
            back == (lo, hi),
            f"0x607D <- [{lo}, {hi}] (was [{lo0}, {hi0}], position {position}), reads [{back[0]}, {back[1]}]",
            f"0x607D reads {list(back)} after writing {[lo, hi]}",
        )

    def _heartbeat(self) -> None:
        period = self.ctx.heartbeat_s
        if period is None:
            self.not_run(("D1.2", "D1.3"), "no heartbeat period configured (D3.4)")
            return
        self._heartbeat_period(period)
        self._nmt_states(period)

    def _heartbeat_period(self, period: float) -> None:
        with self.step("heartbeat period", ("D1.2",)):
            mark = len(self.rec.heartbeats)
            need = HEARTBEAT_INTERVALS + 2  # the first heartbeat after the write may be off-phase
            window = need * period * HEARTBEAT_MAX_FACTOR + 0.1
            self.rec.wait_for(lambda: len(self.rec.heartbeats) - mark >= need, window)
            beats = [t for t, state in self.rec.heartbeats[mark:] if state != HB_BOOT_UP]
            gaps = [b - a for a, b in itertools.pairwise(beats[1:need])]
            if len(gaps) < HEARTBEAT_INTERVALS:
                self.check(
                    "heartbeat period",
                    ("D1.2",),
                    False,
                    f"0x1017 {period * 1e3:g} ms: {len(beats)} heartbeats in {window:.2f} s",
                    f"{len(beats)} heartbeats in {window:.2f} s at a period of {period * 1e3:g} ms",
                )
                return
            mean = statistics.fmean(gaps)
            worst = max(abs(g - period) for g in gaps)
            ok = (
                abs(mean - period) <= HEARTBEAT_MEAN_TOLERANCE * period
                and max(gaps) <= HEARTBEAT_MAX_FACTOR * period
            )
            self.check(
                "heartbeat period",
                ("D1.2",),
                ok,
                f"0x1017 {period * 1e3:g} ms: {len(gaps)} intervals, mean {mean * 1e3:.2f} ms, jitter std"
                f" {statistics.pstdev(gaps) * 1e3:.2f} ms, max |dev| {worst * 1e3:.2f} ms",
                f"mean interval {mean * 1e3:.2f} ms, longest {max(gaps) * 1e3:.2f} ms",
            )

    def _nmt_states(self, period: float) -> None:
        with self.step("NMT state in the heartbeat", ("D1.3",)):
            limit = NMT_STATE_PERIODS * period + HEARTBEAT_SLACK_S
            seen, missing = [], []
            # Each command is sent whatever the previous one showed: the last leaves the node pre-operational.
            for command, state, name in (
                (NMT_START, HB_OPERATIONAL, "operational"),
                (NMT_STOP, HB_STOPPED, "stopped"),
                (NMT_PRE_OPERATIONAL, HB_PRE_OPERATIONAL, "pre-operational"),
            ):
                mark = len(self.rec.heartbeats)
                sent = time.time()
                self.nmt(command)
                self.rec.wait_for(lambda m=mark, s=state: self.rec.first_state(m, s) is not None, limit)
                at = self.rec.first_state(mark, state)
                if at is None:
                    missing.append(name)
                else:
                    seen.append(f"{name} after {(at - sent) * 1e3:.0f} ms")
            self.check(
                "NMT state in the heartbeat",
                ("D1.3",),
                not missing,
                ", ".join(seen) or "no state seen",
                f"no heartbeat showed {', '.join(missing)} within {limit * 1e3:.0f} ms of the command",
            )

    # 2 ---------------------------------------------------------------- PDO mapping, state machine

    def _pdo_mapping(self) -> None:
        ok: dict[str, bool] = {}
        for clause, maps, name in (
            ("D4.1", ((self.node.rpdo, 1, 0x200, RPDO1_OBJECTS),), "RPDO1 mapping"),
            (
                "D4.2",
                ((self.node.tpdo, 1, 0x180, TPDO1_OBJECTS), (self.node.tpdo, 2, 0x280, TPDO2_OBJECTS)),
                "TPDO1/TPDO2 mapping",
            ),
        ):
            ok[clause] = False
            with self.step(name, (clause,)):
                texts, problems = [], []
                for pdos, number, base, objects in maps:
                    text, problem = self._remap(pdos, number, base + self.node_id, objects)
                    texts.append(text)
                    problems += [problem] if problem else []
                ok[clause] = not problems
                self.check(name, (clause,), not problems, "; ".join(texts), "; ".join(problems))
        with self.step("unused PDOs disabled", ("D4.1", "D4.2")):
            for pdos, numbers, base in ((self.node.rpdo, (2, 3, 4), 0x200), (self.node.tpdo, (3, 4), 0x180)):
                for number in numbers:
                    self._disable_pdo(pdos[number], base + (number - 1) * 0x100 + self.node_id)
        self.ctx.pdo_ok = all(ok.values())

    def _remap(
        self, pdos: canopen.pdo.PdoBase, number: int, cob_id: int, objects: Sequence[tuple[int, int, int]]
    ) -> tuple[str, str]:
        """Map ``objects`` into PDO ``number``, type 1, by canopen's remap sequence; read it back.

        Returns (what the drive holds, what is wrong with it or "").
        """
        pdo = pdos[number]
        pdo.clear()
        for index, sub, _ in objects:
            pdo.add_variable(index, sub)
        pdo.cob_id = cob_id
        pdo.trans_type = 1
        pdo.enabled = True
        pdo.rtr_allowed = pdos is self.node.rpdo  # TPDOs: bit 30 set, no RTR (the host never asks)
        pdo.save()
        pdo.read()  # what the drive now holds
        got = tuple((v.index, v.subindex, v.length) for v in pdo.map)
        kind = "RPDO" if pdos is self.node.rpdo else "TPDO"
        text = (
            f"{kind}{number} 0x{pdo.cob_id:03X} {'valid' if pdo.enabled else 'NOT VALID'},"
            f" type {pdo.trans_type}: " + " + ".join(f"0x{i:04X}:{s:02X}/{n}" for i, s, n in got)
        )
        problems = []
        if got != tuple(objects):
            problems.append(f"{kind}{number} maps {got}, not {tuple(objects)}")
        if pdo.trans_type != 1 or not pdo.enabled or pdo.cob_id != cob_id:
            problems.append(
                f"{kind}{number} reads COB-ID 0x{pdo.cob_id:X} {'valid' if pdo.enabled else 'not valid'},"
                f" type {pdo.trans_type}"
            )
        return text, "; ".join(problems)

    def _disable_pdo(self, pdo: canopen.pdo.PdoMap, cob_id: int) -> None:
        """Mark a PDO the suite does not use invalid (COB-ID bit 31): only the tested ones on the bus."""
        try:
            pdo.com_record[1].raw = cob_id | PDO_NOT_VALID
        except SdoAbortedError as err:
            if err.code != ABORT_NO_OBJECT:  # a drive with fewer PDO channels
                raise

    def _state_machine(self) -> None:
        clauses = ("D5.1", "D5.2", "D5.3", "D5.4", "D5.5", "D5.6")
        prepared, quick_stop_option = False, None
        with self.step("state machine: prepare", clauses):
            self._to_switch_on_disabled()
            quick_stop_option = self.read_optional(0x605A)
            self.write(0x607A, self.read(0x6064))  # no jump when the power stage comes on
            prepared = True
        if not prepared:
            return
        quick_stop_goals = (State.QUICK_STOP_ACTIVE,)
        if quick_stop_option is None or 1 <= quick_stop_option <= 3:
            quick_stop_goals += (State.SWITCH_ON_DISABLED,)
        state = self._transition("D5.1", "shutdown", SHUTDOWN, (State.READY_TO_SWITCH_ON,))
        if state is State.READY_TO_SWITCH_ON:
            state = self._transition("D5.2", "switch on", SWITCH_ON, (State.SWITCHED_ON,))
        if state is State.SWITCHED_ON:
            state = self._transition("D5.3", "enable operation", ENABLE_OPERATION, (State.OPERATION_ENABLED,))
        if state is State.OPERATION_ENABLED:
            state = self._transition("D5.4", "disable operation", SWITCH_ON, (State.SWITCHED_ON,))
        if state is State.SWITCHED_ON:
            state = self._transition(
                "D5.3", "enable operation again", ENABLE_OPERATION, (State.OPERATION_ENABLED,)
            )
        if state is State.OPERATION_ENABLED:
            state = self._transition("D5.5", "quick stop", QUICK_STOP, quick_stop_goals)
        if state is State.QUICK_STOP_ACTIVE:
            self._transition(
                "D5.6", "disable voltage from quick stop active", DISABLE_VOLTAGE, (State.SWITCH_ON_DISABLED,)
            )
        elif (
            state is State.SWITCH_ON_DISABLED
        ):  # quick stop went on by itself: test 7 from ready to switch on
            shutdown = ("D5.6", "shutdown before disable voltage", SHUTDOWN, (State.READY_TO_SWITCH_ON,))
            if self._transition(*shutdown) is State.READY_TO_SWITCH_ON:
                self._transition("D5.6", "disable voltage", DISABLE_VOLTAGE, (State.SWITCH_ON_DISABLED,))
        self.not_run(
            clauses, f"the drive did not reach the state this transition starts from (it is in {state})"
        )

    def _transition(self, clause: str, name: str, command: int, goals: Sequence[State]) -> State | None:
        """Write ``command`` to 0x6040 by SDO and check the statusword reaches one of ``goals``."""
        state: State | None = None
        with self.step(name, (clause,)):
            self.write(0x6040, command)
            sw, state, elapsed = self.await_state(goals, STATE_TRANSITION_S)
            self.check(
                name,
                (clause,),
                state in goals,
                f"{name} 0x{command:04X}: statusword 0x{sw:04X} ({state}) after {elapsed * 1e3:.1f} ms",
                f"statusword 0x{sw:04X} ({state}) {STATE_TRANSITION_S:g} s after 0x{command:04X},"
                f" expected {' or '.join(goals)}",
            )
        return state

    def _to_switch_on_disabled(self) -> None:
        """Bring the drive to switch on disabled by SDO, resetting a fault on the way."""
        if self.statusword()[1] in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            self.await_state((State.FAULT,), STATE_TRANSITION_S)
            self.write(0x6040, DISABLE_VOLTAGE)
            self.write(0x6040, FAULT_RESET)
        walk(
            lambda: self.read(0x6041),
            lambda cw: self.write(0x6040, cw),
            State.SWITCH_ON_DISABLED,
            STATE_TRANSITION_S,
            f"node {self.node_id}",
            sleep=self.pause,
        )

    # 3 ---------------------------------------------------------------- PDOs at the loop rate, CSP, fault

    def _operational(self) -> None:
        cyclic = ("D4.3", "D6.1", "D6.2", "D7.1", "D7.2", "D8.1", "D8.2", "D5.7")
        if not self.ctx.pdo_ok:
            self.not_run(cyclic, "the PDOs could not be mapped (D4.1, D4.2)")
            return
        self.nmt(NMT_START)
        if self.ctx.heartbeat_s is not None:  # the first SYNCs only once the heartbeat says operational
            mark = len(self.rec.heartbeats)
            self.rec.wait_for(
                lambda: self.rec.first_state(mark, HB_OPERATIONAL) is not None,
                NMT_STATE_PERIODS * self.ctx.heartbeat_s + HEARTBEAT_SLACK_S,
            )
        self._pdo_answers()
        if not self.ctx.csp:
            self.not_run(cyclic, "CSP mode is not available (D3.1)")
            return
        self._csp()
        self._fault()

    def _cyclic(self, period_s: float, plan: Callable[[int], tuple[int, int] | bool | None]) -> CyclicRun:
        """Send a SYNC every ``period_s`` at absolute deadlines until ``plan`` says stop; collect the TPDOs.

        ``plan(cycle)`` is asked once the cycle's deadline has come (so it sees the TPDOs of the
        previous SYNC): ``(controlword, target)`` sends RPDO1 before the SYNC, None the SYNC alone,
        False ends the run.
        """
        rec, run = self.rec, CyclicRun(period_s)
        first1, first2 = len(rec.tpdo1), len(rec.tpdo2)
        rpdo_cob_id = 0x200 + self.node_id
        period_ns = round(period_s * 1e9)
        clock = RealTimeClock()
        clock.start()
        try:
            for k in itertools.count():
                clock.wait_until(k * period_ns)
                command = plan(k)
                if command is False:
                    break
                if isinstance(command, tuple):
                    self.network.send_message(rpdo_cob_id, struct.pack("<Hi", *command))
                run.sync_at.append(time.time())
                self.network.send_message(SYNC_COB_ID, b"")
        except can.CanError as err:
            raise _Abort(f"the CAN bus failed: {err}") from None
        n = len(run.sync_at)
        rec.wait_for(
            lambda: len(rec.tpdo1) - first1 >= n and len(rec.tpdo2) - first2 >= n, 3 * period_s + DRAIN_S
        )
        run.tpdo1, run.tpdo2 = rec.tpdo1[first1:], rec.tpdo2[first2:]
        return run

    def _latest(self) -> tuple[int, int] | None:
        """(statusword, position) of the last TPDO1 received."""
        return _tpdo1_fields(self.rec.tpdo1[-1][1]) if self.rec.tpdo1 else None

    def _pdo_answers(self) -> None:
        with self.step("TPDOs answer SYNC", ("D4.3",)):
            sw0, pos0 = self.read(0x6041), self.read(0x6064)
            run = self._cyclic(PDO_CHECK_PERIOD_S, lambda k: None if k < PDO_CHECK_SYNCS else False)
            n = len(run.sync_at)
            problems = []
            if len(run.tpdo1) != n or len(run.tpdo2) != n:
                problems.append(f"{len(run.tpdo1)} TPDO1 and {len(run.tpdo2)} TPDO2 for {n} SYNCs")
            sizes1 = sorted({len(d) for _, d in run.tpdo1})
            sizes2 = sorted({len(d) for _, d in run.tpdo2})
            if any(x != 6 for x in sizes1) or any(x != 4 for x in sizes2):
                problems.append(f"TPDO1 of {sizes1} bytes, TPDO2 of {sizes2} bytes (expected 6 and 4)")
            fields = [f for _, d in run.tpdo1 if (f := _tpdo1_fields(d)) is not None]
            states = sorted({str(decode_statusword(sw)) for sw, _ in fields})
            if any(decode_statusword(sw) is not decode_statusword(sw0) for sw, _ in fields):
                problems.append(
                    f"TPDO1 shows {', '.join(states)}, 0x6041 0x{sw0:04X} ({decode_statusword(sw0)})"
                )
            spread = max((abs(p - pos0) for _, p in fields), default=0)
            if spread > POSITION_AGREEMENT_COUNTS:
                problems.append(f"TPDO1 position differs from 0x6064 ({pos0}) by up to {spread} counts")
            self.check(
                "TPDOs answer SYNC",
                ("D4.3",),
                not problems,
                f"{n} SYNCs at {PDO_CHECK_PERIOD_S * 1e3:g} ms: {len(run.tpdo1)} TPDO1"
                f" ({'/'.join(map(str, sizes1)) or '-'} bytes), {len(run.tpdo2)} TPDO2"
                f" ({'/'.join(map(str, sizes2)) or '-'} bytes); statusword {', '.join(states) or '-'},"
                f" position within {spread} of 0x6064",
                "; ".join(problems),
            )

    def _enable_plan(
        self, p0: int, then: Callable[[int, int], tuple[int, int] | bool]
    ) -> Callable[[int], tuple[int, int] | bool]:
        """A ``plan`` that walks the drive to operation enabled by RPDO1 (target ``p0``), then runs ``then``.

        ``then(j, k)`` gets the cycle ``j`` counted from the first one seen in operation enabled and
        the cycle ``k`` of the run.  The run ends when the drive is not there within
        STATE_TRANSITION_S, or faults on the way.
        """
        limit = max(1, round(STATE_TRANSITION_S / self.options.period_s))
        controlword = SWITCH_ON
        enabled_at: int | None = None
        mark = len(self.rec.tpdo1)  # a TPDO1 of an earlier run shows an earlier state

        def plan(k: int) -> tuple[int, int] | bool:
            nonlocal controlword, enabled_at
            if enabled_at is None:
                latest = self._latest() if len(self.rec.tpdo1) > mark else None
                current = decode_statusword(latest[0]) if latest else None
                if current is State.OPERATION_ENABLED:
                    enabled_at = k
                elif k >= limit or current in FAULT_STATES:
                    return False
                else:
                    command = next_command(latest[0], State.OPERATION_ENABLED) if latest else None
                    controlword = controlword if command is None else command
                    return controlword, p0
            return then(k - enabled_at, k)

        return plan

    def _csp(self) -> None:
        opts = self.options
        n = max(1, round(opts.duration_s / opts.period_s))
        csp_clauses = ("D6.1", "D6.2", "D7.1", "D7.2")
        with self.step("CSP run", csp_clauses):
            p0 = self.read(0x6064)
            targets = [
                p0 + round(opts.amplitude_counts * (1 - math.cos(2 * math.pi * j / n)) / 2) for j in range(n)
            ]
            hold_end = HOLD_CYCLES + n + HOLD_CYCLES + opts.max_delay_cycles
            marks: dict[str, int] = {}

            def then(j: int, k: int) -> tuple[int, int] | bool:
                latest = self._latest()
                if latest is not None and latest[0] & STATUS_FAULT:
                    marks["fault"] = k
                    return False
                if j < HOLD_CYCLES:
                    return ENABLE_OPERATION, p0
                if j < HOLD_CYCLES + n:
                    marks.setdefault("start", k)
                    return ENABLE_OPERATION, targets[j - HOLD_CYCLES]
                if j < hold_end:
                    return ENABLE_OPERATION, p0
                if j < hold_end + HOLD_CYCLES and (
                    latest is None or decode_statusword(latest[0]) is not State.SWITCHED_ON
                ):
                    return SWITCH_ON, p0  # disable operation, by RPDO1 as a host does
                return False

            run = self._cyclic(opts.period_s, self._enable_plan(p0, then))
            self._judge_csp(run, targets, marks)
        self.not_run(csp_clauses, "the CSP run did not complete")

    def _judge_csp(self, run: CyclicRun, targets: list[int], marks: dict[str, int]) -> None:
        opts = self.options
        n_sync = len(run.sync_at)
        host_gaps = [b - a for a, b in itertools.pairwise(run.sync_at)]
        self.ctx.host_sync_jitter_us = _pct([abs(g - opts.period_s) for g in host_gaps], 0.99) * 1e6
        self.report.properties["host SYNC jitter p99"] = f"{self.ctx.host_sync_jitter_us:.0f} us"
        self._judge_pdo_timing(run)
        if "start" not in marks:
            latest = self._latest()
            shown = f"0x{latest[0]:04X} ({decode_statusword(latest[0])})" if latest else "no TPDO1"
            problem = f"not in operation enabled {STATE_TRANSITION_S:g} s after enabling by RPDO1: {shown}"
            self.check("CSP run", ("D6.1", "D6.2"), False, f"{n_sync} SYNCs", problem)
            return
        start = marks["start"]
        positions = run.positions()
        per_cycle = run.answers(run.tpdo1)
        window = range(start - HOLD_CYCLES, min(n_sync, start + len(targets) + HOLD_CYCLES))
        not_enabled = sum(
            1
            for k in window
            if len(per_cycle[k]) == 1
            and (f := _tpdo1_fields(per_cycle[k][0][1])) is not None
            and decode_statusword(f[0]) is not State.OPERATION_ENABLED
        )
        delay, errors = estimate_delay(targets, positions, start)
        if delay < 0:
            self.check(
                "CSP run", ("D6.1", "D6.2"), False, f"{n_sync} SYNCs", "too few TPDO1 positions to compare"
            )
            return
        raw = _errors_at(targets, positions, start, 0)
        worst = max(abs(e) for e in errors)
        problems = []
        if "fault" in marks:
            problems.append(f"the drive faulted {marks['fault'] - start} cycles into the trajectory")
        if not_enabled:
            problems.append(f"{not_enabled} TPDO1 of the run show a state other than operation enabled")
        if worst > opts.max_following_error_counts:
            problems.append(f"following error up to {worst} counts (limit {opts.max_following_error_counts})")
        self.check(
            "CSP following error",
            ("D6.1",),
            not problems,
            f"{len(targets)} cycles, {opts.amplitude_counts} counts out and back:"
            f" following error at delay {delay}:"
            f" max {worst}, rms {_rms(errors):.1f} counts (against the same cycle's setpoint: max"
            f" {max((abs(e) for e in raw), default=0)}, rms {_rms(raw):.1f})",
            "; ".join(problems),
        )
        latencies = [t - run.sync_at[k] for k, frames in enumerate(per_cycle) for t, _ in frames]
        self.check(
            "setpoint to position delay",
            ("D6.2",),
            delay <= opts.max_delay_cycles,
            f"position follows the setpoint by {delay} cycles ({delay * opts.period_s * 1e3:g} ms);"
            f" SYNC -> TPDO1 latency p50 {_pct(latencies, 0.5) * 1e6:.0f} us,"
            f" p99 {_pct(latencies, 0.99) * 1e6:.0f} us",
            f"delay {delay} cycles (limit {opts.max_delay_cycles})",
        )

    def _judge_pdo_timing(self, run: CyclicRun) -> None:
        period = run.period_s
        n_sync = len(run.sync_at)
        counts = []
        late, received_total = 0, 0
        latencies: list[float] = []
        gaps: list[float] = []
        for name, frames in (("TPDO1", run.tpdo1), ("TPDO2", run.tpdo2)):
            answers = run.answers(frames)
            received = sum(len(f) for f in answers)
            counts.append((name, received, max(0, n_sync - received), max(0, received - n_sync)))
            delays = [t - run.sync_at[k] for k, f in enumerate(answers) for t, _ in f]
            late += sum(1 for k, f in enumerate(answers) for t, _ in f if t > run.due(k))
            received_total += received
            latencies += delays
            singles = [(k, f[0][0]) for k, f in enumerate(answers) if len(f) == 1]
            gaps += [tb - ta for (ka, ta), (kb, tb) in itertools.pairwise(singles) if kb == ka + 1]
        self.check(
            "TPDOs per SYNC",
            ("D7.1",),
            all(missing == 0 and extra == 0 for _, _, missing, extra in counts),
            f"{n_sync} SYNCs at {1 / period:g} Hz: "
            + ", ".join(
                f"{name} {got} (missing {missing}, extra {extra})" for name, got, missing, extra in counts
            ),
            "; ".join(
                f"{name}: {missing} missing, {extra} extra"
                for name, _, missing, extra in counts
                if missing or extra
            ),
        )
        in_cycle = 1 - late / received_total if received_total else 0.0
        gap_dev_us = _pct([abs(g - period) for g in gaps], 0.99) * 1e6
        jitter = statistics.pstdev(gaps) * 1e6 if len(gaps) > 1 else math.nan
        self.check(
            "TPDOs within the cycle",
            ("D7.2",),
            received_total > 0 and in_cycle >= IN_CYCLE_FRACTION,
            f"{in_cycle:.1%} before the next SYNC ({late} late); SYNC -> TPDO latency p50"
            f" {_pct(latencies, 0.5) * 1e6:.0f} us, p99 {_pct(latencies, 0.99) * 1e6:.0f} us; inter-arrival"
            f" jitter std {jitter:.0f} us, p99 |dev| {gap_dev_us:.0f} us;"
            f" host SYNC jitter p99 {self.ctx.host_sync_jitter_us:.0f} us",
            f"only {in_cycle:.1%} of the TPDOs arrived before the next SYNC"
            f" (at least {IN_CYCLE_FRACTION:.0%})"
            if received_total
            else "no TPDO arrived",
        )

    def _fault(self) -> None:
        fault_clauses = ("D8.1", "D8.2", "D5.7")
        with self.step("provoked fault", fault_clauses):
            for index in (0x6065, 0x6066):
                self.save(index, 0, self.read(index))
            try:
                self.write(0x6065, FAULT_WINDOW_COUNTS)
                self.write(0x6066, FAULT_TIMEOUT_MS)
            except SdoAbortedError as err:
                reason = f"the drive refuses a following error window of {FAULT_WINDOW_COUNTS} counts: {err}"
                self.not_testable(fault_clauses, reason)
                return
            self._provoke_fault()
        self.not_run(fault_clauses, "the provoked fault did not complete")

    def _provoke_fault(self) -> None:
        period = self.options.period_s
        p0 = self.read(0x6064)
        self.node.emcy.reset()
        step_cycles = max(1, round(FAULT_REPORT_S / period))
        reaction_cycles = max(1, round(STATE_TRANSITION_S / period))
        marks: dict[str, int] = {}

        def then(j: int, k: int) -> tuple[int, int] | bool:
            latest = self._latest()
            if "fault" not in marks and latest is not None and latest[0] & STATUS_FAULT:
                marks["fault"] = k
            if "fault" in marks:  # SYNCs go on, as a host's do, through the fault reaction
                done = decode_statusword(latest[0]) is State.FAULT or k > marks["fault"] + reaction_cycles
                return False if done else (ENABLE_OPERATION, p0 + FAULT_STEP_COUNTS)
            if j < HOLD_CYCLES:
                return ENABLE_OPERATION, p0
            marks.setdefault("step", k)
            return (ENABLE_OPERATION, p0 + FAULT_STEP_COUNTS) if j < HOLD_CYCLES + step_cycles else False

        run = self._cyclic(period, self._enable_plan(p0, then))
        if "step" not in marks:
            self.not_run(("D8.1", "D8.2", "D5.7"), "the drive could not be enabled for the step (see D6.1)")
            return
        what = (
            f"a {FAULT_STEP_COUNTS}-count target step with 0x6065 = {FAULT_WINDOW_COUNTS} counts,"
            f" 0x6066 = {FAULT_TIMEOUT_MS} ms"
        )
        step_at = run.sync_at[marks["step"]]
        fault_at = next(
            (t for t, d in run.tpdo1 if (f := _tpdo1_fields(d)) is not None and f[0] & STATUS_FAULT), None
        )
        if fault_at is None:
            sw, state = self.statusword()
            if not sw & STATUS_FAULT:
                self.not_testable(
                    ("D8.1", "D8.2", "D5.7"),
                    f"the drive followed {what} without a fault (statusword 0x{sw:04X}, {state})",
                )
                return
        emcys = self.node.emcy
        with emcys.emcy_received:
            emcys.emcy_received.wait_for(lambda: any(e.code for e in emcys.log), FAULT_REPORT_S)
        errors = [e for e in emcys.log if e.code]
        seen = (
            f"fault in TPDO1 {(fault_at - step_at) * 1e3:.1f} ms after {what}"
            if fault_at is not None
            else f"fault only by SDO after {what}"
        )
        if not errors:
            self.check(
                "EMCY on the fault",
                ("D8.1",),
                False,
                seen,
                f"no EMCY within {FAULT_REPORT_S:g} s of the fault",
            )
        else:
            first = errors[0]
            code_603f = self.read_optional(0x603F)
            problems = []
            if not first.register & 1:
                problems.append(f"error register 0x{first.register:02X} without bit 0 (generic error)")
            if code_603f is not None and code_603f != first.code:
                problems.append(f"0x603F = 0x{code_603f:04X}, the EMCY says 0x{first.code:04X}")
            self.check(
                "EMCY on the fault",
                ("D8.1",),
                not problems,
                f"{seen}; {Emcy(first.code, first.register, bytes(first.data)).text()},"
                f" {(first.timestamp - step_at) * 1e3:.1f} ms after the step; 0x603F = "
                + ("absent" if code_603f is None else f"0x{code_603f:04X}"),
                "; ".join(problems),
            )
        self._fault_reset()

    def _fault_reset(self) -> None:
        mark = len(self.node.emcy.log)
        with self.step("fault reset", ("D5.7",)):
            self.await_state((State.FAULT,), STATE_TRANSITION_S)  # past 'fault reaction active'
            mark = len(self.node.emcy.log)
            self.write(0x6040, DISABLE_VOLTAGE)
            self.write(0x6040, FAULT_RESET)
            sw, state, elapsed = self.await_state((State.SWITCH_ON_DISABLED,), STATE_TRANSITION_S)
            self.write(0x6040, DISABLE_VOLTAGE)  # bit 7 low again: the next reset is a new edge
            self.check(
                "fault reset",
                ("D5.7",),
                state is State.SWITCH_ON_DISABLED,
                f"0x0000, 0x0080: statusword 0x{sw:04X} ({state}) after {elapsed * 1e3:.1f} ms",
                f"statusword 0x{sw:04X} ({state}) {STATE_TRANSITION_S:g} s after the fault reset",
            )
        with self.step("error reset", ("D8.2",)):
            emcys = self.node.emcy
            with emcys.emcy_received:
                emcys.emcy_received.wait_for(
                    lambda: any(e.code == 0 for e in emcys.log[mark:]), FAULT_REPORT_S
                )
            reset = any(e.code == 0 for e in emcys.log[mark:])
            register = self.read(0x1001)
            problems = [] if reset else [f"no EMCY 0x0000 within {FAULT_REPORT_S:g} s of the fault reset"]
            if register:
                problems.append(f"0x1001 = 0x{register:02X} after the reset")
            self.check(
                "error reset",
                ("D8.2",),
                not problems,
                f"EMCY 0x0000 {'received' if reset else 'missing'}; 0x1001 = 0x{register:02X}",
                "; ".join(problems),
            )

    # 4 ---------------------------------------------------------------- leaving the drive safe

    def _leave(self) -> None:
        """NMT pre-operational, switch on disabled, the narrowed objects restored; notes where it was left.

        Each step is tried whatever the previous did, except after an SDO request went unanswered:
        the node is not listening, and every further request would only wait out its timeout.
        What failed is noted in ``properties["left in"]``.
        """
        notes: list[str] = []
        silent = False

        def attempt(what: str, action: Callable[[], object]) -> None:
            nonlocal silent
            if silent:
                return
            try:
                action()
            except SdoCommunicationError:
                silent = True
                notes.append(f"{what} failed: no SDO answer, the rest not tried")
            except (SdoAbortedError, can.CanError, GazeloopError) as err:
                notes.append(f"{what} failed: {err}")

        attempt("NMT pre-operational", lambda: self.nmt(NMT_PRE_OPERATIONAL))  # first: no RPDO overrides SDO
        attempt("switch on disabled", self._to_switch_on_disabled)
        for (index, sub), value in self.ctx.saved.items():
            attempt(
                f"restoring 0x{index:04X}:{sub:02X}",
                lambda i=index, s=sub, v=value: self.write(i, v, s or None),
            )

        def where() -> None:
            sw, state = self.statusword()
            notes.insert(0, f"{state} (statusword 0x{sw:04X}), NMT pre-operational")

        attempt("reading the statusword", where)
        self.report.properties["left in"] = "; ".join(notes)


# ---------------------------------------------------------------- entry points


def run_network_conformance(
    network: canopen.Network, node_ids: Sequence[int], *, options: SuiteOptions, device: str
) -> list[ConformanceReport]:
    """Run the suite on each node of an already connected ``network``, one after the other.

    ``DeviceNotFoundError`` before any test if a node is silent (no SDO answer, no heartbeat).
    """
    suites = []
    try:
        for node_id in node_ids:
            one = len(node_ids) == 1
            name = SUITE_NAME if one else f"{SUITE_NAME}.node{node_id}"
            where = device if one else f"{device} (node {node_id})"
            suites.append(Cia402Conformance(network, node_id, options, device=where, suite=name))
        for suite in suites:
            suite.probe()
        return [suite.run() for suite in suites]
    finally:
        for suite in suites:
            suite.close()


def write_reports_junit(reports: Sequence[ConformanceReport], path: str) -> None:
    """JUnit XML of the run: one <testsuite> (``write_junit``), or <testsuites> of one per node."""
    if len(reports) == 1:
        write_junit(reports[0], path)
        return
    root = ET.Element("testsuites", {"name": SUITE_NAME})
    for report in reports:
        root.append(junit_tree(report).getroot())
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def run_cia402_conformance(
    address: str, *, options: SuiteOptions | None = None, junit: str | None = None
) -> list[ConformanceReport]:
    """Open ``address`` (``can://INTERFACE/CHANNEL?node=N[&node=M...]``) and test each node; one report each.

    Raises ``ConfigurationError`` for a malformed address or options, what ``open_bus`` raises
    when the bus cannot be opened, and ``DeviceNotFoundError`` when a node is silent; a drive that
    misbehaves or stops answering mid-run gives a report (``fatal`` set), never an exception.
    Writes JUnit XML to ``junit`` if given.
    """
    options = (options or SuiteOptions()).validate()
    can_address, node_ids = parse_conformance_address(address)
    network = canopen.Network(open_bus(can_address))
    network.NOTIFIER_CYCLE = 0.05  # the notifier's receive timeout: bounds how long disconnect waits
    network.connect()
    # canopen logs an error for every SDO request it gives up on; the suite judges those itself
    # (an ERROR of the clause, or "nothing answers"), and the log lines would only repeat it.
    sdo_log = logging.getLogger("canopen.sdo.client")
    level = sdo_log.level
    sdo_log.setLevel(logging.CRITICAL)
    try:
        reports = run_network_conformance(network, node_ids, options=options, device=can_address.text)
    finally:
        sdo_log.setLevel(level)
        with contextlib.suppress(can.CanError):  # the bus is gone already; the reports say what happened
            network.disconnect()
    if junit is not None:
        write_reports_junit(reports, junit)
    return reports


def main(argv: Sequence[str] | None = None) -> int:
    """``gazeloop conformance can://INTERFACE/CHANNEL?node=N[&node=M...] [options]``.

    Prints one table per node; exit status 0 when every clause of every node passes, 1 when any
    fails, 2 for a bad address or option, a bus that cannot be opened or a silent node (one line
    on stderr).
    """
    import argparse
    import sys

    parser = argparse.ArgumentParser(
        prog="gazeloop conformance",
        description="Test CiA 402 servo drives on a CAN bus, clause by clause"
        " (the catalogue: runtime/conformance/cia402_clauses.py).",
    )
    parser.add_argument("device", help="can://INTERFACE/CHANNEL?node=N[&node=M...][&bitrate=...]")
    parser.add_argument("--junit", metavar="FILE", help="write JUnit XML (one testcase per clause)")
    d = SuiteOptions()
    parser.add_argument(
        "--period", metavar="S", type=float, default=d.period_s, help=f"loop period, s ({d.period_s:g})"
    )
    parser.add_argument(
        "--duration",
        metavar="S",
        type=float,
        default=d.duration_s,
        help=f"test trajectory, s ({d.duration_s:g})",
    )
    parser.add_argument(
        "--amplitude",
        metavar="COUNTS",
        type=int,
        default=d.amplitude_counts,
        help=f"trajectory travel ({d.amplitude_counts})",
    )
    parser.add_argument(
        "--heartbeat-ms", metavar="MS", type=int, default=d.heartbeat_ms, help=f"0x1017 ({d.heartbeat_ms})"
    )
    parser.add_argument(
        "--max-following-error",
        metavar="COUNTS",
        type=int,
        default=d.max_following_error_counts,
        help=f"CSP following error limit ({d.max_following_error_counts})",
    )
    parser.add_argument(
        "--max-delay",
        metavar="CYCLES",
        type=int,
        default=d.max_delay_cycles,
        help=f"setpoint delay limit ({d.max_delay_cycles})",
    )
    args = parser.parse_args(list(argv) if argv is not None else None)
    try:
        options = SuiteOptions(
            period_s=args.period,
            duration_s=args.duration,
            amplitude_counts=args.amplitude,
            heartbeat_ms=args.heartbeat_ms,
            max_following_error_counts=args.max_following_error,
            max_delay_cycles=args.max_delay,
        )
        reports = run_cia402_conformance(args.device, options=options, junit=args.junit)
    except (GazeloopError, OSError) as err:
        print(f"gazeloop conformance: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    print("\n\n".join(format_table(r) for r in reports))
    return 0 if all(r.passed for r in reports) else 1
