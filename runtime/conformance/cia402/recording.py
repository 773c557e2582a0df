"""What a node sends, recorded with the frames' time stamps: heartbeats and TPDOs as they arrive
(``_Recorder``), and one SYNC loop's TPDOs assigned to the SYNC each answers (``CyclicRun``)."""

from __future__ import annotations

import bisect
import struct
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import canopen

# ---------------------------------------------------------------- recording


class _Recorder:
    """Heartbeats and TPDO1/TPDO2 of one node, each with its frame's time stamp, in arrival order."""

    def __init__(self, network: canopen.Network, node_id: int) -> None:
        self._network = network
        self._cond = threading.Condition()
        self.heartbeats: list[tuple[float, int]] = []  # (time, state without the toggle bit)
        self.tpdo1: list[tuple[float, bytes]] = []
        self.tpdo2: list[tuple[float, bytes]] = []
        self._subscriptions = (
            (0x700 + node_id, self._on_heartbeat),
            (0x180 + node_id, self._on_tpdo1),
            (0x280 + node_id, self._on_tpdo2),
        )
        for cob_id, callback in self._subscriptions:
            network.subscribe(cob_id, callback)

    def _append(self, items: list, item: tuple) -> None:
        with self._cond:
            items.append(item)
            self._cond.notify_all()

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if data:
            self._append(self.heartbeats, (timestamp, data[0] & 0x7F))

    def _on_tpdo1(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._append(self.tpdo1, (timestamp, bytes(data)))

    def _on_tpdo2(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._append(self.tpdo2, (timestamp, bytes(data)))

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait until ``predicate()`` (called under the recorder's lock) holds; False after ``timeout`` s."""
        with self._cond:
            return self._cond.wait_for(predicate, max(timeout, 0.0))

    def first_state(self, since: int, state: int) -> float | None:
        """Time stamp of the first heartbeat from index ``since`` on that shows ``state``."""
        return next((t for t, s in self.heartbeats[since:] if s == state), None)

    def close(self) -> None:
        for cob_id, callback in self._subscriptions:
            self._network.unsubscribe(cob_id, callback)


def _tpdo1_fields(data: bytes) -> tuple[int, int] | None:
    """(statusword, position) of a TPDO1 payload, None if it is shorter than the mapping."""
    return struct.unpack_from("<Hi", data) if len(data) >= 6 else None


@dataclass
class CyclicRun:
    """One run of the SYNC loop: what was sent each cycle, and the TPDOs received for it."""

    period_s: float
    sync_at: list[float] = field(default_factory=list)  # host time just before each SYNC
    tpdo1: list[tuple[float, bytes]] = field(default_factory=list)
    tpdo2: list[tuple[float, bytes]] = field(default_factory=list)

    def per_cycle(self, frames: Sequence[tuple[float, bytes]]) -> list[list[tuple[float, bytes]]]:
        """``frames`` by the cycle of the last SYNC sent before each arrived (earlier ones dropped)."""
        out: list[list[tuple[float, bytes]]] = [[] for _ in self.sync_at]
        for frame in frames:
            k = bisect.bisect_right(self.sync_at, frame[0]) - 1
            if k >= 0:
                out[k].append(frame)
        return out

    def answers(self, frames: Sequence[tuple[float, bytes]]) -> list[list[tuple[float, bytes]]]:
        """``frames`` as the answers of each SYNC, in order.

        When every SYNC got one answer (as many frames after the first SYNC as SYNCs, each after
        its own SYNC) they pair in order: a drive answers SYNCs in order, and a host that caught up
        after a stall sent several SYNCs before the first answer came, which arrival times alone
        misassign (the likely cause of a CI run's D6.1 failure: "following error up to 234",
        three cycles' motion, with the host's SYNC jitter p99 at a whole period).

        Otherwise (answers lost or extra) the ``m`` frames that arrived after SYNC ``j`` and before
        the next one answer the last ``m`` SYNCs up to ``j`` not yet answered: a drive that fell
        behind answers a backlog in one burst, and a SYNC left without an answer lost it.  A
        frame with no such SYNC left (more frames than SYNCs) stays with ``j`` as an extra.
        """
        if self.sync_at:
            inside = [f for f in frames if f[0] >= self.sync_at[0]]
            if len(inside) == len(self.sync_at) and all(
                f[0] >= sent for f, sent in zip(inside, self.sync_at, strict=True)
            ):
                return [[f] for f in inside]
        out: list[list[tuple[float, bytes]]] = [[] for _ in self.sync_at]
        answered = -1  # the last SYNC given an answer
        for j, group in enumerate(self.per_cycle(frames)):
            first = max(answered + 1, j - len(group) + 1)
            for n, frame in enumerate(group):
                k = min(first + n, j)
                out[k].append(frame)
                answered = max(answered, k)
        return out

    def due(self, k: int) -> float:
        """When the answer to SYNC ``k`` is late: after the next SYNC, or a period after SYNC ``k``
        where the host, catching up, sent the next one early."""
        nominal = self.sync_at[k] + self.period_s
        return max(self.sync_at[k + 1], nominal) if k + 1 < len(self.sync_at) else nominal

    def positions(self) -> list[int | None]:
        """Per cycle the position of its TPDO1 (None if it got none, or more than one)."""
        out: list[int | None] = []
        for frames in self.answers(self.tpdo1):
            fields = _tpdo1_fields(frames[0][1]) if len(frames) == 1 else None
            out.append(None if fields is None else fields[1])
        return out
