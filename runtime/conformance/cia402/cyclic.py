"""The SYNC loop at absolute deadlines, with RPDO1 per cycle as a plan says; the TPDOs that answer
a burst of SYNCs (D4.3); the plan that enables the drive by RPDO1."""

from __future__ import annotations

import itertools
import struct
import time
from collections.abc import Callable

import can

from drivers.cia402.statemachine import FAULT_STATES, SWITCH_ON, State, decode_statusword, next_command
from runtime.clock import RealTimeClock
from runtime.conformance.cia402.harness import NodeSuiteBase, _Abort
from runtime.conformance.cia402.objects import SYNC_COB_ID
from runtime.conformance.cia402.options import DRAIN_S, PDO_CHECK_PERIOD_S
from runtime.conformance.cia402.recording import CyclicRun, _tpdo1_fields
from runtime.conformance.cia402_clauses import PDO_CHECK_SYNCS, POSITION_AGREEMENT_COUNTS, STATE_TRANSITION_S


class CyclicSteps(NodeSuiteBase):
    """The SYNC loop of ``Cia402Conformance`` and its first use, D4.3."""

    # 3 ---------------------------------------------------------------- PDOs at the loop rate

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
