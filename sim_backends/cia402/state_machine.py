"""The CiA 402 power drive state machine (pure: controlword in, state and statusword bits out).

States and their statusword bits 0-6 (bit 0 ready to switch on, 1 switched on, 2 operation
enabled, 3 fault, 4 voltage enabled, 5 quick stop, 6 switch on disabled)::

    NOT_READY_TO_SWITCH_ON  0x00     SWITCH_ON_DISABLED     0x40
    READY_TO_SWITCH_ON      0x21     SWITCHED_ON            0x33
    OPERATION_ENABLED       0x37     QUICK_STOP_ACTIVE      0x17
    FAULT_REACTION_ACTIVE   0x1F     FAULT                  0x08

Bit 4 (voltage enabled) is set where high voltage is applied to the power stage: from switched on
(transition 3 applies it) through operation enabled, quick stop active and fault reaction active;
in ready to switch on it "may be applied" but is not.  Bit 5 (quick stop, active low) is set in
ready to switch on, switched on and operation enabled.

Controlword commands (bits 7, 3, 2, 1, 0; x = any): shutdown 0xx110, switch on 00111, switch on +
enable operation 01111, disable voltage 0xx0x, quick stop 0x01x, disable operation 00111, enable
operation 01111; fault reset is the rising edge of bit 7 (while bit 7 stays set nothing else is
decoded).  Transition numbers in the comments are those of CiA 402.  Transitions that need motion
(quick stop and fault reaction ramps) are finished by the drive calling ``stopped``.
"""

from __future__ import annotations

import enum


class PowerState(enum.Enum):
    """The eight states of the CiA 402 power drive state machine."""

    NOT_READY_TO_SWITCH_ON = 0x00
    SWITCH_ON_DISABLED = 0x40
    READY_TO_SWITCH_ON = 0x21
    SWITCHED_ON = 0x33
    OPERATION_ENABLED = 0x37
    QUICK_STOP_ACTIVE = 0x17
    FAULT_REACTION_ACTIVE = 0x1F
    FAULT = 0x08

    @property
    def statusword_bits(self) -> int:
        """Statusword bits 0-6 in this state."""
        return self.value

    @property
    def voltage_enabled(self) -> bool:
        """High voltage on the power stage (statusword bit 4)."""
        return bool(self.value & 0x10)

    @property
    def torque_on(self) -> bool:
        """Whether the drive controls the motor (operation enabled, quick stop, fault reaction)."""
        return self in _TORQUE_ON


# states in which the controlword is not acted on
_DEAF = (PowerState.NOT_READY_TO_SWITCH_ON, PowerState.FAULT_REACTION_ACTIVE)
_TORQUE_ON = frozenset(
    {PowerState.OPERATION_ENABLED, PowerState.QUICK_STOP_ACTIVE, PowerState.FAULT_REACTION_ACTIVE}
)


class Command(enum.Enum):
    """Device control commands decoded from the controlword."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"  # also "disable operation" (same bits)
    ENABLE_OPERATION = "enable operation"  # also "switch on + enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


FAULT_RESET_BIT = 1 << 7
HALT_BIT = 1 << 8


def decode(controlword: int, previous: int) -> Command | None:
    """The command in ``controlword`` given the controlword before it (for the bit 7 edge)."""
    if controlword & FAULT_RESET_BIT:
        return None if previous & FAULT_RESET_BIT else Command.FAULT_RESET
    if not controlword & 0x2:
        return Command.DISABLE_VOLTAGE
    if not controlword & 0x4:
        return Command.QUICK_STOP
    if not controlword & 0x1:
        return Command.SHUTDOWN
    if not controlword & 0x8:
        return Command.SWITCH_ON
    return Command.ENABLE_OPERATION


# (state, command) -> next state, for the transitions a command causes directly
_S = PowerState
_C = Command
_TRANSITIONS: dict[tuple[PowerState, Command], PowerState] = {
    (_S.SWITCH_ON_DISABLED, _C.SHUTDOWN): _S.READY_TO_SWITCH_ON,  # 2
    (_S.READY_TO_SWITCH_ON, _C.SWITCH_ON): _S.SWITCHED_ON,  # 3
    (_S.READY_TO_SWITCH_ON, _C.ENABLE_OPERATION): _S.OPERATION_ENABLED,  # 3 + 4
    (_S.SWITCHED_ON, _C.ENABLE_OPERATION): _S.OPERATION_ENABLED,  # 4
    (_S.OPERATION_ENABLED, _C.SWITCH_ON): _S.SWITCHED_ON,  # 5 (disable operation)
    (_S.SWITCHED_ON, _C.SHUTDOWN): _S.READY_TO_SWITCH_ON,  # 6
    (_S.READY_TO_SWITCH_ON, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 7
    (_S.READY_TO_SWITCH_ON, _C.QUICK_STOP): _S.SWITCH_ON_DISABLED,  # 7
    (_S.OPERATION_ENABLED, _C.SHUTDOWN): _S.READY_TO_SWITCH_ON,  # 8
    (_S.OPERATION_ENABLED, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 9
    (_S.SWITCHED_ON, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 10
    (_S.SWITCHED_ON, _C.QUICK_STOP): _S.SWITCH_ON_DISABLED,  # 10
    (_S.OPERATION_ENABLED, _C.QUICK_STOP): _S.QUICK_STOP_ACTIVE,  # 11
    (_S.QUICK_STOP_ACTIVE, _C.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,  # 12
    (_S.FAULT, _C.FAULT_RESET): _S.SWITCH_ON_DISABLED,  # 15
}


def quick_stop_stays_active(option_code: int) -> bool:
    """0x605A 5-8 stay in quick stop active after the stop (and allow transition 16); 0-4 do not."""
    return 5 <= option_code <= 8


class PowerStateMachine:
    """The state, advanced by controlwords, faults and the drive's "stopped" notice."""

    def __init__(self) -> None:
        self.state = PowerState.NOT_READY_TO_SWITCH_ON
        self._controlword = 0

    def initialised(self) -> None:
        """Self-test done after power-on or reset (transition 1)."""
        self.state = PowerState.SWITCH_ON_DISABLED
        self._controlword = 0

    def controlword(self, controlword: int, quick_stop_option: int) -> Command | None:
        """Apply a controlword; return the command it carried (the new state is ``state``).

        A command with no transition from the present state changes nothing.  Quick stop with
        option code 0 (disable drive function) goes straight through quick stop active to switch
        on disabled (transitions 11 + 12).
        """
        command = decode(controlword, self._controlword)
        self._controlword = controlword
        if command is None or self.state in _DEAF:
            return command
        if (
            self.state is PowerState.QUICK_STOP_ACTIVE
            and command is Command.ENABLE_OPERATION
            and quick_stop_stays_active(quick_stop_option)
        ):
            self.state = PowerState.OPERATION_ENABLED  # 16
            return command
        new_state = _TRANSITIONS.get((self.state, command))
        if new_state is PowerState.QUICK_STOP_ACTIVE and quick_stop_option == 0:
            new_state = PowerState.SWITCH_ON_DISABLED
        if new_state is not None:
            self.state = new_state
        return command

    def fault(self) -> None:
        """A fault occurred (transition 13); a fault during the reaction or in fault changes nothing."""
        if self.state not in (PowerState.FAULT_REACTION_ACTIVE, PowerState.FAULT):
            self.state = PowerState.FAULT_REACTION_ACTIVE

    def stopped(self, quick_stop_option: int) -> None:
        """The drive's own stop ramp has ended: finish fault reaction (14) or quick stop (12)."""
        if self.state is PowerState.FAULT_REACTION_ACTIVE:
            self.state = PowerState.FAULT
        elif self.state is PowerState.QUICK_STOP_ACTIVE and not quick_stop_stays_active(quick_stop_option):
            self.state = PowerState.SWITCH_ON_DISABLED
