"""``Cia402Conformance``: the steps of one node in order and the drive left safe whatever happens;
and the entry points that run it on each node of a network or an address."""

from __future__ import annotations

import contextlib
import logging
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.cia402.address import open_bus
from drivers.cia402.slcan import BufferedSlcanBus
from drivers.errors import DeviceNotFoundError, GazeloopError, LinkBrokenError
from runtime import stop
from runtime.conformance.cia402.configuration import ConfigurationSteps
from runtime.conformance.cia402.csp import CspSteps
from runtime.conformance.cia402.cyclic import CyclicSteps
from runtime.conformance.cia402.fault import FaultSteps
from runtime.conformance.cia402.harness import SUITE_NAME, _Abort
from runtime.conformance.cia402.objects import HB_OPERATIONAL, NMT_PRE_OPERATIONAL, NMT_START
from runtime.conformance.cia402.options import SuiteOptions, parse_conformance_address
from runtime.conformance.cia402.pdo_mapping import PdoMappingSteps
from runtime.conformance.cia402.state_machine import StateMachineSteps
from runtime.conformance.cia402_clauses import HEARTBEAT_SLACK_S, NMT_STATE_PERIODS
from runtime.conformance.report import ConformanceReport, junit_tree, write_junit


class Cia402Conformance(
    ConfigurationSteps, PdoMappingSteps, StateMachineSteps, CyclicSteps, CspSteps, FaultSteps
):
    """The suite for one node on an open, connected ``Network``; ``run()`` fills and returns ``report``."""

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
        """Every step in order (the package docstring); the drive is left safe whatever happens."""
        started = time.monotonic()
        malformed_before = self._malformed_lines()
        # A stop signal (runtime.stop) cuts the steps short, never the leaving: the drive is left
        # disabled and pre-operational however the run ends.
        with stop.deferred():
            try:
                with stop.interruptible():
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
                self._note_malformed_lines(malformed_before)
                self.report.duration_s = time.monotonic() - started
        return self.report

    def _malformed_lines(self) -> int | None:
        """The bus's count of lines dropped as neither frame nor answer (slcan), or None if it keeps none."""
        bus = self.network.bus
        return bus.malformed_lines if isinstance(bus, BufferedSlcanBus) else None

    def _note_malformed_lines(self, before: int | None) -> None:
        """The lines the adapter sent during this run that were dropped as malformed, as a property."""
        bus = self.network.bus
        if before is None or not isinstance(bus, BufferedSlcanBus):
            return
        dropped = bus.malformed_lines - before
        text = f"{dropped} (the last: {bus.last_malformed})" if dropped else "0"
        self.report.properties["malformed lines dropped"] = text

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
