"""The drive's PDOs as its communication and mapping objects configure them (CiA 301).

canopen's ``PdoMap`` is a master's copy of a mapping, read over SDO; a device must instead act on
its own objects as they are written, refuse what it cannot do, and move bytes between frames and
its dictionary.  That is this module: ``check_write`` is called before a PDO object is stored and
raises ``SdoAbortedError`` with the CiA 301 abort code for a write the drive refuses;
``read_channel`` gives the channel as stored; ``PdoChannel`` packs and unpacks frames.

Rules enforced (the usual remap sequence works: disable the COB-ID, set the count to 0, write the
entries, set the count, enable the COB-ID):

* mapping entries may only change while the count (sub 0) is 0, and the count only while the PDO
  is disabled (COB-ID bit 31 set): abort 0x06010000;
* a mapped object must exist (0x06020000), be PDO-mappable in that direction (RPDO: writable,
  TPDO: readable), a number, and be mapped whole, in bytes (0x06040041); the mapped total is at
  most 64 bits (0x06040042), the classic CAN frame;
* COB-IDs are 11-bit (bit 29 set: 0x06090030), not a restricted CAN-ID of CiA 301, and may not be
  changed while the PDO is valid (0x06090030; disable it first);
* transmission types: RPDO 0-240 (synchronous: acted on at the next SYNC) and 254/255 (at once);
  TPDO 0 (on SYNC, when the mapped data changed), 1-240 (every n-th SYNC), 254/255 (when the
  mapped data changed).  Others abort with 0x06090030 (252/253 need RTR, which canopen's Network
  does not deliver).  Bit 30 of a TPDO COB-ID (no RTR) is stored as written.
"""

from __future__ import annotations

import itertools
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property

from canopen import LocalNode
from canopen.objectdictionary import ODArray, ODRecord, ODVariable
from canopen.sdo import SdoAbortedError

from sim_backends.cia402.objects import (
    ABORT_INVALID_VALUE,
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    ABORT_UNSUPPORTED_ACCESS,
    PDO_CHANNELS,
    RPDO_COMMUNICATION,
    RPDO_MAPPING,
    TPDO_COMMUNICATION,
    TPDO_MAPPING,
)

PDO_NOT_VALID = 1 << 31
EXTENDED_FRAME = 1 << 29
MAX_PDO_BITS = 64
_ABORT_NOT_IN_OD = 0x06020000
_RESTRICTED_COB_IDS = (
    range(0x000, 0x080),
    range(0x101, 0x181),
    range(0x581, 0x600),
    range(0x601, 0x680),
    range(0x6E0, 0x700),
    range(0x701, 0x800),
)
_TRANSMISSION_TYPES = frozenset(range(241)) | {254, 255}  # the same for RPDOs and TPDOs here


@dataclass(frozen=True)
class MappedObject:
    """One entry of a mapping: which object, and its dictionary entry."""

    index: int
    subindex: int
    od: ODVariable

    @property
    def size(self) -> int:
        """Bytes in the frame."""
        return len(self.od) // 8

    @property
    def code(self) -> str:
        """The ``struct`` code of its value (``_mapped_variable`` maps no object without one)."""
        code = _struct_code(self.od)
        assert code is not None
        return code


def _struct_code(od: ODVariable) -> str | None:
    """The ``struct`` code of ``od``'s value, if it has one of exactly its size (mappable types do)."""
    layout = ODVariable.STRUCT_TYPES.get(od.data_type)
    if layout is None or layout.size * 8 != len(od) or struct.calcsize(layout.format) != layout.size:
        return None  # strings; canopen's 24-, 40-, 48- and 56-bit types (struct has no such codes)
    return layout.format.lstrip("<")


@dataclass(frozen=True)
class PdoChannel:
    """One PDO as configured: ``number`` 1-4, COB-ID without flag bits, validity and mapping."""

    number: int
    receive: bool
    cob_id: int
    valid: bool
    transmission_type: int
    objects: tuple[MappedObject, ...]

    @cached_property
    def size(self) -> int:
        """Bytes of the mapped data."""
        return sum(o.size for o in self.objects)

    @property
    def synchronous(self) -> bool:
        """Whether the PDO is tied to SYNC (types 0-240)."""
        return self.transmission_type <= 240

    @cached_property
    def _layout(self) -> struct.Struct:
        return struct.Struct("<" + "".join(o.code for o in self.objects))

    @cached_property
    def _offsets(self) -> tuple[int, ...]:
        return tuple(itertools.accumulate((o.size for o in self.objects), initial=0))

    def pack(self, values: Iterable[int]) -> bytes:
        """The frame's data: ``values``, one per mapped object in mapping order, encoded as the
        dictionary does (little-endian, the object's size).  Raises ``struct.error`` for a value
        out of its object's range."""
        return self._layout.pack(*values)

    def unpack(self, data: bytes) -> list[tuple[MappedObject, bytes]]:
        """``(object, its bytes)`` per mapped object from ``data`` (at least ``size`` long)."""
        offsets = self._offsets
        return [(o, bytes(data[offsets[i] : offsets[i + 1]])) for i, o in enumerate(self.objects)]


def _stored_u32(node: LocalNode, index: int, subindex: int) -> int:
    return struct.unpack("<I", node.get_data(index, subindex))[0]


def _stored_u8(node: LocalNode, index: int, subindex: int) -> int:
    return node.get_data(index, subindex)[0]


def _mapped_variable(node: LocalNode, entry: int, receive: bool) -> ODVariable:
    """The dictionary entry a mapping value names; abort if it cannot be mapped so."""
    index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
    od = node.object_dictionary
    if index not in od:
        raise SdoAbortedError(_ABORT_NOT_IN_OD)
    obj = od[index]
    if isinstance(obj, (ODRecord, ODArray)):
        if subindex not in obj.subindices:
            raise SdoAbortedError(_ABORT_NOT_IN_OD)
        obj = obj[subindex]
    elif subindex != 0:
        raise SdoAbortedError(_ABORT_NOT_IN_OD)
    accessible = obj.writable if receive else obj.readable
    if not (obj.pdo_mappable and accessible and bits == len(obj) and _struct_code(obj) is not None):
        raise SdoAbortedError(ABORT_NOT_MAPPABLE)
    return obj


def _check_mapping(node: LocalNode, map_index: int, count: int, receive: bool) -> None:
    bits = 0
    for subindex in range(1, count + 1):
        bits += len(_mapped_variable(node, _stored_u32(node, map_index, subindex), receive))
    if bits > MAX_PDO_BITS:
        raise SdoAbortedError(ABORT_PDO_LENGTH)


def _check_cob_id(node: LocalNode, comm_index: int, value: int) -> None:
    if value & EXTENDED_FRAME:
        raise SdoAbortedError(ABORT_INVALID_VALUE)
    if value & PDO_NOT_VALID:
        return
    cob_id = value & 0x7FF
    if any(cob_id in r for r in _RESTRICTED_COB_IDS):
        raise SdoAbortedError(ABORT_INVALID_VALUE)
    current = _stored_u32(node, comm_index, 1)
    if not current & PDO_NOT_VALID and current & 0x7FF != cob_id:
        raise SdoAbortedError(ABORT_INVALID_VALUE)


# ``(receive, mapping, channel 0-3)`` of each PDO object index: looked up on every object write,
# which an RPDO does twice a SYNC.
_PDO_OBJECTS = {
    base + channel: (receive, mapping, channel)
    for base, receive, mapping in (
        (RPDO_COMMUNICATION, True, False),
        (RPDO_MAPPING, True, True),
        (TPDO_COMMUNICATION, False, False),
        (TPDO_MAPPING, False, True),
    )
    for channel in range(PDO_CHANNELS)
}


def is_pdo_object(index: int) -> bool:
    """Whether ``index`` is one of the PDO communication or mapping objects."""
    return index in _PDO_OBJECTS


def check_write(node: LocalNode, index: int, subindex: int, data: bytes) -> None:
    """Refuse, with ``SdoAbortedError``, a write to a PDO object that CiA 301 does not allow now."""
    where = _PDO_OBJECTS.get(index)
    if where is None:
        return
    receive, mapping, channel = where
    comm_index = (RPDO_COMMUNICATION if receive else TPDO_COMMUNICATION) + channel
    map_index = (RPDO_MAPPING if receive else TPDO_MAPPING) + channel
    if mapping:
        if subindex == 0:
            if not _stored_u32(node, comm_index, 1) & PDO_NOT_VALID:
                raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)
            _check_mapping(node, map_index, data[0], receive)
        else:
            if _stored_u8(node, map_index, 0) != 0:
                raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)
            value = struct.unpack("<I", data)[0]
            if value:  # an all-zero entry is an unused slot
                _mapped_variable(node, value, receive)
    elif subindex == 1:
        _check_cob_id(node, comm_index, struct.unpack("<I", data)[0])
    elif subindex == 2 and data[0] not in _TRANSMISSION_TYPES:
        raise SdoAbortedError(ABORT_INVALID_VALUE)


def read_channel(node: LocalNode, number: int, receive: bool) -> PdoChannel:
    """PDO ``number`` (1-4) as its objects now say."""
    comm_index = (RPDO_COMMUNICATION if receive else TPDO_COMMUNICATION) + number - 1
    map_index = (RPDO_MAPPING if receive else TPDO_MAPPING) + number - 1
    cob = _stored_u32(node, comm_index, 1)
    objects = []
    for subindex in range(1, _stored_u8(node, map_index, 0) + 1):
        entry = _stored_u32(node, map_index, subindex)
        objects.append(MappedObject(entry >> 16, (entry >> 8) & 0xFF, _mapped_variable(node, entry, receive)))
    return PdoChannel(
        number=number,
        receive=receive,
        cob_id=cob & 0x7FF,
        valid=not cob & PDO_NOT_VALID,
        transmission_type=_stored_u8(node, comm_index, 2),
        objects=tuple(objects),
    )
