"""The clauses a CANopen CiA 402 servo drive is checked against from the host, and their limits.

``CLAUSES`` is the catalogue of ``runtime.conformance.cia402``: every check of that suite names
the clause(s) it tests by id (``D6.1``), and every clause gets one verdict.  The clauses restate
what CiA 301 (communication) and CiA 402 / IEC 61800-7-201 (drive profile) require of a drive in
the use gazeloop makes of it: NMT with heartbeat, SDO configuration, synchronous PDOs, the drive
state machine, cyclic synchronous position mode (CSP) at the loop rate and emergency messages.
Where the standards leave a number open (how soon a boot-up must follow a reset, how much a
heartbeat may jitter), the number is this suite's policy and is a constant here, so the text and
the checks use the same value.  The CSP limits (following error, delay) are defaults the command
line can change: they are what a gaze loop needs, not what the profile prescribes.
"""

from __future__ import annotations

from firmware_protocol.clauses import Clause  # the same shape as SPEC.md's clauses: id, title, text

#: a boot-up message follows an NMT reset communication command within this time, s.
BOOT_UP_S = 1.0
#: the mean heartbeat interval is within this fraction of the 0x1017 period ...
HEARTBEAT_MEAN_TOLERANCE = 0.10
#: ... and no interval exceeds this many periods.
HEARTBEAT_MAX_FACTOR = 1.5
#: heartbeat intervals measured for D1.2.
HEARTBEAT_INTERVALS = 10
#: an NMT state change shows in a heartbeat within this many periods (plus HEARTBEAT_SLACK_S).
NMT_STATE_PERIODS = 2.0
HEARTBEAT_SLACK_S = 0.050
#: a state machine transition shows in the statusword within this time, s.
STATE_TRANSITION_S = 1.0
#: SYNCs of the PDO check (D4.3).
PDO_CHECK_SYNCS = 20
#: TPDO1's position and 0x6064 read by SDO at rest agree within this many counts (D4.3).
POSITION_AGREEMENT_COUNTS = 10
#: at least this fraction of the TPDOs arrive before the next SYNC (D7.2).
IN_CYCLE_FRACTION = 0.99
#: default limit of the CSP following error (D6.1), counts.
MAX_FOLLOWING_ERROR_COUNTS = 200
#: default limit of the setpoint -> reported position delay (D6.2), SYNC cycles.
MAX_DELAY_CYCLES = 2
#: the provoked fault (D8): following error window 0x6065 (counts), its time out 0x6066 (ms) ...
FAULT_WINDOW_COUNTS = 10
FAULT_TIMEOUT_MS = 1
#: ... and the target step that exceeds it, counts.
FAULT_STEP_COUNTS = 200
#: the drive reports the fault (statusword bit 3) within this time of the step, and its EMCY
#: follows the fault within the same time, s.
FAULT_REPORT_S = 0.2


#: section number -> title, in order.
SECTIONS: dict[int, str] = {
    1: "NMT and heartbeat",
    2: "Identity",
    3: "SDO configuration",
    4: "PDO mapping",
    5: "Drive state machine",
    6: "Cyclic synchronous position",
    7: "PDO timing",
    8: "Emergency",
}

CLAUSES: tuple[Clause, ...] = (
    # 1 -------------------------------------------------------------- NMT and heartbeat
    Clause(
        "D1.1",
        "Boot-up after NMT reset",
        "After an NMT reset communication command the node sends its boot-up message (COB-ID 0x700 + node"
        f" id, one byte 0x00) within {BOOT_UP_S:g} s.",
    ),
    Clause(
        "D1.2",
        "Heartbeat at the 0x1017 period",
        "With 0x1017 = T ms the node sends a heartbeat every T ms: the mean interval is within"
        f" {HEARTBEAT_MEAN_TOLERANCE:.0%} of T and no interval exceeds {HEARTBEAT_MAX_FACTOR:g} T.",
    ),
    Clause(
        "D1.3",
        "NMT state in the heartbeat",
        "After NMT start, stop and enter pre-operational the heartbeat reports operational (0x05), stopped"
        f" (0x04) and pre-operational (0x7F) within {NMT_STATE_PERIODS:g} periods"
        f" + {HEARTBEAT_SLACK_S * 1e3:g} ms.",
    ),
    # 2 -------------------------------------------------------------- identity
    Clause(
        "D2.1",
        "Device type 0x1000 is CiA 402",
        "0x1000 reads by SDO and its low 16 bits are 0x0192 (device profile CiA 402).",
    ),
    Clause(
        "D2.2",
        "Identity object 0x1018",
        "0x1018 reads by SDO: sub 0 at least 4, then vendor id, product code, revision and serial number.",
    ),
    # 3 -------------------------------------------------------------- SDO configuration
    Clause(
        "D3.1",
        "CSP supported and selected",
        "0x6502 has bit 7 (cyclic synchronous position) set; 0x6060 accepts 8 and reads it back, and 0x6061"
        " shows 8.",
    ),
    Clause(
        "D3.2",
        "Interpolation period 0x60C2",
        "0x60C2 sub 1 (period value) and sub 2 (index, a power of ten of seconds) accept the loop period and"
        " read it back.",
    ),
    Clause(
        "D3.3",
        "Software position limits 0x607D",
        "0x607D sub 1 (min) and sub 2 (max) accept position limits and read them back.",
    ),
    Clause(
        "D3.4",
        "Heartbeat time 0x1017",
        "0x1017 accepts the producer heartbeat time and reads it back.",
    ),
    # 4 -------------------------------------------------------------- PDO mapping
    Clause(
        "D4.1",
        "RPDO1 = controlword + target",
        "RPDO1 accepts the mapping 0x6040 (16 bit) + 0x607A (32 bit), transmission type 1, by the CiA 301"
        " remap sequence, and reads it back.",
    ),
    Clause(
        "D4.2",
        "TPDO1 = status + position, TPDO2",
        "TPDO1 accepts 0x6041 (16 bit) + 0x6064 (32 bit) and TPDO2 0x606C (32 bit), transmission type 1, and"
        " both read back.",
    ),
    Clause(
        "D4.3",
        "TPDOs answer each SYNC",
        "In operational every SYNC is answered by one TPDO1 (6 bytes) and one TPDO2 (4 bytes), whose"
        " statusword and position agree with 0x6041 and 0x6064 read by SDO.",
    ),
    # 5 -------------------------------------------------------------- drive state machine
    Clause(
        "D5.1",
        "Shutdown",
        "Controlword 0x0006 moves switch on disabled to ready to switch on (transition 2) within"
        f" {STATE_TRANSITION_S:g} s.",
    ),
    Clause(
        "D5.2",
        "Switch on",
        "Controlword 0x0007 moves ready to switch on to switched on (transition 3).",
    ),
    Clause(
        "D5.3",
        "Enable operation",
        "Controlword 0x000F moves switched on to operation enabled (transition 4).",
    ),
    Clause(
        "D5.4",
        "Disable operation",
        "Controlword 0x0007 moves operation enabled to switched on (transition 5).",
    ),
    Clause(
        "D5.5",
        "Quick stop",
        "Controlword 0x0002 moves operation enabled to quick stop active (transition 11); with a quick stop"
        " option code 0x605A of 1-3 the drive then goes on to switch on disabled (transition 12).",
    ),
    Clause(
        "D5.6",
        "Disable voltage",
        "Controlword 0x0000 moves ready to switch on, switched on or quick stop active to switch on"
        " disabled (transitions 7, 10, 12).",
    ),
    Clause(
        "D5.7",
        "Fault reset",
        "A rising edge of controlword bit 7 (0x0000 then 0x0080) moves fault to switch on disabled"
        " (transition 15).",
    ),
    # 6 -------------------------------------------------------------- cyclic synchronous position
    Clause(
        "D6.1",
        "CSP following error",
        "Given an RPDO1 setpoint before each SYNC in CSP (0x6060 = 8), the drive stays in operation enabled"
        " and the position it reports follows the test trajectory within the following error limit"
        f" (default {MAX_FOLLOWING_ERROR_COUNTS} counts), compared at the measured delay.",
    ),
    Clause(
        "D6.2",
        "Setpoint to position delay",
        "The position reported in TPDO1 follows the setpoint with a delay of at most the delay limit"
        f" (default {MAX_DELAY_CYCLES} SYNC cycles).",
    ),
    # 7 -------------------------------------------------------------- PDO timing
    Clause(
        "D7.1",
        "One TPDO1 and TPDO2 per SYNC",
        "At the loop rate every SYNC is answered by exactly one TPDO1 and one TPDO2: none missing, none"
        " extra.",
    ),
    Clause(
        "D7.2",
        "TPDOs within the cycle",
        f"At least {IN_CYCLE_FRACTION:.0%} of the TPDOs arrive within their cycle: before the next SYNC,"
        " or within one period of their own SYNC where the host sent the next one early.",
    ),
    # 8 -------------------------------------------------------------- emergency
    Clause(
        "D8.1",
        "EMCY on a following-error fault",
        "A following error beyond 0x6065 for longer than 0x6066 puts the drive in fault, and it sends an"
        " EMCY with a non-zero error code and error register bit 0 set; 0x603F, if present, holds that code.",
    ),
    Clause(
        "D8.2",
        "Error reset after fault reset",
        "After the fault reset the drive sends an EMCY with error code 0x0000 (error reset) and 0x1001"
        " reads 0.",
    ),
)

TIMING_CLAUSES = frozenset({"D1.2", "D4.3", "D6.2", "D7.1", "D7.2"})
"""The clauses judged on *when* the drive answers (heartbeat period, a TPDO per SYNC, within its
cycle, the setpoint's delay in cycles): a drive simulated on a machine starved of CPU fails them by
itself, so tests against a simulator judge them without requiring a pass (tests/conformance_policy.py)."""

_BY_ID = {c.id: c for c in CLAUSES}


def clause(clause_id: str) -> Clause:
    """The clause with this id (KeyError if none)."""
    return _BY_ID[clause_id]


def section_clauses(section: int) -> tuple[Clause, ...]:
    """The clauses of one section, in order."""
    return tuple(c for c in CLAUSES if c.id.split(".")[0] == f"D{section}")
