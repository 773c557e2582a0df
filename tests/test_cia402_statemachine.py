"""drivers.cia402.statemachine: statusword decoding, the commands, and the walk against a drive model.

The drive model is the simulated drive's own state machine (``sim_backends.cia402.state_machine``),
an independent implementation of the same profile; time is a fake clock, so no test waits.
"""

from __future__ import annotations

import pytest

from drivers.cia402 import statemachine as sm
from drivers.cia402.statemachine import State, decode_statusword, next_command, walk
from drivers.errors import DeviceFaultError, DeviceTimeoutError
from sim_backends.cia402.state_machine import PowerState, PowerStateMachine

# Statuswords as drives send them: bits 0-6 of the state plus others (remote 0x200, target reached 0x400).
CANONICAL = [
    (0x0000, State.NOT_READY_TO_SWITCH_ON),
    (0x0250, State.SWITCH_ON_DISABLED),  # bit 4 voltage present, bit 9 remote: ignored
    (0x0231, State.READY_TO_SWITCH_ON),
    (0x0233, State.SWITCHED_ON),
    (0x1637, State.OPERATION_ENABLED),  # bit 12 (CSP: target used), bit 10, bit 9
    (0x0617, State.QUICK_STOP_ACTIVE),
    (0x021F, State.FAULT_REACTION_ACTIVE),
    (0x0218, State.FAULT),
]


@pytest.mark.parametrize(("statusword", "state"), CANONICAL)
def test_decode_statusword(statusword: int, state: State) -> None:
    assert decode_statusword(statusword) is state


def test_the_simulated_drives_statuswords_decode_to_its_states() -> None:
    for power_state in PowerState:
        assert decode_statusword(power_state.statusword_bits) == State[power_state.name]


def test_an_undefined_pattern_is_no_state() -> None:
    assert decode_statusword(0x0001) is None  # ready to switch on without quick stop: not a state


@pytest.mark.parametrize(
    ("statusword", "goal", "command"),
    [
        (0x0250, State.OPERATION_ENABLED, sm.SHUTDOWN),
        (0x0231, State.OPERATION_ENABLED, sm.SWITCH_ON),
        (0x0233, State.OPERATION_ENABLED, sm.ENABLE_OPERATION),
        (0x0617, State.OPERATION_ENABLED, sm.DISABLE_VOLTAGE),
        (0x0218, State.OPERATION_ENABLED, sm.FAULT_RESET),
        (0x021F, State.OPERATION_ENABLED, None),
        (0x0000, State.OPERATION_ENABLED, None),
        (0x1637, State.OPERATION_ENABLED, None),
        (0x1637, State.SWITCH_ON_DISABLED, sm.QUICK_STOP),
        (0x0217, State.SWITCH_ON_DISABLED, None),  # on the quick stop ramp
        (0x0617, State.SWITCH_ON_DISABLED, sm.DISABLE_VOLTAGE),  # stopped (target reached)
        (0x0233, State.SWITCH_ON_DISABLED, sm.DISABLE_VOLTAGE),
        (0x0231, State.SWITCH_ON_DISABLED, sm.DISABLE_VOLTAGE),
        (0x0218, State.SWITCH_ON_DISABLED, None),
    ],
)
def test_next_command(statusword: int, goal: State, command: int | None) -> None:
    assert next_command(statusword, goal) == command


def test_a_walk_goes_to_one_of_two_goals() -> None:
    with pytest.raises(ValueError, match="a walk goes to"):
        next_command(0x0250, State.SWITCHED_ON)


class Drive:
    """The simulated drive's state machine behind SDO-like read/write calls.

    The drive moves on by itself the way a drive does: it finishes initialising, a fault reaction
    or a quick stop ramp ``ramp_reads`` statusword reads after entering the state.  ``deaf``
    drives ignore every controlword.
    """

    def __init__(
        self, state: PowerState, *, option: int = 2, ramp_reads: int = 2, deaf: bool = False
    ) -> None:
        self.machine = PowerStateMachine()
        self.machine.state = state
        self.option = option
        self.ramp_reads = ramp_reads
        self.deaf = deaf
        self.written: list[int] = []
        self._reads_in_state = 0
        self._last_state = state
        self._stopped = False

    def read(self) -> int:
        state = self.machine.state
        self._reads_in_state = self._reads_in_state + 1 if state is self._last_state else 1
        self._last_state = state
        if self._reads_in_state > self.ramp_reads:
            if state is PowerState.NOT_READY_TO_SWITCH_ON:
                self.machine.initialised()
            elif state in (PowerState.FAULT_REACTION_ACTIVE, PowerState.QUICK_STOP_ACTIVE):
                self._stopped = state is PowerState.QUICK_STOP_ACTIVE
                self.machine.stopped(self.option)
        target_reached = 0x400 if self._stopped and self.machine.state is PowerState.QUICK_STOP_ACTIVE else 0
        return self.machine.state.statusword_bits | 0x200 | target_reached

    def write(self, controlword: int) -> None:
        self.written.append(controlword)
        if not self.deaf:
            self.machine.controlword(controlword, self.option)


class FakeTime:
    def __init__(self) -> None:
        self.now = 0.0

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


def run(drive: Drive, goal: State, timeout: float = 0.1, **kwargs: object) -> None:
    fake = FakeTime()
    walk(
        drive.read,
        drive.write,
        goal,
        timeout,
        "left pan (node 1)",
        clock=fake.clock,
        sleep=fake.sleep,
        **kwargs,
    )


@pytest.mark.parametrize(
    ("start", "option", "commands"),
    [
        (PowerState.SWITCH_ON_DISABLED, 2, [0x06, 0x07, 0x0F]),
        (PowerState.READY_TO_SWITCH_ON, 2, [0x07, 0x0F]),
        (PowerState.SWITCHED_ON, 2, [0x0F]),
        (PowerState.OPERATION_ENABLED, 2, []),
        (PowerState.NOT_READY_TO_SWITCH_ON, 2, [0x06, 0x07, 0x0F]),
        (PowerState.FAULT, 2, [0x00, 0x80, 0x06, 0x07, 0x0F]),  # bit 7 cleared first: a rising edge
        (PowerState.FAULT_REACTION_ACTIVE, 2, [0x00, 0x80, 0x06, 0x07, 0x0F]),
        (PowerState.QUICK_STOP_ACTIVE, 6, [0x00, 0x06, 0x07, 0x0F]),
    ],
)
def test_walk_to_operation_enabled(start: PowerState, option: int, commands: list[int]) -> None:
    drive = Drive(start, option=option)
    run(drive, State.OPERATION_ENABLED)
    assert drive.machine.state is PowerState.OPERATION_ENABLED
    assert drive.written == commands


@pytest.mark.parametrize(
    ("start", "option", "commands"),
    [
        (PowerState.OPERATION_ENABLED, 2, [0x02]),  # the drive leaves quick stop active by itself
        (PowerState.OPERATION_ENABLED, 6, [0x02, 0x00]),  # it stays there: voltage off once stopped
        (PowerState.SWITCHED_ON, 2, [0x00]),
        (PowerState.READY_TO_SWITCH_ON, 2, [0x00]),
        (PowerState.SWITCH_ON_DISABLED, 2, []),
    ],
)
def test_walk_to_switch_on_disabled(start: PowerState, option: int, commands: list[int]) -> None:
    drive = Drive(start, option=option)
    run(drive, State.SWITCH_ON_DISABLED)
    assert drive.machine.state is PowerState.SWITCH_ON_DISABLED
    assert drive.written == commands


def test_walking_a_faulted_drive_to_switch_on_disabled_leaves_the_fault_alone() -> None:
    drive = Drive(PowerState.FAULT)
    run(drive, State.SWITCH_ON_DISABLED)
    assert drive.machine.state is PowerState.FAULT and drive.written == []


def test_a_drive_that_ignores_commands_times_out_naming_its_state() -> None:
    drive = Drive(PowerState.SWITCH_ON_DISABLED, deaf=True)
    with pytest.raises(DeviceTimeoutError) as info:
        run(drive, State.OPERATION_ENABLED, timeout=0.05)
    assert str(info.value) == (
        "left pan (node 1): stuck in 'switch on disabled' (statusword 0x0240)"
        " on the way to 'operation enabled' after 0.05 s"
    )
    assert drive.written == [0x06]  # each state gets its command once


def test_a_drive_stuck_in_fault_is_a_fault_error_with_the_detail() -> None:
    drive = Drive(PowerState.FAULT, deaf=True)
    with pytest.raises(
        DeviceFaultError, match=r"stuck in 'fault' .*: error code 0x8611 following error"
    ) as info:
        run(drive, State.OPERATION_ENABLED, fault_detail=lambda: "error code 0x8611 following error")
    assert info.value.device == "left pan (node 1)"
