"""The stream decoder survives anything: splits, garbage, damage, mutated frames with valid CRCs, floods."""

from __future__ import annotations

import random
import struct
import time
import zlib

from hypothesis import given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol import cobs
from firmware_protocol.vectors import vectors

GOOD = [m for _, m in vectors()]
WIRE = [fp.encode(m) for m in GOOD]


def _recrc(body: bytes) -> bytes:
    return cobs.encode(body + struct.pack("<I", zlib.crc32(body))) + b"\x00"


def mutated(rng: random.Random) -> bytes:
    """One frame (with its delimiter) that is damaged, or intact but mutated and re-CRCed."""
    raw = bytearray(cobs.decode(rng.choice(WIRE)[:-1]))
    body = raw[:-4]
    kind = rng.randrange(9)
    if kind == 0:  # any type id, including unknown ones
        body[1] = rng.randrange(256)
    elif kind == 1:  # any version
        body[0] = rng.randrange(256)
    elif kind == 2:  # payload cut or extended
        body = (
            body[: rng.randrange(len(body) + 1)]
            if rng.random() < 0.5
            else body + rng.randbytes(rng.randrange(40))
        )
    elif kind == 3:  # random payload bytes (counts, lengths, values)
        for _ in range(rng.randrange(1, 6)):
            if len(body) > 12:
                body[rng.randrange(12, len(body))] = rng.randrange(256)
    elif kind == 4:  # a flipped bit, CRC not fixed: damage
        raw[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        return cobs.encode(bytes(raw)) + b"\x00"
    elif kind == 5:  # garbage with a delimiter
        return rng.randbytes(rng.randrange(1, 400)) + b"\x00"
    elif kind == 6:  # a frame cut short, then a delimiter
        wire = rng.choice(WIRE)
        return wire[: rng.randrange(len(wire))] + b"\x00"
    elif kind == 7:  # a long run without zeros (an oversized frame)
        return bytes(rng.randrange(1, 256) for _ in range(rng.randrange(275, 900))) + b"\x00"
    else:  # a whole random header and payload, valid CRC
        body = bytearray(rng.randbytes(rng.randrange(0, 300)))
    return _recrc(bytes(body))


def _is_subsequence(needles: list[fp.Message], hay: list[fp.Message]) -> bool:
    it = iter(hay)
    return all(any(n == h for h in it) for n in needles)


def _feed_in_chunks(dec: fp.StreamDecoder, stream: bytes, cuts: list[int]) -> list[fp.Message]:
    out: list[fp.Message] = []
    prev = 0
    for cut in [*sorted(c % (len(stream) + 1) for c in cuts), len(stream)]:
        out += dec.feed(stream[prev:cut])
        assert dec.buffered <= fp.MAX_ENCODED_BYTES
        prev = cut
    return out


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, len(WIRE) - 1), min_size=1, max_size=30), st.lists(st.integers(0, 10**6)))
def test_any_split_of_a_clean_stream_yields_every_message(picks: list[int], cuts: list[int]) -> None:
    stream = b"".join(WIRE[i] for i in picks)
    dec = fp.StreamDecoder()
    assert _feed_in_chunks(dec, stream, cuts) == [GOOD[i] for i in picks]
    c = dec.counters
    assert c["frames"] == len(picks) and c["bytes"] == len(stream) and c["discarded_bytes"] == 0


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.one_of(st.integers(0, len(WIRE) - 1), st.integers(0, 2**32).map(lambda s: -1 - s)), max_size=40
    ),
    st.lists(st.integers(0, 10**6), max_size=20),
    st.binary(max_size=300),
)
def test_mutated_streams_never_raise_stay_bounded_and_recover_every_intact_frame(
    items: list[int], cuts: list[int], tail: bytes
) -> None:
    parts, intact = [], []
    for item in items:
        if item >= 0:
            parts.append(WIRE[item])
            intact.append(GOOD[item])
        else:
            parts.append(mutated(random.Random(item)))
    stream = b"".join(parts) + tail  # a tail without a delimiter may swallow nothing before it
    dec = fp.StreamDecoder()
    got = _feed_in_chunks(dec, stream, cuts)
    assert _is_subsequence(intact, got)
    assert dec.counters["frames"] == len(got)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=3000), st.lists(st.integers(0, 10**6), max_size=10))
def test_random_bytes_never_raise(data: bytes, cuts: list[int]) -> None:
    dec = fp.StreamDecoder()
    _feed_in_chunks(dec, data, cuts)
    assert dec.counters["bytes"] == len(data)


def test_garbage_then_frame_is_recovered_and_counted_as_a_resync() -> None:
    dec = fp.StreamDecoder()
    got = dec.feed(b"\x03\x01" + b"\x00" + WIRE[0] + b"\x00\x00" + WIRE[1])
    assert got == GOOD[:2]
    assert dec.counters["cobs_errors"] == 1 and dec.counters["resyncs"] == 1


def test_oversized_frame_is_discarded_up_to_its_delimiter_however_it_arrives() -> None:
    for chunk in (1, 7, 100, 10_000):
        dec = fp.StreamDecoder()
        stream = b"\x01" * 5000 + b"\x00" + WIRE[2]
        got = []
        for i in range(0, len(stream), chunk):
            got += dec.feed(stream[i : i + chunk])
            assert dec.buffered <= fp.MAX_ENCODED_BYTES
        assert got == [GOOD[2]]
        assert dec.counters["oversized"] == 1 and dec.counters["discarded_bytes"] == 5000


def test_feed_events_reports_each_error_with_its_nak_code_in_order() -> None:
    dec = fp.StreamDecoder()
    unknown = _recrc(b"\x10\x3f\x05\x00" + bytes(8))
    events = dec.feed_events(WIRE[0] + unknown + b"\x02\x01\x00" + WIRE[1])
    assert [type(e).__name__ for e in events] == ["Message", "UnknownTypeError", "TruncatedError", "Message"]
    assert events[1].code == fp.NakCode.UNKNOWN_TYPE and events[1].seq == 5
    c = dec.counters
    assert (c["unknown_type"], c["truncated"], c["frames"]) == (1, 1, 2)


def test_reset_drops_the_partial_frame_and_zeroes_counters() -> None:
    dec = fp.StreamDecoder()
    dec.feed(WIRE[3][:5])
    dec.reset()
    assert dec.buffered == 0 and set(dec.counters.values()) == {0}
    assert dec.feed(WIRE[3]) == [GOOD[3]]


def test_long_seeded_fuzz_20k_mutated_frames() -> None:
    rng = random.Random(2024)
    parts, intact = [], []
    for _ in range(20_000):
        if rng.random() < 0.3:
            i = rng.randrange(len(WIRE))
            parts.append(WIRE[i])
            intact.append(GOOD[i])
        else:
            parts.append(mutated(rng))
    stream = b"".join(parts)
    dec = fp.StreamDecoder()
    got: list[fp.Message] = []
    start = time.perf_counter()
    i = 0
    while i < len(stream):
        n = rng.choice((1, 13, 64, 512, 4096))
        got += dec.feed(stream[i : i + n])
        assert dec.buffered <= fp.MAX_ENCODED_BYTES
        i += n
    elapsed = time.perf_counter() - start
    assert _is_subsequence(intact, got)
    c = dec.counters
    assert c["bytes"] == len(stream) and c["frames"] == len(got)
    for name in (
        "crc_errors",
        "cobs_errors",
        "oversized",
        "truncated",
        "unknown_type",
        "bad_length",
        "bad_version",
    ):
        assert c[name] > 0, name  # the fuzzer reached every error path
    assert elapsed < 30  # a hang guard, not a benchmark
