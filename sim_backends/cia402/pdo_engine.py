"""A simulated drive's PDO traffic: its valid PDO channels, the RPDOs it takes, the TPDOs it sends.

``pdo`` checks and reads the PDO objects; ``PdoEngine`` acts on them.  ``remap`` rebuilds the valid
RPDO and TPDO channels from the stored communication and mapping objects (after a write or a
reset) and subscribes the drive's RPDO callback to exactly their COB-IDs; RPDO data waiting for
SYNC is kept only while its channel's mapping stays the same, and a TPDO channel that changed
starts its SYNC count and its last-sent data afresh.

Contract (CiA 301 transmission types).  ``receive`` takes one RPDO frame: shorter than its mapping
it is ignored (``warn`` EMCY 0x8210), longer its mapped part is used (``warn`` EMCY 0x8220); a
synchronous RPDO (0-240) waits for the next SYNC (the latest of each channel), written there by
``apply_pending`` in channel order; an asynchronous one (254/255) is written at once and
``after_write`` called.  A written value the drive refuses (``SdoAbortedError``) is ignored, as
over SDO.  ``sync_tpdos`` gives the TPDOs due at a SYNC: types 1-240 every n-th SYNC, 0 and
254/255 when their data changed; ``event_tpdos`` the event-driven ones (254/255) whose data
changed.  The engine sends nothing itself (the drive passes the frames through its fault
injection) and takes no lock (the drive holds its own around every call).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

from canopen import LocalNode
from canopen.sdo import SdoAbortedError

from sim_backends.cia402 import objects as obj
from sim_backends.cia402.pdo import MappedObject, PdoChannel, read_channel
from sim_backends.cia402.port import Callback, NodePort

Frame = tuple[int, bytes]  # COB-ID, data


class PdoEngine:
    """The PDO channels of the drive on ``node``; see the module docstring.

    ``store`` writes one mapped object of an RPDO into the dictionary (with the drive's write
    callbacks), ``tpdo_data`` packs a TPDO's data from the objects now, ``warn`` sends a warning
    EMCY.
    """

    def __init__(
        self,
        node: LocalNode,
        store: Callable[[MappedObject, bytes], None],
        tpdo_data: Callable[[PdoChannel], bytes],
        warn: Callable[[int], None],
    ) -> None:
        self._node = node
        self._store = store
        self._tpdo_data = tpdo_data
        self._warn = warn
        self._rpdos: dict[int, PdoChannel] = {}  # by number, valid ones only
        self._rpdo_cob_ids: set[int] = set()  # COB-IDs subscribed for them
        self._tpdos: dict[int, PdoChannel] = {}
        self._event_tpdo_numbers: list[int] = []  # of _tpdos, the event-driven ones (254/255)
        self._pending_rpdos: dict[int, bytes] = {}  # synchronous RPDO data waiting for SYNC
        self._tpdo_counts: dict[int, int] = {}  # SYNCs since the last transmission, types 1-240
        self._tpdo_last: dict[int, bytes] = {}  # last data sent, for types 0, 254, 255

    @property
    def has_event_tpdos(self) -> bool:
        """Whether a valid TPDO is event-driven (254/255)."""
        return bool(self._event_tpdo_numbers)

    def remap(self, port: NodePort, on_rpdo: Callback) -> None:
        """Rebuild the channels from the stored objects; ``on_rpdo`` subscribed to the RPDOs' COB-IDs."""
        rpdos = {n: read_channel(self._node, n, receive=True) for n in range(1, obj.PDO_CHANNELS + 1)}
        tpdos = {n: read_channel(self._node, n, receive=False) for n in range(1, obj.PDO_CHANNELS + 1)}
        old_rpdos, self._rpdos = self._rpdos, {n: ch for n, ch in rpdos.items() if ch.valid}
        cob_ids = {ch.cob_id for ch in self._rpdos.values()}
        for cob_id in self._rpdo_cob_ids - cob_ids:
            port.unsubscribe(cob_id, on_rpdo)
        for cob_id in cob_ids - self._rpdo_cob_ids:
            port.subscribe(cob_id, on_rpdo)
        self._rpdo_cob_ids = cob_ids
        # data waiting for SYNC is only good for the mapping it was received with
        self._pending_rpdos = {
            n: data for n, data in self._pending_rpdos.items() if old_rpdos.get(n) == self._rpdos.get(n)
        }
        new_tpdos = {n: ch for n, ch in tpdos.items() if ch.valid}
        for number in set(self._tpdos) | set(new_tpdos):
            if self._tpdos.get(number) != new_tpdos.get(number):
                self._tpdo_counts.pop(number, None)
                self._tpdo_last.pop(number, None)
        self._tpdos = new_tpdos
        self._event_tpdo_numbers = [n for n, ch in new_tpdos.items() if ch.transmission_type >= 254]

    def reset_traffic(self) -> None:
        """Forget the RPDOs waiting for SYNC, the SYNC counts and the data last sent."""
        self._pending_rpdos.clear()
        self._tpdo_counts.clear()
        self._tpdo_last.clear()

    def drop_pending(self) -> None:
        """Forget the RPDOs waiting for SYNC (lost with the bus)."""
        self._pending_rpdos.clear()

    def receive(self, can_id: int, data: bytearray, after_write: Callable[[], None]) -> None:
        """One RPDO frame on ``can_id``: kept for SYNC, or written at once and ``after_write`` called."""
        for number, channel in self._rpdos.items():
            if channel.cob_id != can_id:
                continue
            if len(data) < channel.size:
                self._warn(obj.EMCY_PDO_LENGTH_ERROR)
                continue
            if len(data) > channel.size:
                self._warn(obj.EMCY_PDO_LENGTH_EXCEEDED)
            if channel.synchronous:
                self._pending_rpdos[number] = bytes(data)
            else:
                self._write_rpdo(channel, bytes(data))
                after_write()

    def apply_pending(self) -> None:
        """At SYNC: write the synchronous RPDOs received since the last one, in channel order."""
        for number in sorted(self._pending_rpdos):
            self._write_rpdo(self._rpdos[number], self._pending_rpdos[number])
        self._pending_rpdos.clear()

    def _write_rpdo(self, channel: PdoChannel, data: bytes) -> None:
        for mapped, value in channel.unpack(data):
            # a value the drive refuses (e.g. an unsupported mode) is ignored, as over SDO
            with contextlib.suppress(SdoAbortedError):
                self._store(mapped, value)

    def sync_tpdos(self) -> list[Frame]:
        """The TPDOs due at this SYNC: types 1-240 every n-th SYNC, 0 and 254/255 if their data changed."""
        frames = []
        for number, channel in self._tpdos.items():
            tt = channel.transmission_type
            if 1 <= tt <= 240:
                count = self._tpdo_counts.get(number, 0) + 1
                self._tpdo_counts[number] = count % tt
                if count == tt:
                    frames.append(self._tpdo_frame(number, channel))
            else:
                frames.extend(self._changed_tpdo(number, channel))
        return frames

    def event_tpdos(self) -> list[Frame]:
        """The event-driven TPDOs (254/255) whose data changed since they were last sent."""
        frames = []
        for number in self._event_tpdo_numbers:
            frames.extend(self._changed_tpdo(number, self._tpdos[number]))
        return frames

    def _tpdo_frame(self, number: int, channel: PdoChannel) -> Frame:
        data = self._tpdo_data(channel)
        self._tpdo_last[number] = data
        return channel.cob_id, data

    def _changed_tpdo(self, number: int, channel: PdoChannel) -> list[Frame]:
        data = self._tpdo_data(channel)
        if self._tpdo_last.get(number) == data:
            return []
        self._tpdo_last[number] = data
        return [(channel.cob_id, data)]
