"""A provoked fault: a tiny following error window and a target step beyond it, the EMCY (D8.1),
then the fault reset (D5.7) and the error reset EMCY (D8.2).  A drive that does not fault makes
these clauses "not testable from host"."""

from __future__ import annotations

from canopen.sdo import SdoAbortedError

from drivers.cia402.emcy import Emcy
from drivers.cia402.statemachine import (
    DISABLE_VOLTAGE,
    ENABLE_OPERATION,
    FAULT_RESET,
    STATUS_FAULT,
    State,
    decode_statusword,
)
from runtime.conformance.cia402.harness import NodeSuiteBase
from runtime.conformance.cia402.options import HOLD_CYCLES
from runtime.conformance.cia402.recording import _tpdo1_fields
from runtime.conformance.cia402_clauses import (
    FAULT_REPORT_S,
    FAULT_STEP_COUNTS,
    FAULT_TIMEOUT_MS,
    FAULT_WINDOW_COUNTS,
    STATE_TRANSITION_S,
)


class FaultSteps(NodeSuiteBase):
    """The provoked fault of ``Cia402Conformance``."""

    # 3 ---------------------------------------------------------------- fault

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
