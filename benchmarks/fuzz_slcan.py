"""Fuzz target ``slcan``: malformed slcan lines through ``drivers.cia402.slcan``.

The lines an adapter could send a host, damaged every way a serial line or a firmware can damage
them: non-hex ids and data, truncated lines, wrong or non-digit DLCs, huge DLCs, data longer or
shorter than the DLC, odd hex counts, non-ASCII bytes, control characters, random bytes, endless
lines, CAN FD letters, answers (``z``, ``V1013``...), and valid frames with one byte changed.
Each garbage line ends with CR or BEL, so the next line starts clean, and every few lines a
*marker* (a valid frame carrying a counter, standard or extended) follows: every marker must come
out, in order.

Two modes, each with lines of its own from the same generator (``--slcan-lines`` each):

* ``pty``: ``BufferedSlcanBus`` as a host runs it: a pty pair made here (``os.openpty``), the bus
  opened on the slave path with ``drivers.cia402.address.open_bus``
  (``can://slcan/PATH?sleep_after_open=0``), each group of lines written to the master in one to
  three writes, then received the way the CiA 402 bus's reader does (``recv`` with a timeout
  until the marker came or 5 s passed).  The contract: ``recv`` never raises on what the adapter
  sends (a malformed line is dropped and counted), every marker arrives.  An exception is an
  escape; when the same one repeats on every later ``recv`` the bus is *wedged* (a line it can
  neither parse nor drop): that is counted on the escape, and the harness opens a new bus to go
  on.  Garbage that the bus takes as a frame is counted (``junk_frames``), with the frames no CAN
  bus carries among them (``impossible_frames``: an id past 11/29 bits or negative, data longer
  than 8 bytes for a classic frame, a DLC that is not the data's length).
* ``parse``: each line through the bus's parsing entry point, ``parse_slcan_line``, so an escape
  is pinned on one line.  Its contract: a frame, ``None`` for an adapter's answer, or
  ``SlcanLineError``; a frame it returns is one a CAN bus carries, a marker the very frame sent.

The parse mode is exactly reproducible from the seed; the pty mode's bytes are too, but how
many lines a wedged bus had read before it was replaced depends on timing.
"""

from __future__ import annotations

import os
import random
import termios
import time
import tty
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path
from typing import Any

import can

from benchmarks.fuzz_common import (
    ContractViolation,
    Deadline,
    Findings,
    InputTimeout,
    exception_chain,
    input_rng,
)
from drivers.cia402.address import open_bus, parse_can_address
from drivers.cia402.slcan import SlcanLineError, parse_slcan_line
from drivers.registry import parse_address

TARGET = "slcan"
MARKER_STD = 0x5A5
MARKER_EXT = 0x15A5A5A5
GROUP_DEADLINE_S = 5.0
"""How long the pty mode waits for a group's marker (milliseconds, normally)."""
WEDGE_REPEATS = 5
"""The same escape on this many ``recv`` calls in a row, with no frame between: the bus is wedged."""

_HEX = "0123456789ABCDEF"
_NOT_HEX = "GZgz -+_.xX\t~!/:;"
_ODD = ("\u00e9", "\u0661", "\u00b2", "\uff11", "\u202e", "\ufeff")  # e acute, Arabic 1, superscript 2...
_ANSWERS = ("", "z", "Z", "V1013", "N1234", "F00", "F", "\x07", "t", "T", "r", "R")


def _hex(rng: random.Random, n: int) -> str:
    return rng.randbytes((n + 1) // 2).hex().upper()[:n]


def valid_line(rng: random.Random) -> str:
    """A well-formed frame line an adapter sends (``t``/``T``/``r``/``R``, maybe timestamped), no CR."""
    kind = rng.choice("tTrR")
    id_digits = 3 if kind in "tr" else 8
    top = 0x7FF if kind in "tr" else 0x1FFFFFFF
    dlc = rng.randrange(9)
    line = f"{kind}{rng.randrange(top + 1):0{id_digits}X}{dlc}"
    if kind in "tT":
        line += _hex(rng, 2 * dlc)
    if rng.random() < 0.3:  # the adapter's millisecond timestamp (Z1)
        line += f"{rng.randrange(60000):04X}"
    return line


def _replace(rng: random.Random, line: str, lo: int, hi: int, pool: str) -> str:
    if hi <= lo:
        return line + rng.choice(pool)
    at = rng.randrange(lo, hi)
    return line[:at] + rng.choice(pool) + line[at + 1 :]


def malformed_line(rng: random.Random) -> bytes:
    """One damaged line, ended by CR (or BEL) so the line after it starts clean."""
    base = valid_line(rng)
    id_end = 4 if base[0] in "tr" else 9
    op = rng.randrange(16)
    if op == 0:  # a non-hex id digit ("t12Z1AA")
        text = _replace(rng, base, 1, id_end, _NOT_HEX)
    elif op == 1:  # a non-hex data digit
        text = _replace(rng, base, id_end + 1, len(base), _NOT_HEX)
    elif op == 2:  # truncated anywhere, down to the bare letter
        text = base[: rng.randrange(1, len(base))]
    elif op == 3:  # a DLC that is not a digit, or 9 (a CAN FD length code in a classic frame)
        text = base[:id_end] + rng.choice("9ABCFZ -") + base[id_end + 1 :]
    elif op == 4:  # data longer or shorter than the DLC, odd hex counts included
        text = base[: id_end + 1] + _hex(rng, rng.randrange(0, 40))
    elif op == 5:  # non-ASCII bytes: not UTF-8 at all
        at = rng.randrange(len(base) + 1)
        raw = base.encode()
        return (
            raw[:at]
            + bytes(rng.randrange(0x80, 0x100) for _ in range(rng.randrange(1, 4)))
            + raw[at:]
            + b"\r"
        )
    elif op == 6:  # UTF-8, not ASCII: digits int() accepts, marks it does not
        text = _replace(rng, base, 1, len(base), "".join(_ODD))
    elif op == 7:  # random bytes
        return rng.randbytes(rng.randrange(1, 64)) + b"\r"
    elif op == 8:  # control characters
        text = _replace(rng, base, 0, len(base), "\x00\n\t\x1b\x7f\x08")
    elif op == 9:  # a valid frame with junk after it
        text = base + rng.choice(("\x00", " ", "zz", _hex(rng, 7), "\x07"))
    elif op == 10:  # an endless line
        text = rng.choice("tTrRdDx?") + _hex(rng, rng.randrange(100, 10_000))
    elif op == 11:  # a byte changed, inserted or deleted
        at = rng.randrange(len(base))
        c = chr(rng.randrange(0x20, 0x7F))
        text = rng.choice(
            (base[:at] + c + base[at + 1 :], base[:at] + c + base[at:], base[:at] + base[at + 1 :])
        )
    elif op == 12:  # an adapter's answer, or half a frame letter
        text = rng.choice(_ANSWERS)
    elif op == 13:  # CAN FD frames (d D b B), whatever their length code says
        letter = rng.choice("dDbB")
        digits = 3 if letter in "db" else 8
        text = f"{letter}{_hex(rng, digits)}{rng.choice(_HEX + 'Z')}{_hex(rng, rng.randrange(0, 140))}"
    elif op == 14:  # a sign or a 0x prefix in the id ("t-1F", "t0x1"): int() takes some of them
        text = base[0] + rng.choice(("-", "+", "0x", " ", "_")) + base[1 + rng.randrange(2) :]
    else:  # an id past its width, or past 29 bits
        text = (
            base[0] + ("F" * (id_end - 1)) + base[id_end:]
            if rng.random() < 0.5
            else "T" + "FFFFFFFF" + base[9:]
        )
    raw = text.encode("utf-8")
    return raw + (b"\x07" if rng.random() < 0.1 else b"\r")


def marker(counter: int) -> tuple[bytes, tuple[int, bool, bytes]]:
    """The ``counter``-th marker line and the frame it must arrive as: (id, extended, data)."""
    data = counter.to_bytes(8, "little")
    if counter % 2:
        return f"T{MARKER_EXT:08X}8{data.hex().upper()}\r".encode(), (MARKER_EXT, True, data)
    return f"t{MARKER_STD:03X}8{data.hex().upper()}\r".encode(), (MARKER_STD, False, data)


def _frame_key(msg: can.Message) -> tuple[int, bool, bytes]:
    return (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))


def impossible(msg: can.Message) -> bool:
    """Whether a received frame is one no CAN bus carries (see the module docstring)."""
    top = 0x1FFFFFFF if msg.is_extended_id else 0x7FF
    if not 0 <= msg.arbitration_id <= top:
        return True
    if msg.is_remote_frame:
        return False
    return (not msg.is_fd and len(msg.data) > 8) or (not msg.is_fd and msg.dlc != len(msg.data))


def build_group(rng: random.Random, count: int) -> list[bytes]:
    """``count`` malformed lines, a few valid frames among them (the caller adds the marker)."""
    return [
        valid_line(rng).encode() + b"\r" if rng.random() < 0.05 else malformed_line(rng) for _ in range(count)
    ]


class _Stats:
    """What one mode counted; ``judge`` sorts each frame received."""

    def __init__(self, findings: Findings) -> None:
        self.findings = findings
        self.lines = self.sent = self.recovered = self.junk = self.impossible = self.wedges = 0

    def judge(self, msg: can.Message, expected: tuple[int, bool, bytes] | None) -> bool:
        """Whether ``msg`` is the marker awaited (None: none is); anything else is junk taken as a frame."""
        if expected is not None and _frame_key(msg) == expected:
            self.recovered += 1
            return True
        self.junk += 1
        self.impossible += impossible(msg)
        return False


class _Receiver:
    """Receives from a bus (``opener`` opens it, and a new one after a wedge): escapes, wedges."""

    def __init__(self, stats: _Stats, opener: Callable[[], can.BusABC]) -> None:
        self.stats = stats
        self.opener = opener
        self.bus = opener()

    def receive(self, timeout: float, data: bytes, meta: dict[str, Any]) -> tuple[can.Message | None, bool]:
        """One ``recv``, retried while it raises; (frame or None, whether the bus was wedged and reopened).

        An exception repeated ``WEDGE_REPEATS`` times in a row, message and cause alike, is one
        escape of a wedged bus; different exceptions in a row are escapes of different lines.
        """
        repeats, last = 0, None
        while True:
            try:
                return self.bus.recv(timeout), False
            except InputTimeout:
                raise
            except Exception as err:
                signature = [(type(e), str(e)) for e in exception_chain(err)]
                if signature != last:
                    kind = self.stats.findings.escape(err, data, ".bin", meta)
                    repeats, last = 0, signature
                repeats += 1
                if repeats >= WEDGE_REPEATS:
                    kind.wedged += 1
                    self.stats.wedges += 1
                    self.replace_bus()
                    return None, True

    def replace_bus(self) -> None:
        self.close()
        self.bus = self.opener()

    def close(self) -> None:
        with suppress(Exception):  # a wedged bus may fail its close command too: it is replaced anyway
            self.bus.shutdown()


class _Pty:
    """A pty pair: the adapter's end (the master, non-blocking) and the path a host opens."""

    def __init__(self) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)
        self.path = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(self.master, False)

    def open_bus(self) -> can.BusABC:
        address = parse_can_address(parse_address(f"can://slcan/{self.path}?sleep_after_open=0"))
        return open_bus(address)

    def write_some(self, data: memoryview) -> int:
        """Write what the pty takes now (a few KiB at most: the host's reads make room); bytes written."""
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0

    def drain_host_output(self) -> None:
        """Discard what the host sent (its open and close commands), so the pty never fills."""
        with suppress(BlockingIOError, OSError):
            while os.read(self.master, 4096):
                pass

    def close(self) -> None:
        os.close(self.master)


def check_line(line: bytes) -> can.Message | None:
    """``parse_slcan_line``, held to its contract: ``ContractViolation`` for a frame no CAN bus carries."""
    try:
        msg = parse_slcan_line(line)
    except SlcanLineError:
        return None
    if msg is not None and impossible(msg):
        raise ContractViolation("parse_slcan_line returned a frame no CAN bus carries")
    return msg


def _run_parse(stats: _Stats, seed: int, lines: int, deadline: Deadline) -> None:
    index = 0
    while stats.lines < lines:
        rng = input_rng(seed, "slcan-parse", index)
        group = build_group(rng, min(rng.randrange(1, 9), lines - stats.lines))
        line_bytes, expected = marker(index)
        for n, line in enumerate([*group, line_bytes]):
            meta = {"mode": "parse", "seed": seed, "group": index, "line": n}
            try:
                with deadline.bound():
                    msg = check_line(line)
            except InputTimeout:
                stats.findings.hang(line, ".bin", meta)
                continue
            except Exception as err:
                stats.findings.escape(err, line, ".bin", meta)
                continue
            if msg is not None:
                stats.judge(msg, expected if n == len(group) else None)
        stats.lines += len(group)
        stats.sent += 1
        index += 1


def _run_pty(stats: _Stats, seed: int, lines: int, deadline: Deadline) -> None:
    pty = _Pty()
    recv = _Receiver(stats, pty.open_bus)
    try:
        index = 0
        while stats.lines < lines:
            rng = input_rng(seed, "slcan-pty", index)
            group = build_group(rng, min(rng.randrange(1, 9), lines - stats.lines))
            line_bytes, expected = marker(index)
            data = b"".join([*group, line_bytes])
            meta = {"mode": "pty", "seed": seed, "group": index}
            try:
                with deadline.bound():
                    _feed_group(pty, recv, rng, data, expected, meta)
            except InputTimeout:
                stats.findings.hang(data, ".bin", meta)
                recv.replace_bus()
            pty.drain_host_output()
            stats.lines += len(group)
            stats.sent += 1
            index += 1
    finally:
        recv.close()
        pty.close()


def _feed_group(
    pty: _Pty,
    recv: _Receiver,
    rng: random.Random,
    data: bytes,
    expected: tuple[int, bool, bytes],
    meta: dict[str, Any],
) -> None:
    """Write ``data`` in one to three pieces, receiving while the pty is full, then until the marker came.

    After a wedge the marker may have gone with the replaced bus: what is already on its way is
    received, nothing is waited for.
    """
    cuts = sorted(rng.randrange(len(data) + 1) for _ in range(rng.randrange(3)))
    done = wedged = False
    prev = 0
    for cut in [*cuts, len(data)]:
        view = memoryview(data)[prev:cut]
        prev = cut
        while view:
            n = pty.write_some(view)
            view = view[n:]
            if not n:  # the pty is full: the host's read makes room
                msg, was_wedged = recv.receive(0.01, data, meta)
                wedged |= was_wedged
                done |= msg is not None and recv.stats.judge(msg, expected)
    until = time.monotonic() + GROUP_DEADLINE_S
    while not done and time.monotonic() < until:
        msg, was_wedged = recv.receive(0.05, data, meta)
        wedged |= was_wedged
        if msg is None and wedged:
            return
        done = msg is not None and recv.stats.judge(msg, expected)


def run(lines: int, seed: int, out: Path | None, deadline: Deadline) -> dict[str, Any]:
    """Fuzz ``lines`` malformed lines in each mode; the report (see ``benchmarks.fuzz``)."""
    report: dict[str, Any] = {}
    for mode, runner in (("pty", _run_pty), ("parse", _run_parse)):
        findings = Findings(f"{TARGET}-{mode}", out / f"{TARGET}-{mode}" if out else None)
        stats = _Stats(findings)
        start = time.perf_counter()
        deadline.slowest_s = 0.0
        runner(stats, seed, lines, deadline)
        seconds = time.perf_counter() - start
        report[mode] = {
            "inputs": stats.lines,
            "inputs_what": "malformed lines",
            "intact_sent": stats.sent,
            "intact_recovered": stats.recovered,
            "junk_frames": stats.junk,
            "impossible_frames": stats.impossible,
            "wedges": stats.wedges,
            "seconds": round(seconds, 2),
            "inputs_per_s": round(stats.lines / seconds) if seconds else None,
            "slowest_input_ms": round(deadline.slowest_s * 1e3, 2),
            **findings.as_dict(),
        }
    return report


def replay(data: bytes, meta: dict[str, Any]) -> str:
    """A saved line through ``parse_slcan_line``, or a saved group through a bus on a fresh pty."""
    if meta.get("mode") != "pty":
        msg = check_line(data)
        return f"no escape; {'a frame' if msg is not None else 'no frame'}"
    pty = _Pty()
    bus = pty.open_bus()
    try:
        while data:
            data = data[pty.write_some(memoryview(data)) :]
            bus.recv(0.01)
        frames = 0
        while bus.recv(0.2) is not None:
            frames += 1
        return f"no escape; {frames} frames received after the last write"
    finally:
        bus.shutdown()
        pty.close()
