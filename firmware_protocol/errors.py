"""Errors of the protocol, each named by what happened and carrying the NAK code a device answers with.

Every error raised while decoding a frame is a ``ProtocolError``; ``code``
is the ``NakCode`` that SPEC.md prescribes for it, and ``seq`` / ``type_id``
are the header values found in the frame (``None`` when the frame was too
short to hold them).  For a damaged frame they are a hint only: they failed
the CRC.
"""

from __future__ import annotations

from firmware_protocol.schema import NakCode


class ProtocolError(Exception):
    """A frame or message that does not follow SPEC.md."""

    code: NakCode = NakCode.BAD_VALUE

    def __init__(self, message: str, *, seq: int | None = None, type_id: int | None = None) -> None:
        super().__init__(message)
        self.seq = seq
        self.type_id = type_id


class CobsError(ProtocolError):
    """The bytes between two delimiters are not valid COBS: the frame was damaged in transit."""

    code = NakCode.BAD_CRC  # a COBS violation is damage, like a CRC mismatch (SPEC.md §7)


class CrcError(ProtocolError):
    """The CRC-32 over header and payload does not match the frame's last four bytes."""

    code = NakCode.BAD_CRC


class LengthError(ProtocolError):
    """A frame shorter than a header and a CRC, or a payload that does not fit its message's layout."""

    code = NakCode.BAD_LENGTH


class TruncatedError(LengthError):
    """A frame shorter than a header and a CRC (16 bytes decoded): typically cut short by a reset."""


class OversizedError(ProtocolError):
    """A frame longer than MAX_FRAME_BYTES (decoded) or MAX_ENCODED_BYTES (encoded)."""

    code = NakCode.OVERSIZED


class UnknownTypeError(ProtocolError):
    """An intact frame whose type id is not in the catalogue."""

    code = NakCode.UNKNOWN_TYPE


class VersionError(ProtocolError):
    """An intact frame whose major version is not this protocol's."""

    code = NakCode.UNSUPPORTED_VERSION


class FieldValueError(ProtocolError, ValueError):
    """A field missing, unknown, mistyped or out of range (on encode), or a count beyond its maximum."""

    code = NakCode.BAD_VALUE
