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
missing (D4.3).  On an slcan bus, what the adapter sends that is neither a frame nor an answer is
dropped (``drivers.cia402.slcan``) and the run goes on; the report's property "malformed lines
dropped" counts those of the node's run.

The package, a module a job: ``options`` (``SuiteOptions``, the address), ``objects`` (CANopen
numbers and the object dictionary), ``recording`` (heartbeats and TPDOs, ``CyclicRun``),
``harness`` (the node under test and the helpers every step uses), the steps ``configuration``
(1), ``pdo_mapping`` and ``state_machine`` (2), ``cyclic``, ``csp`` and ``fault`` (3), ``runner``
(``Cia402Conformance``, the drive left safe, ``run_cia402_conformance``) and ``cli`` (``main``).
"""

from runtime.conformance.cia402.cli import main
from runtime.conformance.cia402.csp import estimate_delay
from runtime.conformance.cia402.harness import SUITE_NAME
from runtime.conformance.cia402.objects import drive_object_dictionary, interpolation_period
from runtime.conformance.cia402.options import SuiteOptions, parse_conformance_address
from runtime.conformance.cia402.recording import CyclicRun
from runtime.conformance.cia402.runner import (
    Cia402Conformance,
    run_cia402_conformance,
    run_network_conformance,
    write_reports_junit,
)

__all__ = [
    "SUITE_NAME",
    "Cia402Conformance",
    "CyclicRun",
    "SuiteOptions",
    "drive_object_dictionary",
    "estimate_delay",
    "interpolation_period",
    "main",
    "parse_conformance_address",
    "run_cia402_conformance",
    "run_network_conformance",
    "write_reports_junit",
]
