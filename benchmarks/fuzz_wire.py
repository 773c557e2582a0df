"""Fuzz target ``wire``: mutated CPV wire frames through ``StreamDecoder.feed_events``, as the driver reads.

A campaign is a sequence of *segments*, each a fresh decoder (as a driver's session has) fed one
stream in a random chunking (single bytes, small reads, a CDC port's 4 KiB reads, or all at once).
A segment holds ``FRAMES_PER_SEGMENT`` mutated frames, valid messages sent intact between them, and
garbage.  Mutated frames come in two halves:

* *re-CRCed*: a valid frame's header or payload is mutated (type, version, counts, lengths, bytes,
  cuts, extensions, splices, type confusion), then its CRC is recomputed, so the decoder's checks
  past the CRC (version, type, payload length, counts) are reached;
* *damaged*: bytes of the decoded frame (CRC included) or of its COBS encoding are mutated and the
  CRC is left alone.

Every item ends with a 0x00, so every intact frame follows a delimiter and must come out as the
very message sent.  The decoder's contract (``firmware_protocol/stream.py``) is checked whole: it
never raises; it returns one event per non-empty delimited frame, a ``Message`` or a
``ProtocolError``; it never buffers more than ``MAX_ENCODED_BYTES``; its counters add up.  Every
decoded message also goes through ``check_values`` and, for FEATURE_FRAME, the driver's
``window_features``, which must not raise either.
"""

from __future__ import annotations

import random
import struct
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import firmware_protocol as fp
from benchmarks.fuzz_common import ContractViolation, Deadline, Findings, InputTimeout, input_rng
from drivers.cpv_board import window_features
from firmware_protocol import cobs
from firmware_protocol.schema import HEADER_BYTES, MESSAGES, Field, MessageSpec
from firmware_protocol.vectors import vectors

TARGET = "wire"
FRAMES_PER_SEGMENT = 50
POOL_SIZE = 256
"""Random valid messages generated (from the seed) beside the named test vectors."""

_CRC = struct.Struct("<I")
_ERROR_COUNTERS = (
    "crc_errors",
    "cobs_errors",
    "oversized",
    "truncated",
    "unknown_type",
    "bad_length",
    "bad_version",
    "bad_value",
)
_CHUNKINGS = ("bytes", "small", "medium", "cdc", "whole")


# ---------------------------------------------------------------- valid messages


def _random_value(rng: random.Random, f: Field) -> Any:
    if f.is_text:
        return "".join(
            rng.choice("abcdefghijklmnopqrstuvwxyz-0123456789") for _ in range(rng.randrange(f.size))
        )
    if f.code == "f":
        return rng.choice((0.0, -0.0, 1.5, -412.5, 3.0e38, 1e-38, rng.uniform(-1e6, 1e6)))
    if f.values and rng.random() < 0.7:
        return rng.choice(list(f.values))
    top = 1 << (8 * f.size)
    return rng.choice((0, 1, top - 1, fp.NO_POINT & (top - 1), rng.randrange(top)))


def random_message(rng: random.Random, spec: MessageSpec) -> fp.Message:
    """A valid message of ``spec`` with random field values, groups and blobs within the limits."""
    fields: dict[str, Any] = {f.name: _random_value(rng, f) for f in spec.fields}
    if spec.group:
        g = spec.group
        items = rng.randrange(g.max_count + 1)
        fields[g.name] = [{f.name: _random_value(rng, f) for f in g.fields} for _ in range(items)]
    if spec.blob:
        fields[spec.blob.name] = rng.randbytes(rng.randrange(spec.max_blob_bytes + 1))
    return fp.message(spec.type, seq=rng.randrange(1 << 16), device_time_us=rng.randrange(1 << 64), **fields)


class Pool:
    """The valid messages mutations start from: the test vectors and ``POOL_SIZE`` random ones."""

    def __init__(self, seed: int) -> None:
        specs = list(MESSAGES)
        self.messages = [m for _, m in vectors()]
        self.messages += [
            random_message(rng, rng.choice(specs))
            for rng in (input_rng(seed, "wire-pool", k) for k in range(POOL_SIZE))
        ]
        self.wire = [fp.encode(m) for m in self.messages]
        self.raw = [fp.encode_frame(m) for m in self.messages]
        self.specs = [fp.spec_for(m.type) for m in self.messages]


# ---------------------------------------------------------------- mutations


def _recrc(body: bytes | bytearray) -> bytes:
    return cobs.encode(bytes(body) + _CRC.pack(fp.crc32(body))) + b"\x00"


def _count_offset(spec: MessageSpec) -> int | None:
    """Offset in the frame of the group count (then, for a blob, its u16 length), or None."""
    if not (spec.group or spec.blob):
        return None
    return HEADER_BYTES + sum(f.size for f in spec.fields)


def mutated_recrc(rng: random.Random, pool: Pool) -> bytes:
    """A valid frame with its header or payload mutated and its CRC recomputed (with delimiter)."""
    k = rng.randrange(len(pool.raw))
    body = bytearray(pool.raw[k][:-4])
    n_payload = len(body) - HEADER_BYTES
    op = rng.randrange(11)
    if op == 0:  # any type id: unknown ones, and the other direction's
        body[1] = rng.randrange(256)
    elif op == 1:  # any version: other majors, newer minors
        body[0] = rng.randrange(256)
    elif op == 2:  # random payload bytes
        for _ in range(rng.randrange(1, 6)):
            if n_payload:
                body[rng.randrange(HEADER_BYTES, len(body))] = rng.randrange(256)
    elif op == 3:  # flipped payload bits
        for _ in range(rng.randrange(1, 4)):
            if n_payload:
                body[rng.randrange(HEADER_BYTES, len(body))] ^= 1 << rng.randrange(8)
    elif op == 4:  # payload cut short (or the header itself)
        del body[rng.randrange(len(body) + 1) :]
    elif op == 5:  # payload extended: a newer minor's fields, or past MAX_FRAME_BYTES
        body += rng.randbytes(rng.choice((1, 4, rng.randrange(1, 40), rng.randrange(200, 400))))
    elif op == 6:  # the group count and the blob length at their edges
        at = _count_offset(pool.specs[k])
        if at is None or at >= len(body):
            body[1] = rng.randrange(256)
        else:
            spec = pool.specs[k]
            top = spec.group.max_count if spec.group else 0
            body[at] = rng.choice((0, top, top + 1, 255, rng.randrange(256)))
            if spec.blob and at + 2 < len(body):
                body[at + 1 : at + 3] = rng.choice((0, 1, 255, 256, 0xFFFF, rng.randrange(1 << 16))).to_bytes(
                    2, "little"
                )
    elif op == 7:  # the head of one frame on the tail of another
        other = pool.raw[rng.randrange(len(pool.raw))][:-4]
        body = body[: rng.randrange(len(body) + 1)] + other[rng.randrange(len(other) + 1) :]
    elif op == 8:  # bytes inserted or deleted in the middle
        at = rng.randrange(len(body) + 1)
        if rng.random() < 0.5:
            body[at:at] = rng.randbytes(rng.randrange(1, 16))
        else:
            del body[at : at + rng.randrange(1, 16)]
    elif op == 9:  # another type's payload under this header (type confusion)
        other = pool.raw[rng.randrange(len(pool.raw))][:-4]
        body = body[:HEADER_BYTES] + other[HEADER_BYTES:]
    else:  # a whole random header and payload
        body = bytearray(rng.randbytes(rng.randrange(0, 300)))
    return _recrc(body)


def mutated_damaged(rng: random.Random, pool: Pool) -> bytes:
    """A valid frame damaged in transit, CRC not fixed: decoded bytes (CRC included) or COBS bytes."""
    k = rng.randrange(len(pool.raw))
    op = rng.randrange(6)
    if op == 0:  # flipped bits anywhere in the decoded frame, the CRC included
        raw = bytearray(pool.raw[k])
        for _ in range(rng.randrange(1, 4)):
            raw[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        return cobs.encode(bytes(raw)) + b"\x00"
    if op == 1:  # the CRC bytes themselves
        raw = bytearray(pool.raw[k])
        raw[-rng.randrange(1, 5)] = rng.randrange(256)
        return cobs.encode(bytes(raw)) + b"\x00"
    wire = bytearray(pool.wire[k][:-1])
    if op == 2:  # random COBS bytes, code bytes included (a zero splits the frame in two)
        for _ in range(rng.randrange(1, 4)):
            wire[rng.randrange(len(wire))] = rng.randrange(256)
    elif op == 3:  # cut short, then a delimiter (a reset mid-frame)
        del wire[rng.randrange(len(wire)) :]
    elif op == 4:  # a byte lost
        del wire[rng.randrange(len(wire))]
    else:  # a byte doubled
        at = rng.randrange(len(wire))
        wire[at:at] = wire[at : at + 1]
    return bytes(wire) + b"\x00"


def garbage(rng: random.Random) -> bytes:
    """Noise on the line, ended by a delimiter so the next frame starts clean."""
    op = rng.randrange(4)
    if op == 0:  # random bytes, zeros included
        return rng.randbytes(rng.randrange(1, 400)) + b"\x00"
    if op == 1:  # a long run without zeros: an oversized frame
        n = rng.randrange(fp.MAX_ENCODED_BYTES - 5, 3 * fp.MAX_ENCODED_BYTES)
        return rng.randbytes(n).replace(b"\x00", b"\x01") + b"\x00"
    if op == 2:  # delimiters only (flushes)
        return b"\x00" * rng.randrange(1, 8)
    return rng.randbytes(rng.randrange(1, 20)).replace(b"\x00", b"\x01") + b"\x00"


# ---------------------------------------------------------------- segments


class Segment:
    """One stream for one decoder, with the events its contract requires at the intact frames."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.frames = 0  # non-empty delimited frames in the stream
        self.intact: dict[int, fp.Message] = {}  # frame index -> the message that must come out there
        self.recrc = 0
        self.damaged = 0
        self.garbage = 0

    def add(self, data: bytes, message: fp.Message | None = None) -> None:
        if message is not None:
            self.intact[self.frames] = message
        self.parts.append(data)
        self.frames += sum(1 for piece in data.split(b"\x00") if piece)

    @property
    def stream(self) -> bytes:
        return b"".join(self.parts)


def build_segment(rng: random.Random, pool: Pool, frames: int) -> Segment:
    """``frames`` mutated frames (about half re-CRCed), with intact frames and garbage between them."""
    seg = Segment()
    while seg.recrc + seg.damaged < frames:
        roll = rng.random()
        if roll < 0.2:
            k = rng.randrange(len(pool.wire))
            seg.add(pool.wire[k], pool.messages[k])
        elif roll < 0.3:
            seg.add(garbage(rng))
            seg.garbage += 1
        elif roll < 0.65:
            seg.add(mutated_recrc(rng, pool))
            seg.recrc += 1
        else:
            seg.add(mutated_damaged(rng, pool))
            seg.damaged += 1
    return seg


def chunk_cuts(rng: random.Random, length: int) -> list[int]:
    """Where reads split a stream of ``length`` bytes (positions, increasing, ending at ``length``)."""
    mode = rng.choices(_CHUNKINGS, weights=(1, 8, 8, 4, 2))[0]
    if mode == "whole":
        return [length]
    cuts, at = [], 0
    while at < length:
        if mode == "bytes":
            at += 1
        elif mode == "small":
            at += rng.randrange(1, 17)
        elif mode == "medium":
            at += rng.randrange(1, 600)
        else:
            at += 4096
        cuts.append(min(at, length))
    return cuts


def check_stream(
    stream: bytes, cuts: Sequence[int], intact: dict[int, fp.Message]
) -> tuple[int, dict[str, int]]:
    """Feed ``stream`` to a fresh decoder split at ``cuts``; the intact frames recovered and its counters.

    Raises whatever the decoder (or a consumer of its messages) raises, and ``ContractViolation``
    for a broken contract that raised nothing.
    """
    dec = fp.StreamDecoder()
    events: list[fp.Message | fp.ProtocolError] = []
    prev = 0
    for cut in cuts:
        events += dec.feed_events(stream[prev:cut])
        prev = cut
        if dec.buffered > fp.MAX_ENCODED_BYTES:
            raise ContractViolation("decoder buffered more than MAX_ENCODED_BYTES")
    messages = 0
    for event in events:
        if isinstance(event, fp.Message):
            messages += 1
            fp.check_values(event)  # returns problems, never raises
            if event.type == fp.MessageType.FEATURE_FRAME:
                window_features(event)
        elif not isinstance(event, fp.ProtocolError):
            raise ContractViolation(f"decoder returned a {type(event).__name__}")
    c = dec.counters
    if c["bytes"] != len(stream) or c["frames"] != messages:
        raise ContractViolation("decoder counters bytes/frames disagree with what it was fed and returned")
    if sum(c[name] for name in _ERROR_COUNTERS) != len(events) - messages:
        raise ContractViolation("decoder error counters disagree with the errors it returned")
    *complete, tail = stream.split(b"\x00")
    # one event per non-empty delimited frame, and one for an unfinished frame already too long
    frames = sum(1 for piece in complete if piece) + (len(tail) > fp.MAX_ENCODED_BYTES)
    if len(events) != frames:
        raise ContractViolation("decoder returned other than one event per delimited frame")
    recovered = sum(
        1 for at, msg in intact.items() if isinstance(events[at], fp.Message) and events[at] == msg
    )
    return recovered, c


def run(frames: int, seed: int, out: Path | None, deadline: Deadline) -> dict[str, Any]:
    """Fuzz ``frames`` mutated frames; the report (see ``benchmarks.fuzz``)."""
    findings = Findings(TARGET, out / TARGET if out else None)
    pool = Pool(seed)
    totals = dict.fromkeys(fp.COUNTERS, 0)
    sent = recovered = recrc = damaged = garbage_items = 0
    start = time.perf_counter()
    index = done = 0
    while done < frames:
        rng = input_rng(seed, TARGET, index)
        seg = build_segment(rng, pool, min(FRAMES_PER_SEGMENT, frames - done))
        stream = seg.stream
        cuts = chunk_cuts(rng, len(stream))
        meta = {"seed": seed, "segment": index, "frames": seg.recrc + seg.damaged, "cuts": cuts}
        got = None
        try:
            with deadline.bound():
                got, counters = check_stream(stream, cuts, seg.intact)
        except InputTimeout:
            findings.hang(stream, ".bin", meta)
        except Exception as err:
            findings.escape(err, stream, ".bin", meta)
        if got is not None:
            if got != len(seg.intact):
                findings.escape(
                    ContractViolation("an intact frame after garbage was not recovered"),
                    stream,
                    ".bin",
                    meta | {"intact_recovered": got, "intact_sent": len(seg.intact)},
                )
            for name, value in counters.items():
                totals[name] += value
            recovered += got
        sent += len(seg.intact)
        recrc += seg.recrc
        damaged += seg.damaged
        garbage_items += seg.garbage
        done += seg.recrc + seg.damaged
        index += 1
    seconds = time.perf_counter() - start
    return {
        "inputs": done,
        "inputs_what": "mutated frames",
        "recrc_frames": recrc,
        "damaged_frames": damaged,
        "garbage_items": garbage_items,
        "segments": index,
        "intact_sent": sent,
        "intact_recovered": recovered,
        "decoder_counters": totals,
        "seconds": round(seconds, 2),
        "inputs_per_s": round(done / seconds) if seconds else None,
        "slowest_input_ms": round(deadline.slowest_s * 1e3, 2),
        **findings.as_dict(),
    }


def replay(data: bytes, meta: dict[str, Any]) -> str:
    """Run a saved stream again with its reads; its intact frames are checked when the seed made it."""
    intact: dict[int, fp.Message] = {}
    if "segment" in meta:
        seg = build_segment(
            input_rng(meta["seed"], TARGET, meta["segment"]), Pool(meta["seed"]), meta["frames"]
        )
        intact = seg.intact if seg.stream == data else {}
    recovered, _ = check_stream(data, meta["cuts"], intact)
    return f"no escape; intact frames recovered {recovered}/{len(intact)}"
