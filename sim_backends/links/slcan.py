"""A simulated USB-CAN adapter speaking the Lawicel/SLCAN ASCII protocol on a pseudo-terminal.

The host opens it exactly as a CANable or USBtin: ``can.Bus(interface=
"slcan", channel="/dev/pts/N", bitrate=1000000, sleep_after_open=0)``
(python-can's slcan driver over pyserial).  The adapter's CAN side is any
python-can bus; ``virtual_can`` makes one, a ``virtual`` channel in this
process, on which simulated nodes live (the ``on_bus`` parameter).

The pieces, each with one job:

* ``SlcanAdapter``: the adapter firmware as a ``ByteDevice``: parses the
  host's commands, answers them, turns bus frames into slcan lines;
* ``SlcanPtyServer``: a ``PtyServer`` that serves one ``SlcanAdapter`` per
  host session and bridges it to a python-can bus;
* ``virtual_can``: the internal bus and the nodes on it;
* ``EchoNode``: a node answering every frame at id + 1 (link tests, latency).

The protocol (Lawicel CAN232/CANUSB manual; every command ends with CR,
every answer is CR for OK or BEL for an error):

    Sn           bitrate code n = 0..8 (10k..1M)     CR; BEL if open or n > 8
    sXXYY        SJA1000 BTR0/BTR1 at 8 MHz          CR; BEL if open or invalid
    O, L         open the channel (L: listen-only)   CR; BEL if open or no bitrate yet
    C            close the channel                   CR; BEL if closed
    tiiildd..    standard data frame, DLC l = 0..8   z CR; BEL if closed or listen-only
    Tiiiiiiiildd..  extended data frame              Z CR; likewise
    riiil        standard remote frame               z CR; likewise
    Riiiiiiiil   extended remote frame               Z CR; likewise
    V, N         version, serial number              Vhhss CR, Naaaa CR
    F            status flags (reading clears them)  Fxx CR; BEL if closed
    Zn           timestamps off (0) / on (1)         CR; BEL if open
    (empty)      nothing (hosts send CRs to resync)  CR

Anything else (an unknown or unsupported command: acceptance filters
``M``/``m``, polling ``P``/``A``/``X``, CAN FD ``d``/``D``/``b``/``B``/``Y``,
a bad hex digit, a wrong data length, an id out of range, non-ASCII bytes,
a line longer than any valid command) is answered BEL and changes nothing.
A frame command is answered (``z``/``Z``, transmit request taken) before the
frame goes onto the bus, as on an adapter; a send the bus then refuses sets
the bus error flag (bit 7) and counts in ``SlcanCounters.not_sent``.
Frames received from the bus while the channel is open are sent to the host
as ``t``/``T``/``r``/``R`` lines in bus order, with a 4-hex-digit millisecond
timestamp (0..59999, wrapping) after the data when ``Z1`` is on.

python-can's driver ignores every answer (it never reads one except for
``V`` and ``N``).  Its open sequence is ``C``, ``S8``, an empty line, ``O``,
``O``: the first ``C`` (channel already closed) and the second ``O``
(already open) are answered BEL, as a Lawicel adapter does, and counted in
``SlcanCounters.bels``; nothing else of a normal session draws a BEL.

A faulty adapter (or a noisy USB link) is one option away: with ``malformed_every=N`` every N-th
frame queued for the host is followed by one line that is no slcan frame or answer, the next of
``MALFORMED_LINES`` in turn (counted in ``SlcanCounters.malformed_to_host``), for testing that a
host drops such lines and reads on.

The link to the host is modelled, not the CAN wire: frames for the host wait
in a bounded queue (``tx_queue_frames`` entries, answers included) while the
host does not read; what finds it full is lost and counted as an overrun
(status flags bits 0 and 3), never buffered without bound.  There is no bus
bitrate, arbitration or acknowledgement: a frame the host sends reaches the
other nodes at once, whatever bitrate the host chose.
"""

from __future__ import annotations

import contextlib
import os
import re
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass

import can

from drivers.errors import ConfigurationError
from sim_backends.links.faults import LinkSchedule
from sim_backends.links.pty_server import PtyServer

OnBus = Callable[[can.BusABC], AbstractContextManager[object]]
"""What lives on the adapter's internal bus: given a bus, a context manager that hosts nodes on it."""

BITRATES = {
    0: 10_000,
    1: 20_000,
    2: 50_000,
    3: 100_000,
    4: 125_000,
    5: 250_000,
    6: 500_000,
    7: 750_000,
    8: 1_000_000,
}
"""Bitrate of each ``Sn`` code (the Lawicel set; python-can's ``S9`` = 83.3k is not one: BEL)."""

SJA1000_CLOCK_HZ = 8_000_000
"""The controller clock ``sXXYY`` register values refer to (what python-can's driver assumes too)."""

DEFAULT_TX_QUEUE_FRAMES = 1024
"""Lines (frames and answers) that may wait for a host that does not read, about 27 kB."""

# Status flag bits of the ``F`` answer (Lawicel CAN232 manual).
FLAG_RX_QUEUE_FULL = 0x01
FLAG_DATA_OVERRUN = 0x08
FLAG_BUS_ERROR = 0x80

_OK = b"\r"
_BEL = b"\a"
# The longest classic command is "T" + 8 id digits + DLC + 16 data digits; a
# longer line is garbage, and keeping only this much bounds the memory it takes.
_MAX_LINE = 1 + 8 + 1 + 16
_STANDARD_MAX_ID = 0x7FF
_EXTENDED_MAX_ID = 0x1FFFFFFF
# One regex per frame command: id digits, DLC, data bytes as digit pairs (none for remote
# frames).  Explicit hex classes, because int(x, 16) also takes "0x", "_" and spaces.
_FRAME_COMMANDS = {
    "t": (re.compile(r"([0-9A-Fa-f]{3})([0-8])((?:[0-9A-Fa-f]{2})*)"), False, False),
    "T": (re.compile(r"([0-9A-Fa-f]{8})([0-8])((?:[0-9A-Fa-f]{2})*)"), True, False),
    "r": (re.compile(r"([0-9A-Fa-f]{3})([0-8])()"), False, True),
    "R": (re.compile(r"([0-9A-Fa-f]{8})([0-8])()"), True, True),
}
MALFORMED_LINES: tuple[bytes, ...] = (
    b"t12Z1AA\r",  # a letter among the id digits
    b"t1238AA\r",  # truncated: DLC 8, one data byte
    b"t1239" + b"00" * 9 + b"\r",  # DLC 9 on classic CAN
    b"T" + b"F" * 300 + b"\r",  # longer than any slcan line
    b"\xfe\xed\x80\xff\r",  # not ASCII
    b"\x00\x17q#\x7f\r",  # control bytes
    b"t12\r",  # cut off before the DLC
)
"""What ``malformed_every`` injects, in this order, round and round; none contains a CR or BEL
before its end, so each is exactly one line for the host."""
_VERSION = re.compile(r"[0-9]{4}")
_SERIAL = re.compile(r"[0-9A-Za-z]{4}")
# How often the bridge's and the echo node's reader threads look for a stop
# request while the bus is idle: python-can's recv has no other way to be woken.
_BUS_POLL_S = 0.05


@dataclass
class SlcanCounters:
    """What an adapter did, summed over its host sessions (written under the adapter's lock)."""

    frames_from_host: int = 0
    """Frames the host sent that went onto the bus."""
    frames_to_host: int = 0
    """Bus frames queued for the host."""
    overruns: int = 0
    """Lines (bus frames or answers) lost because the TX queue was full."""
    bels: int = 0
    """Commands answered with BEL."""
    not_forwarded: int = 0
    """Bus frames the host did not get: channel closed, or slcan cannot carry them (CAN FD, error frames)."""
    not_sent: int = 0
    """Frames the host sent (and had answered) that the bus refused."""
    malformed_to_host: int = 0
    """Malformed lines injected (``malformed_every``) and queued for the host."""


class SlcanAdapter:
    """The adapter's firmware for one host session: a ``ByteDevice`` plus ``deliver`` for the bus side.

    ``send`` puts a frame the host sent onto the CAN bus (``can.BusABC.send``
    of the adapter's bus); if it raises ``can.CanError`` the command gets
    BEL.  ``deliver`` is called from the bus's reader thread, the
    ``ByteDevice`` methods from the transport's; a lock orders them, and it is
    held across ``send`` so a frame's ``z`` answer precedes any frame that a
    node sends in reply to it, as on a real adapter.  ``version`` is four
    digits (hardware, software: python-can reads them as two decimal
    numbers), ``serial_number`` four letters or digits.  ``counters`` may be
    shared with other sessions' adapters.  ``malformed_every``: see the module docstring (0: never).
    """

    def __init__(
        self,
        send: Callable[[can.Message], None],
        *,
        tx_queue_frames: int = DEFAULT_TX_QUEUE_FRAMES,
        version: str = "1013",
        serial_number: str = "GZL0",
        counters: SlcanCounters | None = None,
        malformed_every: int = 0,
    ) -> None:
        if malformed_every < 0:
            raise ConfigurationError(f"malformed_every must be >= 0 (0: never), got {malformed_every}")
        if tx_queue_frames < 1:
            raise ConfigurationError(f"tx_queue_frames must be >= 1, got {tx_queue_frames}")
        if not _VERSION.fullmatch(version):
            raise ConfigurationError(f"version must be 4 decimal digits, got {version!r}")
        if not _SERIAL.fullmatch(serial_number):
            raise ConfigurationError(f"serial_number must be 4 letters or digits, got {serial_number!r}")
        self._send = send
        self._queue_limit = tx_queue_frames
        self._version = version
        self._serial = serial_number
        self.counters = counters if counters is not None else SlcanCounters()
        self._malformed_every = malformed_every
        self._frames_queued = 0  # this session's, for malformed_every
        self._lock = threading.Lock()
        self._out: deque[bytes] = deque()
        self._line = bytearray()
        self._overlong = False
        self._flags = 0
        self.bitrate: int | None = None
        """The bitrate the host set (``S``/``s``), ``None`` until it sets one."""
        self.is_open = False
        """True while the CAN channel is open (``O`` or ``L``)."""
        self.listen_only = False
        """True if the channel was opened with ``L``: frames from the host are refused."""
        self.timestamps = False
        """True after ``Z1``: frames to the host carry a millisecond timestamp."""

    # -- ByteDevice -------------------------------------------------------------

    def receive(self, data: bytes, now: float) -> None:
        """Take host bytes; every CR-terminated command is executed and answered at once.

        The frames among them go onto the bus after that, in order and outside the lock: a node
        may answer inside ``send`` (a ``DirectLink``'s drives), through ``deliver``."""
        *lines, rest = data.split(b"\r")
        frames: list[can.Message] = []
        with self._lock:
            for part in lines:
                self._append(part)
                line, overlong = bytes(self._line), self._overlong
                self._line.clear()
                self._overlong = False
                self._reply(_BEL if overlong else self._execute(line, frames))
            self._append(rest)
        for msg in frames:
            try:
                self._send(msg)
            except can.CanError:
                with self._lock:
                    self._flags |= FLAG_BUS_ERROR
                    self.counters.not_sent += 1
            else:
                with self._lock:
                    self.counters.frames_from_host += 1

    def transmit(self, now: float, budget: int) -> bytes:
        """Up to ``budget`` bytes of queued answers and frames, in the order they were queued."""
        out = bytearray()
        with self._lock:
            while self._out and len(out) < budget:
                chunk = self._out[0]
                take = budget - len(out)
                out += chunk[:take]
                if take >= len(chunk):
                    self._out.popleft()
                else:
                    self._out[0] = chunk[take:]
        return bytes(out)

    def next_event(self, now: float) -> float | None:
        """``now`` while anything is queued, else ``None`` (bus frames arrive through ``deliver``)."""
        with self._lock:
            return now if self._out else None

    # -- the CAN side -------------------------------------------------------------

    def deliver(self, msg: can.Message, now: float) -> bool:
        """A frame seen on the bus at ``now``: queue it for the host; True if it was queued.

        Not queued (and counted): the channel is closed, the frame is one slcan
        cannot carry (an error frame sets the bus error flag), or the queue is
        full (an overrun).  Safe from any thread; never raises.
        """
        with self._lock:
            if msg.is_error_frame:
                self._flags |= FLAG_BUS_ERROR
                self.counters.not_forwarded += 1
                return False
            if not self.is_open or msg.is_fd or msg.dlc > 8 or len(msg.data) > 8:
                self.counters.not_forwarded += 1
                return False
            if len(self._out) >= self._queue_limit:
                self._flags |= FLAG_RX_QUEUE_FULL | FLAG_DATA_OVERRUN
                self.counters.overruns += 1
                return False
            self._out.append(self._encode(msg, now))
            self.counters.frames_to_host += 1
            self._frames_queued += 1
            if self._malformed_every and self._frames_queued % self._malformed_every == 0:
                self._inject_malformed()
            return True

    # -- inside the lock ----------------------------------------------------------

    def _append(self, part: bytes) -> None:
        room = _MAX_LINE - len(self._line)
        if len(part) > room:
            self._overlong = True
            part = part[: max(0, room)]
        self._line += part

    def _inject_malformed(self) -> None:
        """Queue the next of ``MALFORMED_LINES`` (if there is room: else it is simply not sent)."""
        if len(self._out) < self._queue_limit:
            line = MALFORMED_LINES[self.counters.malformed_to_host % len(MALFORMED_LINES)]
            self._out.append(line)
            self.counters.malformed_to_host += 1

    def _reply(self, answer: bytes) -> None:
        if answer == _BEL:
            self.counters.bels += 1
        if len(self._out) >= self._queue_limit:
            self.counters.overruns += 1
            return
        self._out.append(answer)

    def _encode(self, msg: can.Message, now: float) -> bytes:
        if msg.is_extended_id:
            line = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}"
        else:
            line = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}"
        if msg.is_remote_frame:
            line += str(msg.dlc)
        else:
            line += f"{len(msg.data)}{bytes(msg.data).hex().upper()}"
        if self.timestamps:
            line += f"{int(now * 1000) % 60000:04X}"
        return line.encode("ascii") + _OK

    def _execute(self, line: bytes, frames: list[can.Message]) -> bytes:
        """Run one command (without its CR); the answer (``_BEL`` for any error).  A frame to send
        is appended to ``frames``."""
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            return _BEL
        if not text:
            return _OK
        command, arg = text[0], text[1:]
        if command in _FRAME_COMMANDS:
            return self._frame(command, arg, frames)
        if command == "V" and not arg:
            return f"V{self._version}\r".encode()
        if command == "N" and not arg:
            return f"N{self._serial}\r".encode()
        if command == "F" and not arg and self.is_open:
            flags, self._flags = self._flags, 0
            return f"F{flags:02X}\r".encode()
        if command in "OL" and not arg and not self.is_open and self.bitrate is not None:
            self.is_open, self.listen_only = True, command == "L"
            return _OK
        if command == "C" and not arg and self.is_open:
            self.is_open = self.listen_only = False
            return _OK
        if self.is_open:
            return _BEL  # every other command configures a closed channel
        if command == "S" and len(arg) == 1 and arg.isdigit() and int(arg) in BITRATES:
            self.bitrate = BITRATES[int(arg)]
            return _OK
        if command == "s" and re.fullmatch(r"[0-9A-Fa-f]{4}", arg):
            try:
                timing = can.BitTiming.from_registers(SJA1000_CLOCK_HZ, int(arg[:2], 16), int(arg[2:], 16))
            except ValueError:
                return _BEL
            self.bitrate = timing.bitrate
            return _OK
        if command == "Z" and arg in ("0", "1"):
            self.timestamps = arg == "1"
            return _OK
        return _BEL

    def _frame(self, command: str, arg: str, frames: list[can.Message]) -> bytes:
        pattern, extended, remote = _FRAME_COMMANDS[command]
        match = pattern.fullmatch(arg)
        if match is None or not self.is_open or self.listen_only:
            return _BEL
        ident, dlc, data = int(match[1], 16), int(match[2]), bytes.fromhex(match[3])
        max_id = _EXTENDED_MAX_ID if extended else _STANDARD_MAX_ID
        if ident > max_id or len(data) != (0 if remote else dlc):
            return _BEL
        frames.append(
            can.Message(
                arbitration_id=ident, is_extended_id=extended, is_remote_frame=remote, dlc=dlc, data=data
            )
        )
        return b"Z\r" if extended else b"z\r"


class SlcanPtyServer(PtyServer):
    """An slcan adapter on a pty whose CAN side is ``bus``; sessions and unplug as ``PtyServer``.

    Each host session (an open of the pty) gets a fresh ``SlcanAdapter``
    (channel closed, no bitrate), as after plugging a USB adapter in; what
    it counts adds up in ``counters``.  Frames on ``bus`` go to the current
    session's adapter; with no host session they are lost, as on a real bus.
    ``bus`` is read by a ``can.Notifier`` thread from construction until
    ``close`` (so always close the server; it does not shut ``bus`` down).
    Nothing else may read ``bus``; send on it from other bus instances.
    With ``pushed``, nothing reads ``bus``: its owner hands each frame on it
    to ``from_bus`` (from any thread), e.g. a ``DirectLink``'s ``push_to``.
    ``malformed_every``: every session's adapter injects malformed lines (``SlcanAdapter``).
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        tx_queue_frames: int = DEFAULT_TX_QUEUE_FRAMES,
        version: str = "1013",
        serial_number: str = "GZL0",
        link: LinkSchedule | None = None,
        symlink: str | os.PathLike[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        pushed: bool = False,
        malformed_every: int = 0,
    ) -> None:
        self.counters = SlcanCounters()
        """Totals over all sessions."""

        def new_adapter() -> SlcanAdapter:
            return SlcanAdapter(
                bus.send,
                tx_queue_frames=tx_queue_frames,
                version=version,
                serial_number=serial_number,
                counters=self.counters,
                malformed_every=malformed_every,
            )

        new_adapter()  # check the settings now, not at the first host open
        super().__init__(new_adapter, link=link, symlink=symlink, clock=clock)
        self._notifier: can.Notifier | None = None
        if not pushed:
            try:
                self._notifier = can.Notifier(bus, [self.from_bus], timeout=_BUS_POLL_S)
            except BaseException:
                super().close()  # the wake pipe (ValueError: another notifier already reads ``bus``)
                raise

    @property
    def adapter(self) -> SlcanAdapter | None:
        """The current session's adapter (``None`` between sessions)."""
        device = self.device
        return device if isinstance(device, SlcanAdapter) else None

    def from_bus(self, msg: can.Message) -> None:
        """A frame on the bus, for the host: the reader thread's callback, or the bus owner's
        (``pushed``).  Any thread; the serving thread sleeps in select until woken."""
        adapter = self.adapter
        if adapter is not None and adapter.deliver(msg, self._clock()):
            self._waker.wake()

    def close(self) -> None:
        """Stop the bus reader, then stop serving and release the pty (idempotent)."""
        # The reader first: it wakes the serving thread through a pipe that
        # LinkServer.close closes.
        if self._notifier is not None:
            self._notifier.stop()
        super().close()


@contextlib.contextmanager
def virtual_can(on_bus: OnBus | None = None, *, channel: str | None = None) -> Iterator[can.BusABC]:
    """An internal CAN bus with ``on_bus``'s nodes on it; yields the bus the adapter is to use.

    The bus is a python-can ``virtual`` channel of this process (``channel``,
    default a fresh unique name, so adapters never share one by accident).
    ``on_bus`` gets a second instance on the same channel (an instance does
    not receive its own frames, so the nodes need one apart from the
    adapter's); its context is entered before this yields and exited before the buses shut
    down.  More nodes can open more instances: ``can.Bus(interface="virtual",
    channel=bus.channel_id)``.
    """
    name = channel if channel is not None else f"gazeloop-slcan-{uuid.uuid4().hex}"
    with contextlib.ExitStack() as stack:
        port = can.Bus(interface="virtual", channel=name)
        stack.callback(port.shutdown)
        if on_bus is not None:
            nodes = can.Bus(interface="virtual", channel=name)
            stack.callback(nodes.shutdown)
            stack.enter_context(on_bus(nodes))
        yield port


class EchoNode:
    """A CAN node that answers every frame with a copy at id + ``offset`` (wrapping in the id space).

    Data, DLC, remote and extended flags are kept; error frames get no
    answer.  A context manager: a ``can.Notifier`` thread reads ``bus`` while
    inside.  ``offset`` may be a decimal string (from a command line).
    ``answered`` counts the answers sent.
    """

    def __init__(self, bus: can.BusABC, offset: int | str = 1) -> None:
        self._bus = bus
        self._offset = int(offset)
        self._notifier: can.Notifier | None = None
        self.answered = 0

    def _answer(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            return
        mask = _EXTENDED_MAX_ID if msg.is_extended_id else _STANDARD_MAX_ID
        self._bus.send(
            can.Message(
                arbitration_id=(msg.arbitration_id + self._offset) & mask,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                dlc=msg.dlc,
                data=msg.data,
            )
        )
        self.answered += 1

    def __enter__(self) -> EchoNode:
        self._notifier = can.Notifier(self._bus, [self._answer], timeout=_BUS_POLL_S)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
