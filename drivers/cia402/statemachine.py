"""The CiA 402 drive state machine: statusword -> state, controlword commands, and the walk.

States and their statusword patterns (CiA 402-2 / IEC 61800-7-201, bits
0-3, 5 and 6; ``x`` = don't care)::

    not ready to switch on   xxxx xxxx x0xx 0000
    switch on disabled       xxxx xxxx x1xx 0000
    ready to switch on       xxxx xxxx x01x 0001
    switched on              xxxx xxxx x01x 0011
    operation enabled        xxxx xxxx x01x 0111
    quick stop active        xxxx xxxx x00x 0111
    fault reaction active    xxxx xxxx x0xx 1111
    fault                    xxxx xxxx x0xx 1000

Commands (controlword bits 0-3 and 7): shutdown 0x06, switch on 0x07,
enable operation 0x0F, disable voltage 0x00, quick stop 0x02, fault reset
0x80 on a rising edge of bit 7.

``walk`` drives a state machine to ``operation enabled`` or to ``switch on
disabled`` one transition at a time, polling the statusword, and raises
``DeviceTimeoutError`` naming the state it stuck in (``DeviceFaultError`` if
that state is a fault).  The paths::

    to operation enabled: fault -(reset)-> switch on disabled -(shutdown)-> ready to switch on
        -(switch on)-> switched on -(enable operation)-> operation enabled;
        quick stop active -(disable voltage)-> switch on disabled -> ...
    to switch on disabled: operation enabled -(quick stop)-> quick stop active, wait until the
        drive has stopped (it leaves for switch on disabled itself with quick stop option codes
        1-3, or reports target reached, bit 10, with 5-7) -(disable voltage)-> switch on disabled;
        ready to switch on / switched on -(disable voltage)-> switch on disabled

``not ready to switch on`` and ``fault reaction active`` leave by themselves:
the walk waits.  Walking to ``switch on disabled`` from ``fault`` does not
reset the fault: the power stage is off there already, so that walk ends.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from enum import StrEnum

from drivers.errors import DeviceFaultError, DeviceTimeoutError


class State(StrEnum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# (mask, value, state), tried in order; the 0x4F patterns do not look at bit 5 (quick stop).
_PATTERNS = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

SHUTDOWN = 0x0006
SWITCH_ON = 0x0007
ENABLE_OPERATION = 0x000F
DISABLE_VOLTAGE = 0x0000
QUICK_STOP = 0x0002
FAULT_RESET = 0x0080

STATUS_FAULT = 1 << 3
STATUS_TARGET_REACHED = 1 << 10

FAULT_STATES = (State.FAULT, State.FAULT_REACTION_ACTIVE)
GOALS = (State.OPERATION_ENABLED, State.SWITCH_ON_DISABLED)

POLL_S = 0.002
"""Pause between statusword reads of a walk: paces the SDO polling, synchronises nothing."""


def decode_statusword(statusword: int) -> State | None:
    """The state ``statusword`` shows, or None for a pattern the profile does not define."""
    for mask, value, state in _PATTERNS:
        if statusword & mask == value:
            return state
    return None


def next_command(statusword: int, goal: State) -> int | None:
    """The controlword that moves a drive showing ``statusword`` one transition toward ``goal``.

    None when there is nothing to send: the drive is there, or it moves on by itself.
    """
    state = decode_statusword(statusword)
    if state is goal or state in (None, State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
        return None
    if goal is State.OPERATION_ENABLED:
        return {
            State.SWITCH_ON_DISABLED: SHUTDOWN,
            State.READY_TO_SWITCH_ON: SWITCH_ON,
            State.SWITCHED_ON: ENABLE_OPERATION,
            State.QUICK_STOP_ACTIVE: DISABLE_VOLTAGE,
            State.FAULT: FAULT_RESET,
        }[state]
    if goal is State.SWITCH_ON_DISABLED:
        if state is State.FAULT:
            return None
        if state is State.OPERATION_ENABLED:
            return QUICK_STOP
        if state is State.QUICK_STOP_ACTIVE and not statusword & STATUS_TARGET_REACHED:
            return None  # still on the quick-stop ramp
        return DISABLE_VOLTAGE
    raise ValueError(f"a walk goes to one of {', '.join(GOALS)}, not {goal}")


def walk(
    read_statusword: Callable[[], int],
    write_controlword: Callable[[int], None],
    goal: State,
    timeout: float,
    device: str,
    *,
    fault_detail: Callable[[], str] | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> None:
    """Bring a drive to ``goal`` within ``timeout`` seconds.

    Each state is given its command once, on entry (so a fault reset is one
    rising edge: bit 7 is cleared first).  Raises ``DeviceTimeoutError``
    naming the state the drive stuck in, or ``DeviceFaultError`` (with
    ``fault_detail()``, e.g. the decoded error code) when it stuck in a fault
    on the way to ``operation enabled``.  ``clock``/``sleep`` are for tests.
    """
    deadline = clock() + timeout
    commanded: tuple[State | None, int] | None = None  # (state, command) last sent
    while True:
        statusword = read_statusword()
        state = decode_statusword(statusword)
        if state is goal or (goal is State.SWITCH_ON_DISABLED and state is State.FAULT):
            return
        command = next_command(statusword, goal)
        if command is not None and commanded != (state, command):
            if command == FAULT_RESET:
                write_controlword(DISABLE_VOLTAGE)
            write_controlword(command)
            commanded = (state, command)
        if clock() > deadline:
            shown = state or "no state (undefined statusword pattern)"
            text = (
                f"stuck in '{shown}' (statusword 0x{statusword:04X})"
                f" on the way to '{goal}' after {timeout:g} s"
            )
            if state in FAULT_STATES and goal is State.OPERATION_ENABLED:
                detail = fault_detail() if fault_detail is not None else ""
                raise DeviceFaultError(device, f"{text}{': ' + detail if detail else ''}")
            raise DeviceTimeoutError(f"{device}: {text}")
        sleep(POLL_S)
