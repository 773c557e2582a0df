"""Mask and reacquire in self-window mode (C6.7, C7.7): MASK_UPDATE applied from its frame on,
REACQUIRE within MASK_LATENESS_FRAMES, judged on the device clock through the clock fit."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from firmware_protocol import Features, MessageType, NakCode, SelfWindowMode, WindowFlags
from firmware_protocol.clauses import MASK_LATENESS_FRAMES
from runtime.conformance.cpv.base import SuiteBase
from runtime.conformance.cpv.session import _Rx, _Sent


class MaskChecks(SuiteBase):
    """The mask and reacquire phase of ``CpvConformance``."""

    # -- phase: mask and reacquire (C6.7, C7.7) -------------------------------

    def _mask_fields(self, window: int, applies_from: int, *, nan: bool = False) -> dict[str, Any]:
        caps = self.ctx.caps
        w = caps["sensor_width"] if caps else 128
        h = caps["sensor_height"] if caps else 128
        eu, ev = -4.0 * w, h / 2.0
        # Two lines through the epipole, towards the top and bottom of the middle column: a wide wedge.
        lines = []
        for pu, pv in ((w / 2.0, -1.0), (w / 2.0, h + 1.0)):
            a, b = ev - pv, pu - eu
            c = -(a * eu + b * ev)
            lines.append((a, b, c))
        return {
            "window": window,
            "applies_from_frame": applies_from,
            "epipole_u": math.nan if nan else eu,
            "epipole_v": ev,
            "line1_a": lines[0][0],
            "line1_b": lines[0][1],
            "line1_c": lines[0][2],
            "line2_a": lines[1][0],
            "line2_b": lines[1][1],
            "line2_c": lines[1][2],
            "dilation_px": 1,
        }

    def _mask(self) -> None:
        s, ctx, caps = self.s, self.ctx, self.ctx.caps
        assert caps is not None
        clauses = ("C6.7", "C7.7")
        if not caps["features"] & (Features.SELF_WINDOW_3D | Features.SELF_WINDOW_2D):
            self.not_testable(
                "mask and reacquire timing", ("C7.7",), "the device declares no self-window mode"
            )
            ex = s.command(MessageType.REACQUIRE, window=0)
            self._expect_nak("REACQUIRE without a self-window mode", ("C6.7",), ex, NakCode.BAD_STATE)
            return
        mode = (
            SelfWindowMode.MODE_3D if caps["features"] & Features.SELF_WINDOW_3D else SelfWindowMode.MODE_2D
        )
        ex = s.command(MessageType.CONFIGURE, **self._configure_fields(mode=mode))
        if not self._expect_ack(f"CONFIGURE self-window mode {mode.name}", ("C6.4",), ex):
            return
        ex, ack_i = self._start("START in self-window mode")
        period = self._period_s()
        frames = self._frames_after(ack_i, 10, 0.5 + 10 * period)
        if not frames:
            self.check(
                "self-window streaming", clauses, False, "no frames", "no FEATURE_FRAME in self-window mode"
            )
            return
        if mode is SelfWindowMode.MODE_3D:
            ex = s.command(MessageType.MASK_UPDATE, **self._mask_fields(caps["max_windows"], 0))
            self._expect_nak("MASK_UPDATE bad window index", ("C6.7",), ex, NakCode.BAD_VALUE)
            ex = s.command(MessageType.MASK_UPDATE, **self._mask_fields(0, 0, nan=True))
            self._expect_nak("MASK_UPDATE non-finite epipole", ("C6.7",), ex, NakCode.BAD_VALUE)
            s.drain(0.005)
            last = [r for r in s.rx if r.msg.type is MessageType.FEATURE_FRAME][-1].msg["frame_id"]
            # Far enough ahead that the update surely arrives before that frame's exposure.
            lead = max(10, math.ceil(0.03 / period))
            applies = last + lead
            sent = s.send(MessageType.MASK_UPDATE, **self._mask_fields(0, applies))
            send_i = len(s.rx)
            window = self._frames_until(
                lambda fid: fid >= applies + MASK_LATENESS_FRAMES + 10, 1.0 + (lead + 20) * period, send_i
            )
            self._judge_mask(sent, send_i, applies, window)
            # REACQUIRE: REACQUIRING within 2 frames, and the mask is gone.
            sent_r = s.send(MessageType.REACQUIRE, window=0)
            r_i = len(s.rx)
            last = window[-1].msg["frame_id"] if window else applies
            after = self._frames_until(lambda fid: fid >= last + 10, 0.5 + 20 * period, r_i)
            self._judge_reacquire(sent_r, r_i, after, mask_applied=True)
        else:
            sent_r = s.send(MessageType.REACQUIRE, window=0)
            r_i = len(s.rx)
            last = frames[-1].msg["frame_id"]
            after = self._frames_until(lambda fid: fid >= last + 10, 0.5 + 20 * period, r_i)
            self._judge_reacquire(sent_r, r_i, after, mask_applied=False)
            self.not_testable(
                "mask timing", ("C7.7",), "the device declares no 3D self-window mode (REACQUIRE tested)"
            )
        stop_i = self._stop("STOP in self-window mode")
        ctx.stream_segments.append((ack_i, stop_i))

    def _frames_until(self, done: Callable[[int], bool], timeout: float, since: int) -> list[_Rx]:
        s = self.s
        end = time.monotonic() + timeout
        while True:
            frames = [r for r in s.rx[since:] if r.msg.type is MessageType.FEATURE_FRAME]
            if (frames and done(frames[-1].msg["frame_id"])) or time.monotonic() >= end:
                return frames
            s.pump(0.01)

    def _device_time_of(self, host_us: float) -> float | None:
        fit = self._clock_fit()
        return None if fit is None else fit.to_device(host_us)

    def _judge_mask(self, sent: _Sent, since: int, applies: int, frames: list[_Rx]) -> None:
        clauses = ("C6.7", "C7.7")
        if not frames:
            self.check("MASK_UPDATE applied", clauses, False, "no frames after MASK_UPDATE", "no frames")
            return
        # Reception bound on the device clock: host send time mapped, plus the worst round trip.
        rx_dev = self._device_time_of(sent.host_us)
        rt = max((smp.round_trip_us for smp in self.ctx.samples), default=0.0)
        f_first = applies
        if rx_dev is not None:
            later = [
                r.msg["frame_id"]
                for r in frames
                if r.msg["exposure_time_us"] - 0.5e6 * self._period_s() > rx_dev + rt
            ]
            if later:
                f_first = max(applies, later[0])
        deadline = f_first + MASK_LATENESS_FRAMES
        masked = [
            (r.msg["frame_id"], bool(r.msg["windows"][0]["flags"] & WindowFlags.MASKED))
            for r in frames
            if r.msg["windows"]
        ]
        early = [fid for fid, m in masked if m and fid < applies]
        missing = [fid for fid, m in masked if not m and fid >= deadline]
        first_masked = next((fid for fid, m in masked if m), None)
        ok = not early and not missing and first_masked is not None
        self.check(
            "MASK_UPDATE applied",
            clauses,
            ok,
            f"applies_from {applies}, first MASKED frame {first_masked} (latest allowed {deadline}), "
            f"{len(masked)} frames watched",
            (f"MASKED before applies_from_frame on {early[:3]}; " if early else "")
            + (f"not MASKED from frame {deadline} on: {missing[:3]}…" if missing else "")
            + ("; never MASKED" if first_masked is None else ""),
        )

    def _judge_reacquire(self, sent: _Sent, since: int, frames: list[_Rx], *, mask_applied: bool) -> None:
        clauses = ("C6.7", "C7.7")
        rx_dev = self._device_time_of(sent.host_us)
        rt = max((smp.round_trip_us for smp in self.ctx.samples), default=0.0)
        ids = [r for r in frames if r.msg["windows"]]
        if not ids:
            self.check("REACQUIRE applied", clauses, False, "no frames after REACQUIRE", "no frames")
            return
        first_after = ids[0].msg["frame_id"]
        if rx_dev is not None:
            # The frame after the last one received that was exposed before the reception bound:
            # counting from received frames would skip a REACQUIRING frame lost on the link.
            bound = rx_dev + rt + 0.5e6 * self._period_s()
            before = [
                r.msg["frame_id"]
                for r in self.s.rx[max(0, since - 400) :]
                if r.msg.type is MessageType.FEATURE_FRAME and r.msg["exposure_time_us"] <= bound
            ]
            if before:
                first_after = before[-1] + 1
        deadline = first_after + MASK_LATENESS_FRAMES
        reacq = [r.msg["frame_id"] for r in ids if r.msg["windows"][0]["flags"] & WindowFlags.REACQUIRING]
        hit = next((fid for fid in reacq if fid <= deadline), None)
        still_masked = [
            r.msg["frame_id"]
            for r in ids
            if r.msg["frame_id"] > deadline and r.msg["windows"][0]["flags"] & WindowFlags.MASKED
        ]
        seen = {r.msg["frame_id"] for r in ids}
        if hit is None and not set(range(first_after, deadline + 1)) <= seen:
            # REACQUIRING marks one frame; the device dropped frames there (C7.9), so it may be unseen.
            self.not_run(
                "REACQUIRE applied",
                clauses,
                f"frames {first_after}..{deadline} not all received (dropped by the device): not judged",
            )
            return
        ok = hit is not None and not still_masked
        self.check(
            "REACQUIRE applied",
            clauses,
            ok,
            f"REACQUIRING on frame {reacq[0] if reacq else None} (latest allowed {deadline})"
            + (", mask dropped" if mask_applied and not still_masked else ""),
            ("no REACQUIRING by the deadline" if hit is None else "")
            + (f" MASKED after REACQUIRE on {still_masked[:3]}" if still_masked else ""),
        )
