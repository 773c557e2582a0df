"""python-can's slcan driver, reading whatever the serial port holds in one call and never
waiting for the port to drain.

Three changes to python-can 4.6.1's ``slcanBus``, nothing else:

* ``_read`` took the port's bytes one ``read(1)`` at a time: a syscall per byte, ~20 per
  frame, each also handing the GIL back and forth with the control loop, so at 1 kHz the
  reader fell behind (90 % of the TPDOs in their cycle over a pty).  Here it reads every
  waiting byte at once, as upstream does since python-can issue #2027 / pull request #2028
  (merged February 2026, in no release yet).  Measured 64 -> 13 us of CPU per received frame
  (``benchmarks/slcan_rtt.py``).
* ``_recv_internal`` returned "no message" for every line that is not a frame (the
  adapter's "z" acknowledgement of each sent frame, the answers to the open commands), so a
  ``recv(0)`` loop draining the bus once a cycle stopped at the first one with frames still
  waiting.  Here it reads on while a complete line is buffered or bytes are waiting.
* ``_write`` flushed after every command: ``tcdrain``, which blocks until the adapter has
  taken the bytes (on a pty, until the other process has read them; on USB CDC, a transfer).
  A control loop sending a SYNC and two RPDOs a cycle must not wait on the adapter: the
  kernel sends the bytes as soon as it can either way.

Drop ``_read`` once a python-can release carries the upstream fix.
"""

from __future__ import annotations

import can
import serial
from can.exceptions import error_check
from can.interfaces.slcan import slcanBus


def _line_end(buffer: bytearray) -> int:
    """Index of the first CR (ends an answer or a frame) or BEL (an error) in ``buffer``, or -1."""
    ends = [i for i in (buffer.find(slcanBus._OK), buffer.find(slcanBus._ERROR)) if i >= 0]
    return min(ends) if ends else -1


class BufferedSlcanBus(slcanBus):
    """``slcanBus`` reading every byte the port holds per call, writing without ``tcdrain``."""

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while True:
            msg, filtered = super()._recv_internal(timeout)
            if msg is not None or not self._line_waiting():
                return msg, filtered

    def _line_waiting(self) -> bool:
        """Whether another line can be read without waiting: queued, buffered whole, or bytes in."""
        buffered = _line_end(self._buffer) >= 0
        return bool(self._queue.qsize()) or buffered or self.serialPortOrig.in_waiting > 0

    def _write(self, string: str) -> None:
        with error_check("Could not write to serial device"):
            self.serialPortOrig.write(string.encode() + self.LINE_TERMINATOR)

    def _read(self, timeout: float | None) -> str | None:
        """The next answer or frame, terminator included, or None after ``timeout`` s."""
        deadline = serial.Timeout(timeout)
        buffer = self._buffer
        port = self.serialPortOrig
        with error_check("Could not read from serial device"):
            while True:
                end = _line_end(buffer)
                if end >= 0:
                    line = buffer[: end + 1].decode()
                    del buffer[: end + 1]
                    return line
                waiting = port.in_waiting
                if not waiting and deadline.expired():
                    return None  # recv(0): nothing waiting, and no waiting for it
                # every waiting byte at once; with none waiting, read(1) waits up to the port's timeout
                chunk = port.read(max(1, waiting))
                if chunk:
                    buffer.extend(chunk)
                elif deadline.expired():
                    return None
