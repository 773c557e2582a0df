"""Wire-protocol codec throughput against the link: FEATURE_FRAME with 4 windows, encode and decode.

Measures, on this machine, the pure-Python codec (``firmware_protocol``):
``encode`` (schema pack + CRC + COBS), ``decode_frame`` (COBS + CRC +
unpack) and ``StreamDecoder.feed`` on a long stream (what a driver's reader
thread does), as frames/s, wire MB/s and CPU us per frame, beside the link's
physical rate (full-speed USB CDC, about 1 MB/s of payload) and what one
frame costs at 1 kHz.  Moments are realistic (a 300-pixel disc), so COBS
sees the many zero bytes of u64 fields.  Benchmarks are not tests: nothing
here asserts a time.
"""

from __future__ import annotations

import timeit
from collections.abc import Callable

import firmware_protocol as fp

LINK_BYTES_PER_S = 1.0e6  # full-speed USB CDC, usable payload rate (12 Mbit/s raw)
RATE_HZ = 1000.0


def _frame() -> fp.Message:
    disc = dict(m00=316, m10=20224, m01=18960, m20=1300000, m11=1138000, m02=1142000)
    windows = [
        dict(disc, flags=4, f_max_u=70 + i, f_max_v=52, f_min_u=58, f_min_v=69 + i)
        for i in range(fp.MAX_WINDOWS)
    ]
    return fp.message(
        "FEATURE_FRAME",
        seq=1234,
        device_time_us=987_654_321,
        frame_id=4321,
        exposure_time_us=987_654_000,
        windows=windows,
    )


def _per_call_s(fn: Callable[[], object], number: int) -> float:
    """Best of five passes, seconds per call."""
    return min(timeit.repeat(fn, number=number, repeat=5)) / number


def run(frames: int = 2000) -> dict[str, object]:
    msg = _frame()
    wire = fp.encode(msg)
    body = wire[:-1]
    stream = wire * frames
    chunk = 4096  # a typical read() from a CDC port

    def feed_stream() -> None:
        dec = fp.StreamDecoder()
        for i in range(0, len(stream), chunk):
            dec.feed(stream[i : i + chunk])

    timings = {
        "encode": _per_call_s(lambda: fp.encode(msg), frames),
        "decode_frame": _per_call_s(lambda: fp.decode_frame(body), frames),
        "StreamDecoder.feed": _per_call_s(feed_stream, 1) / frames,
    }
    rows = {}
    for name, s in timings.items():
        rows[name] = {
            "us_per_frame": round(s * 1e6, 2),
            "frames_per_s": round(1 / s),
            "wire_MB_per_s": round(len(wire) / s / 1e6, 2),
            "cpu_share_at_1kHz_percent": round(100 * s * RATE_HZ, 2),
        }
    return {
        "message": "FEATURE_FRAME, 4 windows",
        "wire_bytes": len(wire),
        "link_MB_per_s": LINK_BYTES_PER_S / 1e6,
        "link_frames_per_s": round(LINK_BYTES_PER_S / len(wire)),
        "link_MB_per_s_at_1kHz": round(len(wire) * RATE_HZ / 1e6, 3),
        "codec": rows,
        "frames": frames,
    }


def table(r: dict) -> str:
    rows = [
        f"wire protocol codec, {r['message']}: {r['wire_bytes']} bytes on the wire",
        f"  link (full-speed USB CDC) {r['link_MB_per_s']:.1f} MB/s = {r['link_frames_per_s']} frames/s;"
        f" 1 kHz needs {r['link_MB_per_s_at_1kHz']:.3f} MB/s",
        f"  {'':<22} {'us/frame':>9} {'frames/s':>10} {'MB/s':>7} {'x link':>7} {'CPU at 1 kHz':>13}",
    ]
    for name, c in r["codec"].items():
        ratio = c["wire_MB_per_s"] / r["link_MB_per_s"]
        rows.append(
            f"  {name:<22} {c['us_per_frame']:9.1f} {c['frames_per_s']:10d} {c['wire_MB_per_s']:7.2f}"
            f" {ratio:7.1f} {c['cpu_share_at_1kHz_percent']:12.1f}%"
        )
    return "\n".join(rows)


if __name__ == "__main__":
    print(table(run()))
