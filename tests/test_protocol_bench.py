"""The protocol benchmark runs end to end on a tiny size; its figures are never asserted."""

from __future__ import annotations

from benchmarks import protocol_codec


def test_protocol_benchmark_produces_its_table() -> None:
    r = protocol_codec.run(frames=20)
    assert set(r["codec"]) == {"encode", "decode_frame", "StreamDecoder.feed"}
    assert "CPU at 1 kHz" in protocol_codec.table(r)
