"""The schema-driven codec: round trips, every error path and its NAK code, versioning, the CRC's strength."""

from __future__ import annotations

import random
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import firmware_protocol as fp
from firmware_protocol import cobs
from firmware_protocol.mask_update import mask_update_fields, mask_update_wedge
from firmware_protocol.schema import MESSAGES, Field, MessageSpec
from firmware_protocol.vectors import vectors


def _field_values(f: Field) -> st.SearchStrategy:
    if f.is_text:
        return st.text(
            st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), max_size=16
        ).filter(lambda s: len(s.encode()) <= f.size)
    if f.code == "f":
        return st.floats(width=32, allow_nan=False)
    return st.integers(0, (1 << (8 * f.size)) - 1)


def messages_of(spec: MessageSpec) -> st.SearchStrategy[fp.Message]:
    """Any valid message of one type, drawn from its schema."""
    fields = {f.name: _field_values(f) for f in spec.fields}
    if spec.group:
        item = st.fixed_dictionaries({f.name: _field_values(f) for f in spec.group.fields})
        fields[spec.group.name] = st.lists(item, max_size=spec.group.max_count)
    if spec.blob:
        fields[spec.blob.name] = st.binary(max_size=spec.max_blob_bytes)
    return st.builds(
        lambda seq, t, kw: fp.message(spec.type, seq=seq, device_time_us=t, **kw),
        st.integers(0, 0xFFFF),
        st.integers(0, 2**64 - 1),
        st.fixed_dictionaries(fields),
    )


any_message = st.sampled_from(MESSAGES).flatmap(messages_of)


@settings(max_examples=400, deadline=None)
@given(any_message)
def test_every_message_round_trips_through_the_wire(msg: fp.Message) -> None:
    wire = fp.encode(msg)
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]
    assert len(wire) <= fp.MAX_ENCODED_BYTES + 1
    assert fp.decode_frame(wire[:-1]) == msg


def test_named_vectors_round_trip_and_cover_every_type() -> None:
    seen = set()
    for name, msg in vectors():
        assert fp.decode_frame(fp.encode(msg)[:-1]) == msg, name
        seen.add(msg.type)
    assert seen == set(fp.MessageType)


def test_largest_frames_fit_the_stated_maximum() -> None:
    raw = fp.message("RAW_CHUNK", frame_id=1, first_row=0, rows=15, width_px=128, data=b"\x01" * 245)
    frame = fp.encode_frame(raw)
    assert len(frame) == fp.MAX_FRAME_BYTES
    assert len(fp.encode(raw)) <= fp.MAX_ENCODED_BYTES + 1
    with pytest.raises(fp.FieldValueError):
        fp.message("RAW_CHUNK", frame_id=1, first_row=0, rows=15, width_px=128, data=b"\x01" * 246)


def test_f32_fields_are_rounded_on_construction_so_decoded_equals_built() -> None:
    m = fp.message("TIME_PING", host_time_us=5)
    mask = mask_update_fields(0, 3, (0.1, 0.0), (0, 1, 0.1), (1, 0, -0.3), 1)
    u = fp.message("MASK_UPDATE", **mask)
    assert u["epipole_u"] == struct.unpack("<f", struct.pack("<f", 0.1))[0] != 0.1
    assert fp.decode_frame(fp.encode(u)[:-1]) == u and fp.decode_frame(fp.encode(m)[:-1]) == m
    with pytest.raises(fp.FieldValueError, match="binary32"):
        fp.message("MASK_UPDATE", **{**mask, "epipole_u": 1e39})


def test_mask_update_fields_are_the_schemas_and_decode_back_to_the_wedge() -> None:
    wedge = ((-512.0, 64.0), (0.5, 0.25, 240.0), (-0.5, 0.75, -304.0), 3)
    fields = mask_update_fields(2, 17, *wedge)
    assert list(fields) == [f.name for f in fp.spec_for("MASK_UPDATE").fields]
    decoded = fp.decode_frame(fp.encode(fp.message("MASK_UPDATE", **fields))[:-1])
    assert (decoded["window"], decoded["applies_from_frame"]) == (2, 17)
    assert mask_update_wedge(decoded) == wedge  # every value is exact in binary32


@pytest.mark.parametrize(
    ("kind", "fields", "match"),
    [
        ("START", {"x": 1}, "unknown fields"),
        ("TIME_PING", {}, "missing fields"),
        ("TIME_PING", {"host_time_us": -1}, "outside u64"),
        ("TIME_PING", {"host_time_us": 1.5}, "expected int"),
        ("REACQUIRE", {"window": 256}, "outside u8"),
        ("REACQUIRE", {"window": True}, "expected int"),
        ("NOPE", {}, "no message type"),
    ],
)
def test_message_refuses_fields_that_do_not_fit(kind: str, fields: dict, match: str) -> None:
    with pytest.raises(fp.FieldValueError, match=match):
        fp.message(kind, **fields)


def test_text_fields_are_checked_and_stripped() -> None:
    caps = dict(vectors())["capabilities"]
    too_long = dict(caps.fields) | {"firmware_name": "x" * 17}
    with pytest.raises(fp.FieldValueError, match="16 UTF-8 bytes"):
        fp.message("CAPABILITIES", **too_long)
    hand_built = fp.Message(fp.MessageType.CAPABILITIES, too_long)
    with pytest.raises(fp.FieldValueError):
        fp.encode(hand_built)
    assert fp.decode_frame(fp.encode(caps)[:-1])["firmware_name"] == "cpv-fw"


def test_group_count_over_the_maximum_is_refused_both_ways() -> None:
    w = dict(x0=0, y0=0, x1=1, y1=1)
    with pytest.raises(fp.FieldValueError, match="at most 4"):
        fp.message(
            "CONFIGURE", threshold=1, frame_rate_hz=1, self_window_mode=0, dilation_px=0, windows=[w] * 5
        )


def _frame(version: int, type_id: int, payload: bytes, seq: int = 7) -> bytes:
    body = struct.pack("<BBHQ", version, type_id, seq, 99) + payload
    return cobs.encode(body + struct.pack("<I", zlib.crc32(body)))


def test_decode_errors_carry_their_nak_code_and_the_header_hint() -> None:
    ping = struct.pack("<Q", 5)
    cases = [
        (_frame(0x20, 0x05, ping), fp.VersionError, fp.NakCode.UNSUPPORTED_VERSION),
        (_frame(0x10, 0x3E, ping), fp.UnknownTypeError, fp.NakCode.UNKNOWN_TYPE),
        (_frame(0x10, 0x05, ping[:-1]), fp.LengthError, fp.NakCode.BAD_LENGTH),
        (_frame(0x10, 0x05, ping + b"\x00"), fp.LengthError, fp.NakCode.BAD_LENGTH),
        (_frame(0x10, 0x41, b""), fp.LengthError, fp.NakCode.BAD_LENGTH),
    ]
    for data, error, code in cases:
        with pytest.raises(error) as info:
            fp.decode_frame(data)
        assert info.value.code == code and info.value.seq == 7
    bad = bytearray(cobs.decode(_frame(0x10, 0x05, ping)))
    bad[-1] ^= 0x80
    with pytest.raises(fp.CrcError) as crc:
        fp.decode_frame(cobs.encode(bytes(bad)))
    assert crc.value.code == fp.NakCode.BAD_CRC and crc.value.seq == 7 and crc.value.type_id == 0x05
    with pytest.raises(fp.TruncatedError) as short:
        fp.decode_frame(cobs.encode(b"\x10\x05"))
    assert short.value.code == fp.NakCode.BAD_LENGTH and short.value.seq is None
    with pytest.raises(fp.CobsError) as broken:
        fp.decode_frame(b"\x09\x01")
    assert broken.value.code == fp.NakCode.BAD_CRC
    with pytest.raises(fp.OversizedError):
        fp.decode_frame(b"\x01" * (fp.MAX_ENCODED_BYTES + 1))
    with pytest.raises(fp.OversizedError):
        fp.decode_frame(cobs.encode(b"\x01" * (fp.MAX_FRAME_BYTES + 1)))


def test_a_newer_minor_version_is_read_and_its_extra_bytes_ignored() -> None:
    ping = struct.pack("<Q", 5)
    msg = fp.decode_frame(_frame(0x13, 0x05, ping + b"new fields"))
    assert msg.version == (1, 3) and dict(msg.fields) == {"host_time_us": 5}
    feature = dict(vectors())["feature_frame_four_windows"]
    raw = cobs.decode(fp.encode(feature)[:-1])
    body = b"\x1f" + raw[1:-4] + b"\xff\xff"
    newer = fp.decode_frame(cobs.encode(body + struct.pack("<I", zlib.crc32(body))))
    assert newer.fields == feature.fields and newer.version == (1, 15)


def test_crc_is_zlib_crc32_and_matches_a_bitwise_reference() -> None:
    def bitwise(data: bytes) -> int:
        crc = 0xFFFFFFFF
        for byte in data:
            crc ^= byte
            for _ in range(8):
                crc = (crc >> 1) ^ (0xEDB88320 & -(crc & 1))
        return crc ^ 0xFFFFFFFF

    assert fp.crc32(b"123456789") == bitwise(b"123456789") == 0xCBF43926
    rng = random.Random(3)
    for _ in range(50):
        data = rng.randbytes(rng.randrange(300))
        assert fp.crc32(data) == bitwise(data)


def _max_frame() -> bytes:
    rng = random.Random(11)
    msg = fp.message("RAW_CHUNK", frame_id=9, first_row=0, rows=15, width_px=128, data=rng.randbytes(245))
    frame = fp.encode_frame(msg)
    assert len(frame) == fp.MAX_FRAME_BYTES
    return frame


def test_sampled_1_to_4_bit_errors_in_a_maximum_frame_are_all_detected() -> None:
    frame = _max_frame()
    bits = 8 * len(frame)
    rng = random.Random(5)
    patterns = [(i,) for i in range(bits)] + [
        tuple(rng.sample(range(bits), k)) for k in (2, 3, 4) for _ in range(2000)
    ]
    for flips in patterns:
        bad = bytearray(frame)
        for b in flips:
            bad[b // 8] ^= 1 << (b % 8)
        with pytest.raises(fp.CrcError):
            fp.parse_frame(bytes(bad))


def test_hamming_distance_is_at_least_5_at_the_maximum_frame_length_exhaustively() -> None:
    """Every error of 1 to 4 bits anywhere in a 272-byte frame changes the CRC check.

    The CRC is affine, so an error pattern e over the covered bytes and the
    CRC field is undetected iff crc(e_data) ^ crc(0) == e_crc.  Give each of
    the 2176 bit positions its syndrome (crc(e_i) ^ crc(0) for a covered bit,
    the bit itself for a CRC bit): 1- and 2-bit errors are all detected iff
    the syndromes are non-zero and distinct, 3- and 4-bit errors iff no XOR
    of two syndromes equals a third or another pair's XOR.  This checks, for
    our length, the HD = 5 figure SPEC.md cites.
    """
    n = fp.MAX_FRAME_BYTES - 4
    zero = zlib.crc32(bytes(n))
    syndromes = []
    for i in range(8 * n):
        e = bytearray(n)
        e[i // 8] = 1 << (i % 8)
        syndromes.append(zlib.crc32(bytes(e)) ^ zero)
    syndromes += [1 << j for j in range(32)]
    s = np.array(syndromes, dtype=np.uint32)
    assert np.all(s != 0) and np.unique(s).size == s.size  # every 1- and 2-bit error
    i, j = np.triu_indices(s.size, k=1)
    pairs = s[i] ^ s[j]
    assert not np.isin(pairs, s).any()  # every 3-bit error
    assert np.unique(pairs).size == pairs.size  # every 4-bit error


def test_sender_numbers_and_stamps_its_messages() -> None:
    clock = iter([10, 20, 30])
    sender = fp.Sender(lambda: next(clock), first_seq=0xFFFF)
    a = sender.message("START")
    b = fp.decode_frame(sender.encode("STOP")[:-1])
    assert (a.seq, a.device_time_us, b.seq, b.device_time_us) == (0xFFFF, 10, 0, 20)


def test_check_values_flags_enums_out_of_range_and_non_finite_floats() -> None:
    conf = fp.message(
        "CONFIGURE", threshold=1, frame_rate_hz=1, self_window_mode=3, dilation_px=0, windows=[]
    )
    assert any("self_window_mode" in p for p in fp.check_values(conf))
    ok = dict(vectors())["mask_update"]
    assert fp.check_values(ok) == []
    nan = fp.message("MASK_UPDATE", **(dict(ok.fields) | {"line1_c": float("nan")}))
    assert any("line1_c" in p for p in fp.check_values(nan))


def test_a_frame_of_an_older_minor_version_carries_only_its_fields() -> None:
    """C5.2/C5.3: a 1.0 STATUS (21 bytes) decodes to its 1.0 fields; a 1.1 one needs its counters."""
    old = dict(vectors())["status_v1_0"]
    assert old.version == (1, 0) and len(fp.encode_frame(old)) == 16 + 21
    decoded = fp.decode_frame(fp.encode(old)[:-1])
    assert decoded == old and "rx_bad_state" not in decoded.fields
    new = dict(vectors())["status_streaming"]
    assert len(fp.encode_frame(new)) == 16 + 21 + 24 and new["rx_bad_state"] == 8
    body = b"\x11" + fp.encode_frame(old)[1:-4]  # the 1.0 payload in a 1.1 frame
    with pytest.raises(fp.LengthError):
        fp.decode_frame(cobs.encode(body + struct.pack("<I", zlib.crc32(body))))
    with pytest.raises(fp.FieldValueError, match="unknown fields"):
        fp.message("STATUS", version=(1, 0), **new.fields)


def test_capabilities_names_the_hello_it_answers() -> None:
    caps = dict(vectors())["capabilities"]
    assert caps["hello_seq"] == 0 and caps.version == fp.PROTOCOL_VERSION == (1, 1)
    assert "hello_seq" not in dict(vectors())["capabilities_v1_0"].fields


def test_an_oversized_frame_is_oversized_whatever_its_cobs() -> None:
    """SPEC.md §8: the encoded size is checked first, as a bounded receiver must (C1.5)."""
    wire = b"\x02\x01" * 150 + b"\x09"  # its last code runs past the end
    with pytest.raises(fp.CobsError):
        cobs.decode(wire)
    with pytest.raises(fp.OversizedError):
        fp.decode_frame(wire)
    decoder = fp.StreamDecoder()
    decoder.feed(wire + b"\x00")
    assert decoder.counters["oversized"] == 1 and decoder.counters["cobs_errors"] == 0


def test_a_caller_written_for_1_0_still_builds_1_0_messages() -> None:
    """message() infers the version from the fields given: code that predates 1.1 keeps working."""
    old = dict(vectors())["capabilities_v1_0"]
    built = fp.message("CAPABILITIES", seq=0, device_time_us=old.device_time_us, **old.fields)
    assert built == old and fp.encode_frame(built)[0] == 0x10
    assert fp.message("START").version == fp.PROTOCOL_VERSION  # no appended fields: the newest
    with pytest.raises(fp.FieldValueError, match=r"missing fields \['rx_busy'\]"):
        fields = dict(dict(vectors())["status_streaming"].fields)
        del fields["rx_busy"]
        fp.message("STATUS", **fields)
