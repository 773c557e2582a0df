"""A head's latest angles, shared with another process through a memory-mapped file.

The loop's process writes one record per cycle; a simulated board in another
process (the mock rig's boards behind real transports, ``sim_backends.transported``)
reads it to render through the head the loop is moving.  A sequence lock keeps
reads whole without any lock between the processes: the writer makes the
counter odd, writes, makes it even; a reader retries while the counter is odd
or changed under it.  The file lives in /dev/shm where there is one (memory,
no disk I/O).

A record is the loop time it describes, the angles and their rates then, and
when it was written on the monotonic clock both processes share.  The reader
needs that stamp to place its own exposure times on the loop's time axis: a
real-time loop runs cycle ``k`` (loop time ``t``) at ``epoch + t`` or later,
never earlier, so the smallest ``written - t`` seen is the epoch plus the
quickest publish (``drivers.run_time.RunTimeAxis``, as the board drivers
use).  A frame is then rendered at the loop time of its exposure, with the
head extrapolated from the last record: also when the loop stalled
for a few periods and its record is old (rendering the old record's instant
instead stamped stale images with a fresh exposure time, which put the two
views out of step and threw 3D estimates off by up to 0.2 m).
"""

from __future__ import annotations

import math
import mmap
import os
import struct
import tempfile
import time as _time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

from drivers.run_time import RunTimeAxis

_SEQ = struct.Struct("<Q")  # the sequence lock's counter
_FIELDS = struct.Struct("<6d")  # loop time s, pan, tilt rad, their rates rad/s, written s
_RECORD = struct.Struct(_SEQ.format + _FIELDS.format.lstrip("<"))

MAX_EXTRAPOLATION_S = 0.005
"""The head is extrapolated at most this far from its last record (a longer stall holds it there)."""


class HeadRecord(NamedTuple):
    """One published head state: at loop ``time`` (s), ``pan``/``tilt`` (rad) moving at
    ``pan_rate``/``tilt_rate`` (rad/s), written at ``written`` on the shared monotonic clock (s)."""

    time: float
    pan: float
    tilt: float
    pan_rate: float
    tilt_rate: float
    written: float


class AnglePublisher:
    """The writing side: creates the file; ``path`` is what the reader opens.

    ``clock`` stamps each record (``time.monotonic``; the reader's clock must be the same).
    """

    def __init__(self, name: str, clock: Callable[[], float] = _time.monotonic) -> None:
        directory = "/dev/shm" if os.path.isdir("/dev/shm") else None
        fd, self.path = tempfile.mkstemp(prefix=f"gazeloop-{name}-", suffix=".angles", dir=directory)
        os.write(fd, bytes(_RECORD.size))
        self._map = mmap.mmap(fd, _RECORD.size)
        os.close(fd)
        self._seq = 0
        self._clock = clock
        self._last: tuple[float, float, float] | None = None

    def publish(self, time: float, pan: float, tilt: float, *, running: bool = True) -> None:
        """The head at loop ``time``; rates are the difference from the previous publish (0 at first).

        ``running`` False: the loop has not started (the starting angles, written before the run),
        so the record carries no write time and says nothing about where loop time 0 is.
        """
        pan_rate = tilt_rate = 0.0
        if self._last is not None and time > self._last[0]:
            dt = time - self._last[0]
            pan_rate, tilt_rate = (pan - self._last[1]) / dt, (tilt - self._last[2]) / dt
        self._last = (time, pan, tilt)
        written = self._clock() if running else math.nan
        fields = _FIELDS.pack(time, pan, tilt, pan_rate, tilt_rate, written)
        # Copied in by slice assignment, never struct.pack_into on the map: pack_into zero-fills its
        # destination before packing, and a reader in the other process then saw sequence 0, took
        # it for "nothing published yet" and rendered one frame at time 0 with the head at 0 (the
        # chip's window followed that frame away from the target, and 3D estimates were off by up
        # to 0.2 m for the next ten frames; measured: 3 % of reads saw the zeroes).
        self._seq += 1  # odd: a write is under way
        self._map[: _SEQ.size] = _SEQ.pack(self._seq)
        self._map[_SEQ.size :] = fields
        self._seq += 1  # even: the record is whole
        self._map[: _SEQ.size] = _SEQ.pack(self._seq)

    def close(self) -> None:
        """Unmap and remove the file; idempotent."""
        if not self._map.closed:
            self._map.close()
        Path(self.path).unlink(missing_ok=True)


class AngleReader:
    """The reading side, in the other process."""

    def __init__(self, path: str) -> None:
        with open(path, "rb") as f:
            self._map = mmap.mmap(f.fileno(), _RECORD.size, access=mmap.ACCESS_READ)
        self._run_time = RunTimeAxis()  # loop time 0 on the monotonic clock, from the records' stamps

    def read(self) -> HeadRecord | None:
        """The latest whole record, or None before the first publish."""
        while True:
            seq, *fields = _RECORD.unpack(self._map[:])  # one copy of the whole record, then parse it
            if seq == 0:
                return None
            if seq % 2 == 0 and _SEQ.unpack(self._map[: _SEQ.size])[0] == seq:
                record = HeadRecord(*fields)
                self._run_time.observe(record.written, record.time)  # a NaN stamp is not seen
                return record

    def angles_at(self, monotonic_s: float) -> tuple[float, float, float] | None:
        """``(loop time, pan, tilt)`` at ``monotonic_s`` on the shared clock, or None before the first
        publish.  The angles are the latest record's moved on (or back) at its rates to that loop
        time, by at most ``MAX_EXTRAPOLATION_S``.  Before the loop has written a record, the loop
        time is the record's own."""
        record = self.read()
        if record is None:
            return None
        epoch = self._run_time.epoch
        if math.isinf(epoch):
            return record.time, record.pan, record.tilt
        loop_time = monotonic_s - epoch
        step = min(max(loop_time - record.time, -MAX_EXTRAPOLATION_S), MAX_EXTRAPOLATION_S)
        return loop_time, record.pan + record.pan_rate * step, record.tilt + record.tilt_rate * step
