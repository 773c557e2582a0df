"""gazeloop's slcan bus: python-can's ``slcanBus`` opens the adapter; this module reads and writes
the frames, and no byte the adapter sends can make it raise.

``BufferedSlcanBus`` is what ``can://slcan/...`` opens, for the heads, the conformance suite's
canopen ``Network`` and the benchmarks.  python-can's constructor opens the serial port and runs
the adapter's open sequence (close, bitrate, open); after that every frame goes through the two
methods python-can's ``BusABC`` documents for a bus implementation to provide, ``send`` and
``_recv_internal`` (its docstring: "New implementations should always override this method instead
of recv"), on the pyserial port the constructor opened (``serialPortOrig``, checked at
construction).  No private part of python-can is used, so python-can has no upper bound; its
lower bound and the releases tested are ``SUPPORTED_PYTHON_CAN``, as ``pyproject.toml`` has them.

The bus differs from python-can's (4.3 to 4.6) in four ways:

* Device bytes never raise.  python-can decodes each line with ``int(.., 16)`` and
  ``bytearray.fromhex``: one malformed line (``t12Z1AA``) raised ``ValueError`` out of ``recv``,
  which killed the ``can.Notifier`` thread of a canopen ``Network``; a non-ASCII byte made every
  later ``recv`` raise, the line never leaving the buffer; a line without an end grew the buffer
  without bound.  Here each line goes through ``parse_slcan_line``: one that is neither a frame nor
  an adapter's answer is dropped and counted (``malformed_lines``, ``last_malformed``), and reading
  goes on with the next line.  A run of bytes longer than any slcan line is one malformed line,
  whatever its length, and takes no more memory than ``MAX_LINE_BYTES``.
* Every waiting byte is read at once: python-can reads one byte per ``read(1)``, a syscall each
  (~20 a frame) handing the GIL back and forth with the control loop; at 1 kHz the reader fell
  behind (90 % of the TPDOs in their cycle over a pty).  Measured 64 -> 13 us of CPU per received
  frame (``benchmarks/slcan_rtt.py``).
* ``recv(0)`` reads on past lines that are not frames (the adapter's "z" acknowledgement of each
  sent frame, the answers to the open commands) while more is waiting, so a loop draining the bus
  once a cycle gets every frame waiting, not just those before the first acknowledgement.  A flood
  of such lines cannot hold it: past its deadline it skips at most ``MAX_SKIPS_PAST_DEADLINE``.
* ``send`` does not flush: python-can's ``tcdrain`` blocks until the adapter has taken the bytes
  (on a pty, until the other process has read them; on USB CDC, a transfer).  A control loop
  sending a SYNC and two RPDOs a cycle must not wait on the adapter: the kernel sends the bytes as
  soon as it can either way.

python-can's ``get_version`` and ``get_serial_number`` read the port themselves: call them before
receiving, or lines they read past are lost.
"""

from __future__ import annotations

import binascii
import logging
import re
import time
from dataclasses import dataclass
from typing import Any

import can
import serial
from can.interfaces.slcan import slcanBus
from can.util import CAN_FD_DLC, len2dlc

from drivers.errors import BackendUnavailableError

log = logging.getLogger(__name__)

SUPPORTED_PYTHON_CAN = ">=4.5, !=4.6.0 (tested: 4.5.0, 4.6.1)"
"""The python-can releases gazeloop declares (4.6.0's slcanBus cannot set a bitrate)."""

MAX_LINE_BYTES = 1 + 8 + 1 + 2 * 64 + 4 + 1
"""The longest slcan line: an extended CAN FD frame ("B"), 8 id digits, DLC, 64 data bytes, a
4-digit timestamp and CR."""

MAX_SKIPS_PAST_DEADLINE = 256
"""Lines that are no frame one ``recv`` reads past once its timeout is over (a cycle's traffic
has a handful: one acknowledgement per frame sent)."""

_STANDARD_MAX_ID = 0x7FF
_EXTENDED_MAX_ID = 0x1FFFFFFF
_TERMINATOR = re.compile(rb"[\r\a]")  # CR ends a frame or an answer, BEL is the error answer
# A frame: its command letter and then hex digits only (explicit classes: int(x, 16) also takes
# "0x", "_", spaces and non-ASCII digits).  Their split into id, DLC, data and timestamp depends
# on the command and the DLC: ``parse_slcan_line``.
_FRAME_LINE = re.compile(rb"([tTxrRdDbB])([0-9A-Fa-f]*)\r")
# What an adapter answers to a command: OK (CR), error (BEL), a sent frame's "z"/"Z", the version
# ("V"/"v" and four characters), the serial number ("N" and four), the status flags ("F" and two).
_ANSWER_LINE = re.compile(rb"(?:[zZ]|[VvN][0-9A-Za-z]{4}|F[0-9A-Fa-f]{2})?\r|\a")


class SlcanLineError(ValueError):
    """A line from the adapter that is neither a frame nor an answer; the message says what is wrong."""


@dataclass(frozen=True)
class _FrameKind:
    extended: bool
    remote: bool = False
    fd: bool = False
    bitrate_switch: bool = False


_FRAME_KINDS = {
    ord("t"): _FrameKind(extended=False),
    ord("T"): _FrameKind(extended=True),
    ord("x"): _FrameKind(extended=True),  # CANdapter's letter for an extended data frame
    ord("r"): _FrameKind(extended=False, remote=True),
    ord("R"): _FrameKind(extended=True, remote=True),
    ord("d"): _FrameKind(extended=False, fd=True),
    ord("D"): _FrameKind(extended=True, fd=True),
    ord("b"): _FrameKind(extended=False, fd=True, bitrate_switch=True),
    ord("B"): _FrameKind(extended=True, fd=True, bitrate_switch=True),
}


def parse_slcan_line(line: bytes, timestamp: float = 0.0) -> can.Message | None:
    """The frame one slcan line carries, ``None`` for an adapter's answer, or ``SlcanLineError``.

    ``line`` is one line as the adapter sent it, its terminator included: CR, or BEL alone (the
    error answer).  A frame (``t``/``T``/``x``/``r``/``R``, CAN FD ``d``/``D``/``b``/``B``) has
    exactly its id digits (3, or 8 for an extended id, within 11 or 29 bits), one DLC digit (0-8,
    0-F for CAN FD), two hex digits per data byte (none for a remote frame), and optionally a
    4-digit timestamp, which is ignored: the message gets ``timestamp``.  An answer is CR alone,
    BEL alone, ``z``/``Z``, ``V``/``v``/``N`` and four letters or digits, or ``F`` and two hex
    digits, each but BEL ended by CR.  Anything else raises ``SlcanLineError`` and nothing else:
    a line longer than ``MAX_LINE_BYTES``, without a terminator or with one inside, non-ASCII,
    an unknown command, a bad digit, a DLC out of range, a data length the DLC does not give.
    """
    if len(line) > MAX_LINE_BYTES:
        raise SlcanLineError(f"{len(line)} bytes, longer than any slcan line: {line[:24]!r}...")
    match = _FRAME_LINE.fullmatch(line)
    if match is None:
        if _ANSWER_LINE.fullmatch(line):
            return None
        raise SlcanLineError(f"neither a frame nor an answer: {line!r}")
    kind = _FRAME_KINDS[line[0]]
    digits = match[2]
    id_end = 8 if kind.extended else 3
    if len(digits) <= id_end:
        raise SlcanLineError(f"cut off before the DLC: {line!r}")
    ident = int(digits[:id_end], 16)
    if ident > (_EXTENDED_MAX_ID if kind.extended else _STANDARD_MAX_ID):
        raise SlcanLineError(f"id 0x{ident:X} out of range: {line!r}")
    dlc = int(digits[id_end : id_end + 1], 16)
    if not kind.fd and dlc > 8:
        raise SlcanLineError(f"DLC {dlc} on classic CAN: {line!r}")
    length = CAN_FD_DLC[dlc] if kind.fd else dlc
    data_end = id_end + 1 + (0 if kind.remote else 2 * length)
    if len(digits) - data_end not in (0, 4):  # nothing or a timestamp after the data
        expected = "no data" if kind.remote else f"{length} data bytes"
        raise SlcanLineError(f"DLC {dlc} says {expected}, the line has other: {line!r}")
    return can.Message(
        timestamp=timestamp,
        arbitration_id=ident,
        is_extended_id=kind.extended,
        is_remote_frame=kind.remote,
        is_fd=kind.fd,
        bitrate_switch=kind.bitrate_switch,
        dlc=length,
        data=None if kind.remote else binascii.unhexlify(digits[id_end + 1 : data_end]),
    )


def format_slcan_frame(msg: can.Message) -> bytes:
    """The slcan command that sends ``msg``, CR included (what python-can's ``slcanBus.send`` writes)."""
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_remote_frame:
        line = f"{'R' if msg.is_extended_id else 'r'}{ident}{msg.dlc:d}"
    elif msg.is_fd:
        letter = "b" if msg.bitrate_switch else "d"
        letter = letter.upper() if msg.is_extended_id else letter
        line = f"{letter}{ident}{len2dlc(msg.dlc):X}{msg.data.hex().upper()}"
    else:
        line = f"{'T' if msg.is_extended_id else 't'}{ident}{msg.dlc:d}{msg.data.hex().upper()}"
    return line.encode("ascii") + b"\r"


class _LineReader:
    """Cuts the bytes of a serial port into slcan lines, reading every waiting byte at once."""

    def __init__(self, port: serial.SerialBase) -> None:
        self._port = port
        self._buffer = bytearray()
        self._discarding = False  # inside a run of bytes longer than any line, until its terminator

    def next_line(self, deadline: serial.Timeout) -> bytes | None:
        """The next line, terminator included, or ``None`` once ``deadline`` is over with none whole.

        A run of ``MAX_LINE_BYTES`` bytes without a terminator comes out as one line (too long for
        ``parse_slcan_line``), the rest of it up to its terminator dropped.  Raises what the port
        raises (``serial.SerialException``, ``OSError``).
        """
        while True:
            line = self._take()
            if line is not None:
                return line
            waiting = self._port.in_waiting
            if not waiting and deadline.expired():
                return None  # recv(0): nothing waiting, and no waiting for it
            # every waiting byte at once; with none waiting, read(1) waits up to the port's timeout
            chunk = self._port.read(max(1, waiting))
            if chunk:
                self._buffer += chunk
            elif deadline.expired():
                return None

    def clear(self) -> None:
        self._buffer.clear()
        self._discarding = False

    def _take(self) -> bytes | None:
        buffer = self._buffer
        while True:
            end = _TERMINATOR.search(buffer)
            if end is None:
                if len(buffer) <= MAX_LINE_BYTES:
                    return None
                overlong = None if self._discarding else bytes(buffer[: MAX_LINE_BYTES + 1])
                buffer.clear()
                self._discarding = True
                return overlong
            line = bytes(buffer[: end.end()])
            del buffer[: end.end()]
            if not self._discarding:
                return line
            self._discarding = False  # that was the end of an overlong line, already counted


class BufferedSlcanBus(slcanBus):
    """python-can's ``slcanBus``, receiving and sending as the module docstring says.

    ``malformed_lines`` counts the lines dropped as neither frame nor answer, ``last_malformed``
    says what was wrong with the latest ("" before the first).  Construction raises what
    python-can's does, and ``BackendUnavailableError`` if this python-can's ``slcanBus`` has no
    pyserial port ``serialPortOrig``.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        port = getattr(self, "serialPortOrig", None)
        if not isinstance(port, serial.SerialBase):
            can.BusABC.shutdown(self)  # slcanBus.shutdown would need the port
            raise BackendUnavailableError(
                f"python-can {can.__version__}: its slcanBus has no pyserial port 'serialPortOrig';"
                f" gazeloop's slcan bus needs python-can {SUPPORTED_PYTHON_CAN}"
            )
        self._port = port
        self._lines = _LineReader(port)
        self.malformed_lines = 0
        self.last_malformed = ""

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = serial.Timeout(timeout)
        skipped_late = 0
        try:
            while skipped_late < MAX_SKIPS_PAST_DEADLINE:
                line = self._lines.next_line(deadline)
                if line is None:
                    break
                msg = self._decode(line)
                if msg is not None:
                    return msg, False
                if deadline.expired():
                    skipped_late += 1
        except (serial.SerialException, OSError) as err:
            raise can.CanOperationError(f"Could not read from serial device: {err}") from err
        return None, False

    def _decode(self, line: bytes) -> can.Message | None:
        """``parse_slcan_line`` at the time of arrival; a malformed line is counted, and None."""
        try:
            return parse_slcan_line(line, time.time())
        except SlcanLineError as err:
            self.malformed_lines += 1
            self.last_malformed = str(err)
            log.debug("%s: dropped: %s", self._port.port, err)
            return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Write ``msg``'s command; ``timeout`` is the write timeout, as python-can's (None: blocking)."""
        port = self._port
        try:
            if timeout != port.write_timeout:
                port.write_timeout = timeout
            port.write(format_slcan_frame(msg))
        except (serial.SerialException, OSError) as err:
            raise can.CanOperationError(f"Could not write to serial device: {err}") from err

    def flush(self) -> None:
        """Drop what the adapter sent and nobody has read yet (python-can's ``flush``, and the lines
        this bus holds)."""
        super().flush()
        self._lines.clear()
