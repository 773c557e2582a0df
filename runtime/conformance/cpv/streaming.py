"""Streaming and its timing: START's first frame (C7.5, C6.5), and judged on the record the frame
rate and jitter (C7.4), the frames the device dropped (C7.9) and the STATUS heartbeat (C7.6)."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence

from firmware_protocol import MessageType
from firmware_protocol.clauses import (
    FIRST_FRAME_S,
    FRAME_RATE_TOLERANCE,
    STATUS_PERIOD_IDLE_S,
    STATUS_PERIOD_STREAMING_S,
)
from runtime.conformance.cpv.base import SuiteBase
from runtime.conformance.cpv.frames import _seq_gap
from runtime.conformance.cpv.session import SuiteAbort, _Exchange, _Rx

#: suite policy, not a SPEC.md number: at its declared max_frame_rate_hz a device must get at least
#: this fraction of its captured frames to the host.  C7.9 lets a device drop frames its link cannot
#: carry, but a board that declares a rate its own link cannot carry does not stream at that rate.
MIN_DELIVERED_FRACTION = 0.90

# ---------------------------------------------------------------- statistics helpers


def _pct(values: Sequence[float], q: float) -> float:
    """The ``q`` quantile of ``values`` (not empty), nearest rank."""
    s = sorted(values)
    k = min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))
    return s[k]


class StreamingChecks(SuiteBase):
    """The streaming phase of ``CpvConformance`` and the stream's checks judged on the whole record."""

    # -- phase: streaming (C6.5, C7.5; record for C7.4, C9.x) ----------------

    def _start(self, label: str) -> tuple[_Exchange, int]:
        ex = self.s.command(MessageType.START, label)
        if ex.answer is None or ex.answer.msg.type is not MessageType.ACK:
            self._expect_ack(label, ("C6.5",), ex)
            raise SuiteAbort(f"{label}: the device does not ACK START in CONFIGURED")
        return ex, self.s.rx.index(ex.answer)

    def _frames_after(self, index: int, n: int, timeout: float) -> list[_Rx]:
        """Wait until ``n`` FEATURE_FRAMEs were recorded after rx index ``index`` (or ``timeout``)."""
        s = self.s
        end = time.monotonic() + timeout
        while True:
            got = [r for r in s.rx[index + 1 :] if r.msg.type is MessageType.FEATURE_FRAME]
            if len(got) >= n or time.monotonic() >= end:
                return got
            s.pump(0.01)

    def _period_s(self) -> float:
        return 1.0 / max(self.ctx.rate_hz, 1)

    def _stream(self) -> None:
        s, ctx = self.s, self.ctx
        ex, ack_i = self._start("START in CONFIGURED")
        self._first_frame_check(ex, ack_i, "first FEATURE_FRAME after START")
        start_i = ack_i
        # The clean window: only pings, every 20 ms, for the clock fit (C9).
        end = time.monotonic() + self.duration_s
        next_ping = time.monotonic()
        while (now := time.monotonic()) < end:
            if now >= next_ping:
                s.ping()
                next_ping += 0.02
            s.pump(min(end - now, next_ping - now, 0.01))
        ctx.clean_window = (start_i, len(s.rx))

    def _first_frame_check(self, ex: _Exchange, ack_i: int, name: str) -> None:
        limit_s = max(FIRST_FRAME_S, 3 * self._period_s())
        if ex.attempts > 1:
            # START was resent (its ACK was lost on the link): the stream began at the first attempt.
            ack_i = ex.start - 1
        frames = self._frames_after(ack_i, 1, limit_s + 0.5)
        if not frames:
            self.check(
                name, ("C7.5",), False, "no FEATURE_FRAME", f"no FEATURE_FRAME within {limit_s + 0.5:g} s"
            )
            raise SuiteAbort("the device does not stream after START")
        first = frames[0]
        assert ex.answer is not None
        if ex.attempts > 1:
            # The ACK received answers a resend: the first attempt's ACK, the one to time from, was lost.
            self.not_run(name, ("C7.5",), f"START was sent {ex.attempts} times: its first ACK was lost")
        else:
            dt = first.msg.device_time_us - ex.answer.msg.device_time_us
            self.check(
                name,
                ("C7.5",),
                dt <= limit_s * 1e6,
                f"{dt / 1e3:.2f} ms after the ACK (device clock; limit {limit_s * 1e3:.3g} ms)",
                f"first frame {dt / 1e3:.2f} ms after START's ACK",
                {"first_frame_ms": dt / 1e3},
            )
        fid = first.msg["frame_id"]
        # Frame 0 may have been lost on the link (a seq gap before the first frame received): then
        # the first frame id received must account for exactly the frames lost.
        upto = self.s.rx[max(ack_i, 0) : self.s.rx.index(first) + 1]
        lost = sum(_seq_gap(a.msg, b.msg) for a, b in itertools.pairwise(upto))
        if fid != 0 and 0 < fid <= lost:
            self.check(name + ": frame ids from 0", ("C6.5",), True, f"first frame_id {fid}, {lost} lost")
            return
        # Frames the device captured but dropped (C7.9) also leave a first id above 0: at most one per
        # period between START's reception and that frame's exposure.  Both lie between the host
        # sending START (its first attempt) and receiving the frame, so the host clock bounds them
        # however late the device sent its ACK (a device busy elsewhere, a simulator on a loaded host).
        captured = (first.host_us - ex.first_us) / (self._period_s() * 1e6)
        if 0 < fid <= math.floor(captured) + 1:
            self.check(
                name + ": frame ids from 0",
                ("C6.5",),
                True,
                f"first frame_id {fid} ({fid} dropped by the device since START)",
            )
            return
        self.check(
            name + ": frame ids from 0",
            ("C6.5",),
            fid == 0,
            f"first frame_id {fid}",
            f"first frame_id {fid}, expected 0",
        )

    # -- judged on the whole record -------------------------------------------

    def _stream_frames(self) -> list[_Rx]:
        lo, hi = self.ctx.clean_window
        return [r for r in self.s.rx[lo:hi] if r.msg.type is MessageType.FEATURE_FRAME]

    def _judge_rate(self) -> None:
        s, ctx = self.s, self.ctx
        frames = self._stream_frames()
        nominal = 1e6 / ctx.rate_hz
        if len(frames) < 3:
            self.check("frame rate", ("C7.4",), False, f"{len(frames)} frames", "too few frames to measure")
            return
        # Device drops are frame_id gaps with no seq gap (the device did not send them, C7.9);
        # frames lost on the link also leave a seq gap and are C3.3's business.
        intervals, fid_back, exp_back, dropped, linklost = [], 0, 0, 0, 0
        for a, b in itertools.pairwise(frames):
            dfid = (b.msg["frame_id"] - a.msg["frame_id"]) & 0xFFFFFFFF
            dt = b.msg["exposure_time_us"] - a.msg["exposure_time_us"]
            if dfid == 0 or dfid > 0x7FFFFFFF:
                fid_back += 1
                continue
            if dt <= 0:
                exp_back += 1
            if dfid == 1:
                intervals.append(dt)
            elif _seq_gap(a.msg, b.msg) == 0 or self._between_has_no_gap(a, b):
                dropped += dfid - 1
            else:
                linklost += dfid - 1
        first, last = frames[0].msg, frames[-1].msg
        span_fid = (last["frame_id"] - first["frame_id"]) & 0xFFFFFFFF
        mean = (last["exposure_time_us"] - first["exposure_time_us"]) / max(span_fid, 1)
        worst_block = self._worst_second(frames, nominal)
        dev = [abs(x - mean) for x in intervals]
        lateness = [r.msg.device_time_us - r.msg["exposure_time_us"] for r in frames]
        captured = span_fid + 1
        sent_frac = 1 - dropped / captured
        ok_mean = abs(mean - nominal) <= FRAME_RATE_TOLERANCE * nominal and (
            worst_block is None or abs(worst_block - nominal) <= FRAME_RATE_TOLERANCE * nominal
        )
        ok_ids = fid_back == 0 and exp_back == 0
        ok_late = max(lateness) <= nominal + 1
        ok_sent = sent_frac >= MIN_DELIVERED_FRACTION
        worst_text = (
            "no 1-s mean (under 0.5 s of frames)"
            if worst_block is None
            else f"worst 1-s mean {worst_block:.1f}"
        )
        jitter_text = (
            f"jitter p99 {_pct(dev, 0.99):.1f} us max {max(dev):.1f} us"
            if dev
            else "jitter not measured (no two consecutive frame ids)"
        )
        measured = (
            f"{ctx.rate_hz} Hz: period mean {mean:.1f} us (nominal {nominal:.1f}, {worst_text}), "
            f"{jitter_text}, send lag max {max(lateness)} us, "
            f"{len(frames)} frames received of {captured} captured "
            f"({dropped} dropped by the device, {linklost} lost on the link)"
        )
        problems = []
        if not ok_mean:
            problems.append(f"mean period {mean:.1f} us, {worst_text}, nominal {nominal:.1f} ±1%")
        if not ok_ids:
            problems.append(f"{fid_back} frame_id steps back, {exp_back} exposure times not increasing")
        if not ok_late:
            problems.append(f"a frame sent {max(lateness)} us after its exposure (more than one period)")
        if not ok_sent:
            problems.append(
                f"the device sent only {sent_frac:.1%} of the frames it captured "
                f"(at least {MIN_DELIVERED_FRACTION:.0%} at the declared rate)"
            )
        worst_mean = mean if worst_block is None else worst_block
        values = {
            "period_error_pct": 100 * max(abs(mean - nominal), abs(worst_mean - nominal)) / nominal,
            "send_lag_max_us": max(lateness),
            "undelivered_pct": 100 * (1 - sent_frac),
        }
        if dev:
            values["jitter_max_us"] = max(dev)
        self.check(
            "frame rate",
            ("C7.4",),
            ok_mean and ok_ids and ok_late and ok_sent,
            measured,
            "; ".join(problems),
            values,
        )
        # C7.9: frames the device did not send are counted in STATUS.frames_dropped.
        sts = [
            r.msg for r in s.rx[ctx.clean_window[0] : ctx.clean_window[1]] if r.msg.type is MessageType.STATUS
        ]
        if len(sts) >= 2:
            counted = sts[-1]["frames_dropped"] - sts[0]["frames_dropped"]
            # Only drops between the two STATUS can be compared; count those.
            lo = s.rx.index(next(r for r in s.rx[ctx.clean_window[0] :] if r.msg is sts[0]))
            hi = s.rx.index(next(r for r in s.rx[lo:] if r.msg is sts[-1]))
            seen = self._device_drops(lo, hi)
            lost = any(
                _seq_gap(a.msg, b.msg) for a, b in zip(s.rx[lo:hi], s.rx[lo + 1 : hi + 1], strict=False)
            )
            self.check(
                "dropped frames counted",
                ("C7.9",),
                # A drop counted just before one STATUS shows as a gap just after it: allow that much.
                abs(seen - counted) <= 3 + 0.02 * seen or (lost and counted >= seen),
                f"{seen} frame ids skipped, STATUS.frames_dropped +{counted}",
                f"{seen} frame ids skipped by the device but frames_dropped grew by {counted}",
                {"count_mismatch": abs(seen - counted)},
            )
        else:
            self.not_run("dropped frames counted", ("C7.9",), f"{len(sts)} STATUS while streaming, 2 needed")

    def _between_has_no_gap(self, a: _Rx, b: _Rx) -> bool:
        """True when no device frame was lost (seq gap) between the recorded messages ``a`` and ``b``."""
        pos, cum = self._gap_index()
        return cum[pos[id(b)]] == cum[pos[id(a)]]

    def _gap_index(self) -> tuple[dict[int, int], list[int]]:
        """Position of each recorded message, and the running count of seq gaps up to each (cached)."""
        rx = self.s.rx
        cached = getattr(self, "_gaps", None)
        if cached is not None and cached[0] == len(rx):
            return cached[1], cached[2]
        pos = {id(r): i for i, r in enumerate(rx)}
        cum = [0] * len(rx)
        for i in range(1, len(rx)):
            cum[i] = cum[i - 1] + (1 if _seq_gap(rx[i - 1].msg, rx[i].msg) else 0)
        self._gaps = (len(rx), pos, cum)
        return pos, cum

    def _device_drops(self, lo: int, hi: int) -> int:
        s = self.s
        prev: _Rx | None = None
        n = 0
        for k in range(lo, hi + 1):
            r = s.rx[k]
            if r.msg.type is not MessageType.FEATURE_FRAME:
                continue
            if prev is not None:
                dfid = (r.msg["frame_id"] - prev.msg["frame_id"]) & 0xFFFFFFFF
                if 1 < dfid < 0x7FFFFFFF and self._between_has_no_gap(prev, r):
                    n += dfid - 1
            prev = r
        return n

    @staticmethod
    def _worst_second(frames: list[_Rx], nominal: float) -> float | None:
        """The mean period over each 1-s block of exposure time; the one farthest from nominal.

        A block counts only when it spans at least 0.5 s; None when there is no such block.
        """
        worst = None
        i = 0
        n = len(frames)
        while i < n:
            j = i
            t0 = frames[i].msg["exposure_time_us"]
            while j + 1 < n and frames[j + 1].msg["exposure_time_us"] - t0 <= 1e6:
                j += 1
            if j > i and frames[j].msg["exposure_time_us"] - t0 >= 0.5e6:
                dfid = (frames[j].msg["frame_id"] - frames[i].msg["frame_id"]) & 0xFFFFFFFF
                m = (frames[j].msg["exposure_time_us"] - t0) / max(dfid, 1)
                if worst is None or abs(m - nominal) > abs(worst - nominal):
                    worst = m
            i = j + 1
        return worst

    def _judge_heartbeat(self) -> None:
        s, ctx = self.s, self.ctx
        gaps_stream: list[float] = []
        for lo, hi in ctx.stream_segments:
            sts = [r for r in s.rx[lo : hi + 1] if r.msg.type is MessageType.STATUS]
            for a, b in itertools.pairwise(sts):
                if self._between_has_no_gap(a, b):
                    gaps_stream.append((b.msg.device_time_us - a.msg.device_time_us) / 1e3)
        idle_gaps: list[float] = []
        for lo, hi in ctx.idle_segments:
            seg = [
                r
                for r in s.rx[max(lo, 0) : hi]
                if r.msg.type in (MessageType.CAPABILITIES, MessageType.STATUS)
            ]
            for a, b in itertools.pairwise(seg):
                if self._between_has_no_gap(a, b):
                    idle_gaps.append((b.msg.device_time_us - a.msg.device_time_us) / 1e3)
        limit_s, limit_i = STATUS_PERIOD_STREAMING_S * 1e3, STATUS_PERIOD_IDLE_S * 1e3
        ok = bool(gaps_stream) and max(gaps_stream) <= limit_s and all(g <= limit_i for g in idle_gaps)
        measured = f"streaming: {_intervals(gaps_stream, limit_s)}; idle: {_intervals(idle_gaps, limit_i)}"
        values = {"streaming_max_ms": max(gaps_stream)} if gaps_stream else {}
        if idle_gaps:
            values["idle_max_ms"] = max(idle_gaps)
        self.check(
            "STATUS heartbeat",
            ("C7.6",),
            ok,
            measured,
            "no STATUS interval measured while streaming" if not gaps_stream else measured,
            values,
        )


def _intervals(gaps_ms: Sequence[float], limit_ms: float) -> str:
    """How many intervals and the longest, against the limit (or that none was measured)."""
    if not gaps_ms:
        return f"no interval measured (limit {limit_ms:g} ms)"
    return f"{len(gaps_ms)} intervals, max {max(gaps_ms):.1f} ms (limit {limit_ms:g} ms)"
