"""Consistent Overhead Byte Stuffing (Cheshire and Baker, 1999), in pure Python.

COBS removes every 0x00 from a frame at a cost of one byte plus one per 254,
so 0x00 can delimit frames and a receiver resynchronises at the next 0x00
after any garbage.  Pure Python, so no user needs a compiler; written run by
run (``bytes.split`` / slicing, which run at C speed) rather than byte by
byte, which is what makes it fast enough for 1 kHz frames.

The encoding is the canonical one: append a 0x00 to the data, replace every
0x00 by the distance to the next one, split runs longer than 254 with a 0xFF
code, drop the appended 0x00.  A run of exactly 254 non-zero bytes is
therefore followed by a 0x01 code (SPEC.md §2 gives the reference C routine).
"""

from __future__ import annotations

from firmware_protocol.errors import CobsError


def max_encoded_len(n: int) -> int:
    """The longest COBS encoding of ``n`` bytes (no delimiter): one code byte plus one per 254 bytes."""
    return n + 1 + n // 254


#: the code byte for a run of ``n`` non-zero bytes followed by a zero, n < 254.
_CODE = [bytes((n + 1,)) for n in range(254)]


def encode(data: bytes) -> bytes:
    """COBS-encode ``data``; the result holds no 0x00 and excludes the delimiter."""
    runs = data.split(b"\x00")  # each run is followed by a zero (the real one, or the appended one)
    lengths = list(map(len, runs))
    if max(lengths) < 254:
        # the common case: interleave code bytes and runs with slice assignments, all at C speed
        pieces = runs * 2
        pieces[0::2] = map(_CODE.__getitem__, lengths)
        pieces[1::2] = runs
        return b"".join(pieces)
    out: list[bytes] = []
    for run in runs:
        while len(run) >= 254:  # a 0xFF code: 254 bytes, no zero after them
            out.append(b"\xff")
            out.append(run[:254])
            run = run[254:]
        out.append(_CODE[len(run)])
        out.append(run)
    return b"".join(out)


def decode(data: bytes) -> bytes:
    """Decode one COBS frame (without its delimiter).

    Raises ``CobsError`` if ``data`` is empty, holds a 0x00, or a code byte
    points past its end.  Both the canonical encoding and the variant that
    omits the 0x01 after a final 0xFF block decode to the same bytes.
    """
    n = len(data)
    if n == 0:
        raise CobsError("empty COBS frame")
    if b"\x00" in data:
        raise CobsError("0x00 inside a COBS frame")
    # Each code byte but the first stands where a zero of the data was, unless the
    # code before it was 0xFF (254 bytes and no zero): overwrite the codes with 0x00
    # in place, then delete the first and the ones after a 0xFF.
    out = bytearray(data)
    i = 0
    after_ff: list[int] = []
    while i < n:
        code = out[i]
        out[i] = 0
        i += code
        if code == 0xFF and i < n:
            after_ff.append(i)
    if i != n:
        raise CobsError(f"COBS code runs {i - n} bytes past the end of the {n}-byte frame")
    for j in reversed(after_ff):
        del out[j]
    del out[0]
    return bytes(out)
