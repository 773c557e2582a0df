"""A head's latest (time, pan, tilt), shared with another process through a memory-mapped file.

The loop's process writes one record per cycle; a simulated board in another
process (the mock rig's boards behind real transports, ``sim_backends.transported``)
reads it to render through the head the loop is moving.  A sequence lock keeps
reads whole without any lock between the processes: the writer makes the
counter odd, writes, makes it even; a reader retries while the counter is odd
or changed under it.  The file lives in /dev/shm where there is one (memory,
no disk I/O).
"""

from __future__ import annotations

import mmap
import os
import struct
import tempfile
from pathlib import Path

_RECORD = struct.Struct("<Q3d")  # sequence, time s, pan rad, tilt rad
_SEQ = struct.Struct("<Q")


class AnglePublisher:
    """The writing side: creates the file; ``path`` is what the reader opens."""

    def __init__(self, name: str) -> None:
        directory = "/dev/shm" if os.path.isdir("/dev/shm") else None
        fd, self.path = tempfile.mkstemp(prefix=f"gazeloop-{name}-", suffix=".angles", dir=directory)
        os.write(fd, bytes(_RECORD.size))
        self._map = mmap.mmap(fd, _RECORD.size)
        os.close(fd)
        self._seq = 0

    def publish(self, time: float, pan: float, tilt: float) -> None:
        self._seq += 1  # odd: a write is under way
        _SEQ.pack_into(self._map, 0, self._seq)
        _RECORD.pack_into(self._map, 0, self._seq, time, pan, tilt)
        self._seq += 1  # even: the record is whole
        _SEQ.pack_into(self._map, 0, self._seq)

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

    def read(self) -> tuple[float, float, float] | None:
        """The latest whole ``(time, pan, tilt)``, or None before the first publish."""
        while True:
            seq, time, pan, tilt = _RECORD.unpack_from(self._map, 0)
            if seq == 0:
                return None
            if seq % 2 == 0 and _SEQ.unpack_from(self._map, 0)[0] == seq:
                return time, pan, tilt
