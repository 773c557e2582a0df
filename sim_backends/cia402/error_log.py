"""CiA 301 error bookkeeping of one drive: active errors, 0x1001, 0x1003 and 0x603F (pure).

Error register bits (0x1001) follow the EMCY code's class: bit 0 generic (set whenever any error
is active), bit 1 current (0x2xxx), bit 2 voltage (0x3xxx), bit 3 temperature (0x4xxx), bit 4
communication (0x81xx, 0x82xx), bit 5 device profile specific (the CiA 402 drive codes 0x5xxx-0x7xxx
and 0x83xx-0x8Fxx, e.g. 0x8611 following error), bit 7 manufacturer specific (0xFFxx).

The pre-defined error field (0x1003) is a history, newest first, of at most ``HISTORY`` entries
(error code in bits 0-15, additional information 0 in bits 16-31).  It survives a fault reset, as
a history should, and is cleared by writing 0 to 0x1003:00 or by a reset of the node.
"""

from __future__ import annotations

from collections import deque

GENERIC = 1 << 0
CURRENT = 1 << 1
VOLTAGE = 1 << 2
TEMPERATURE = 1 << 3
COMMUNICATION = 1 << 4
DEVICE_PROFILE = 1 << 5
MANUFACTURER = 1 << 7


def error_register_bits(code: int) -> int:
    """The 0x1001 bits an active error with EMCY ``code`` sets."""
    if not 0 < code <= 0xFFFF:
        raise ValueError(f"an EMCY error code is 0x0001..0xFFFF, got 0x{code:X}")
    group = code >> 12
    bits = GENERIC
    if group == 0x2:
        bits |= CURRENT
    elif group == 0x3:
        bits |= VOLTAGE
    elif group == 0x4:
        bits |= TEMPERATURE
    elif code >> 8 in (0x81, 0x82):
        bits |= COMMUNICATION
    elif code >> 8 == 0xFF:
        bits |= MANUFACTURER
    elif 0x5 <= group <= 0x8:
        bits |= DEVICE_PROFILE
    return bits


class ErrorLog:
    """Which errors are active, and the history."""

    HISTORY = 8  # 0x1003 sub-indices 1..8

    def __init__(self) -> None:
        self._active: dict[int, int] = {}  # code -> register bits
        self._history: deque[int] = deque(maxlen=self.HISTORY)
        self.error_code = 0  # 0x603F: the code of the fault the drive is in, 0 if none

    @property
    def register(self) -> int:
        """0x1001."""
        bits = 0
        for value in self._active.values():
            bits |= value
        return bits

    @property
    def history(self) -> tuple[int, ...]:
        """0x1003 entries, newest first."""
        return tuple(self._history)

    def occurred(self, code: int, *, fault: bool) -> int:
        """Record an error (a ``fault`` also sets 0x603F); return the error register after it."""
        self._active[code] = error_register_bits(code)
        self._history.appendleft(code)
        if fault:
            self.error_code = code
        return self.register

    def reset(self) -> bool:
        """Fault reset: no error active any more; return whether one was."""
        was_active = bool(self._active)
        self._active.clear()
        self.error_code = 0
        return was_active

    def clear_history(self) -> None:
        """Empty 0x1003 (a write of 0 to 0x1003:00)."""
        self._history.clear()
