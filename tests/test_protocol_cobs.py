"""COBS: published examples, round trips, the canonical form, the size bound and every decode error."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import cobs
from firmware_protocol.errors import CobsError

# the examples of Cheshire and Baker's paper as listed on Wikipedia's COBS page
EXAMPLES = [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255)) + b"\x01"),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
    (bytes(range(2, 256)) + b"\x00", b"\xff" + bytes(range(2, 256)) + b"\x01\x01"),
    (bytes(range(3, 256)) + b"\x00\x01", b"\xfe" + bytes(range(3, 256)) + b"\x02\x01"),
    (b"", b"\x01"),
]


@pytest.mark.parametrize(("data", "encoded"), EXAMPLES)
def test_published_examples(data: bytes, encoded: bytes) -> None:
    assert cobs.encode(data) == encoded
    assert cobs.decode(encoded) == data


def test_decoder_accepts_the_variant_without_a_final_01_after_ff() -> None:
    assert cobs.decode(b"\xff" + bytes(range(1, 255))) == bytes(range(1, 255))


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=1200) | st.lists(st.sampled_from([0, 1, 255]), max_size=800).map(bytes))
def test_round_trip_no_zero_and_size_bound(data: bytes) -> None:
    enc = cobs.encode(data)
    assert b"\x00" not in enc
    assert len(enc) <= cobs.max_encoded_len(len(data))
    assert cobs.decode(enc) == data


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=600).map(lambda b: b.replace(b"\x00", b"\x07")))
def test_decode_of_arbitrary_zero_free_bytes_returns_or_raises_cobs_error(data: bytes) -> None:
    try:
        out = cobs.decode(data)
    except CobsError:
        return
    assert cobs.decode(cobs.encode(out)) == out


@pytest.mark.parametrize(
    "bad", [b"", b"\x00", b"\x02\x00", b"\x03\x01", b"\x05\x01\x02\x03", b"\x02\x01\x04\x01"]
)
def test_malformed_frames_raise_cobs_error(bad: bytes) -> None:
    with pytest.raises(CobsError):
        cobs.decode(bad)
