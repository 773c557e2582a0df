"""Step 2b: the CiA 402 state machine walked by SDO controlwords, one transition per clause, the
statusword decoded after each (D5.1-D5.6); the walk back to 'switch on disabled'."""

from __future__ import annotations

from collections.abc import Sequence

from drivers.cia402.statemachine import (
    DISABLE_VOLTAGE,
    ENABLE_OPERATION,
    FAULT_RESET,
    QUICK_STOP,
    SHUTDOWN,
    SWITCH_ON,
    State,
    walk,
)
from runtime.conformance.cia402.harness import NodeSuiteBase
from runtime.conformance.cia402_clauses import STATE_TRANSITION_S


class StateMachineSteps(NodeSuiteBase):
    """The state machine of ``Cia402Conformance``."""

    # 2 ---------------------------------------------------------------- state machine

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
