"""Raw frames (C6.8, C4.7): RAW_REQUEST answered by RAW_CHUNKs that cover the sensor once, in
order, or refused when the device declares no RAW_FRAMES."""

from __future__ import annotations

import itertools
import time

from firmware_protocol import Features, MessageType, NakCode
from firmware_protocol.clauses import HOST_RETRIES, RAW_CAPTURE_FRAME_ID
from runtime.conformance.cpv.base import SuiteBase
from runtime.conformance.cpv.frames import _seq_gap


class RawFrameChecks(SuiteBase):
    """The raw frames phase of ``CpvConformance``."""

    # -- phase: raw frames (C6.8, C4.7) ---------------------------------------

    def _raw(self) -> None:
        s, caps = self.s, self.ctx.caps
        assert caps is not None
        if not caps["features"] & Features.RAW_FRAMES:
            ex = s.command(MessageType.RAW_REQUEST)
            self._expect_nak("RAW_REQUEST without RAW_FRAMES", ("C6.8",), ex, NakCode.UNKNOWN_TYPE)
            self.not_testable("raw frames", ("C4.7",), "the device declares no RAW_FRAMES feature")
            return
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields())
        if not self._expect_ack("CONFIGURE for raw frames", ("C6.4",), ex):
            return
        w, h = caps["sensor_width"], caps["sensor_height"]
        row_bytes = -(-w // 8)
        for _ in range(1 + HOST_RETRIES):
            before, errors_before = len(s.rx), len(s.errors)
            sent = s.send(MessageType.RAW_REQUEST)

            def complete(before: int = before) -> bool:
                rows = sum(r.msg["rows"] for r in s.rx[before:] if r.msg.type is MessageType.RAW_CHUNK)
                return rows >= h

            end = time.monotonic() + 2.0
            while not complete() and time.monotonic() < end:
                if any(
                    r.msg.type is MessageType.NAK and r.msg["offending_seq"] == sent.seq
                    for r in s.rx[before:]
                ):
                    break
                s.pump(0.02)
            s.drain(0.01)
            # A chunk lost on the link is C3.3's (and C2.2's) finding: ask again rather than fail
            # C4.7.  Lost shows as a seq gap, or, for the last chunk, which no frame follows within
            # the window, as a frame the decoder had to throw away.
            window = s.rx[before:]
            damaged = len(s.errors) > errors_before
            if not damaged and not any(_seq_gap(a.msg, b.msg) for a, b in itertools.pairwise(window)):
                break
        chunks = [r.msg for r in s.rx[before:] if r.msg.type is MessageType.RAW_CHUNK]
        problems = []
        if not chunks:
            problems.append("no RAW_CHUNK")
        else:
            if len({c["frame_id"] for c in chunks}) != 1:
                problems.append("chunks of several frame ids")
            elif caps["protocol_minor"] >= 1:  # captured in CONFIGURED: not a streamed frame (1.1)
                fid = chunks[0]["frame_id"]
                self.check(
                    "raw capture in CONFIGURED is not a streamed frame",
                    ("C6.8",),
                    fid == RAW_CAPTURE_FRAME_ID,
                    f"frame_id {fid:#x}",
                    f"frame_id {fid:#x} in CONFIGURED, expected {RAW_CAPTURE_FRAME_ID:#x}",
                )
            covered: list[int] = []
            for c in chunks:
                covered.extend(range(c["first_row"], c["first_row"] + c["rows"]))
                if c["width_px"] != w:
                    problems.append(f"width_px {c['width_px']}")
                if len(c["data"]) != c["rows"] * row_bytes:
                    problems.append(f"data_len {len(c['data'])} for {c['rows']} rows")
                pad = w % 8
                if pad:
                    mask = 0xFF & ~((1 << pad) - 1)
                    if any(c["data"][i] & mask for i in range(row_bytes - 1, len(c["data"]), row_bytes)):
                        problems.append("padding bits set")
            if covered != list(range(h)):
                problems.append(f"rows covered {len(covered)} (of {h}), not 0..{h - 1} once in order")
        self.check(
            "RAW_REQUEST answered by RAW_CHUNKs",
            ("C4.7", "C6.8"),
            not problems,
            f"{len(chunks)} chunks, {sum(c['rows'] for c in chunks)} rows",
            "; ".join(dict.fromkeys(problems)),
        )
