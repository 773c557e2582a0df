"""Time sync (C9.1, C9.2), TIME_PONG (C6.9, C7.3) and the device's clock rate (C7.8), from the
TIME_PING / TIME_PONG samples of the record."""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence

from firmware_protocol import MessageType, fit_clock, sync_sample
from firmware_protocol.clauses import CLOCK_TOLERANCE_PPM, PONG_REPLY_S
from firmware_protocol.timesync import ClockFit, SyncSample
from runtime.conformance.cpv.base import SuiteBase


class ClockSyncChecks(SuiteBase):
    """The clock fit of ``CpvConformance`` (used by the mask timing too) and its checks."""

    # -- judged on the whole record -------------------------------------------

    def _clock_fit(self) -> ClockFit | None:
        s, ctx = self.s, self.ctx
        samples = []
        for r in s.rx:
            if r.msg.type is MessageType.TIME_PONG:
                t0 = s.pings.get(r.msg["host_time_us"])
                if t0 is not None:
                    samples.append(
                        sync_sample(t0, r.host_us, r.msg["device_rx_time_us"], r.msg.device_time_us)
                    )
        ctx.samples = samples
        if len(samples) < 2:
            return None
        ctx.fit = fit_clock(samples[-256:])
        return ctx.fit

    def _judge_timesync(self) -> None:
        s, ctx = self.s, self.ctx
        fit = self._clock_fit()
        pongs = s.of_type(MessageType.TIME_PONG)
        unknown = [r for r in pongs if r.msg["host_time_us"] not in s.pings]
        if not s.pings and not pongs:
            self.not_run("TIME_PONG echoes host_time_us", ("C6.9",), "no TIME_PING was sent")
        else:
            self.check(
                "TIME_PONG echoes host_time_us",
                ("C6.9",),
                bool(pongs) and not unknown,
                f"{len(pongs)} pongs for {len(s.pings)} pings, {len(unknown)} with an unknown echo",
                "no TIME_PONG" if not pongs else f"{len(unknown)} pongs echo no ping's host_time_us",
            )
        reply = [r.msg.device_time_us - r.msg["device_rx_time_us"] for r in pongs]
        if self.enough("TIME_PONG reply time", ("C7.3",), len(reply), 1, "TIME_PONGs"):
            self.check(
                "TIME_PONG reply time",
                ("C7.3",),
                max(reply) <= PONG_REPLY_S * 1e6 and min(reply) >= 0,
                f"device rx->tx median {statistics.median(reply):.0f} us, max {max(reply)} us "
                f"(limit {PONG_REPLY_S * 1e6:.0f} us)",
                f"pong sent {max(reply)} us after the ping's reception (or before it: min {min(reply)} us)",
                {"max_us": max(reply)},
            )
        if fit is None:
            self.not_run("time sync", ("C9.1", "C9.2"), f"{len(ctx.samples)} ping/pong samples, 2 needed")
            return
        kept_rt = sorted(smp.round_trip_us for smp in ctx.samples)
        best = kept_rt[0]
        kept = [r for r in kept_rt if r <= 2 * max(best, 1.0)]
        host_span = max(smp.host_mid_us for smp in ctx.samples) - min(smp.host_mid_us for smp in ctx.samples)
        # The midpoint error of a sample is bounded by half its round trip (C9.1), so a residual beyond
        # that means the device's rx/tx timestamps are not its clock at reception and sending.
        bound = statistics.median(kept) / 2 + 50.0
        hm = [smp.host_mid_us for smp in ctx.samples if smp.round_trip_us <= 2 * max(best, 1.0)]
        sxx = sum((h - sum(hm) / len(hm)) ** 2 for h in hm) or 1.0
        sigma_ppm = fit.residual_rms_us / math.sqrt(sxx) * 1e6
        self.check(
            "time sync",
            ("C9.1", "C9.2"),
            fit.residual_rms_us <= bound,
            f"{fit.samples_used} of {len(ctx.samples)} samples over {host_span / 1e6:.2f} s: "
            f"offset {fit.offset_us:.0f} us, drift {fit.drift_ppm:+.1f} ppm (±{sigma_ppm:.1f}), "
            f"residual rms {fit.residual_rms_us:.1f} us, "
            f"round trip min {best:.0f} / median {statistics.median(kept_rt):.0f} us",
            f"residual rms {fit.residual_rms_us:.1f} us exceeds half the round trip + 50 us ({bound:.0f} us)",
            {"residual_rms_us": fit.residual_rms_us, "residual_over_limit": fit.residual_rms_us / bound},
        )
        # The clock rate (C7.8) from the better half of the samples by round trip: C9.2's "twice the
        # smallest" filter may keep a handful of samples close in time, whose slope means nothing.
        drift, sigma, n = _robust_drift(ctx.samples)
        if n < 4:
            self.not_run("clock rate", ("C7.8",), f"{n} usable time-sync samples, 4 needed")
            return
        self.check(
            "clock rate",
            ("C7.8",),
            abs(drift) <= CLOCK_TOLERANCE_PPM + 3 * sigma,
            f"drift {drift:+.1f} ppm ± {sigma:.1f} from {n} samples (limit ±{CLOCK_TOLERANCE_PPM:g} ppm)",
            f"clock drift {drift:+.1f} ppm ± {sigma:.1f} beyond ±{CLOCK_TOLERANCE_PPM:g} ppm",
            {"drift_abs_ppm": abs(drift), "drift_over_limit": abs(drift) / (CLOCK_TOLERANCE_PPM + 3 * sigma)},
        )


def _robust_drift(samples: Sequence[SyncSample]) -> tuple[float, float, int]:
    """(drift ppm, its standard error ppm, samples used): least squares over the half with the shortest
    round trips (the error of a sample's midpoint grows with its round trip).  Fewer than 4 usable
    samples: NaNs and the number usable (0 when all are at one host time)."""
    if len(samples) < 4:
        return math.nan, math.nan, len(samples)
    cut = sorted(x.round_trip_us for x in samples)[len(samples) // 2]
    kept = [x for x in samples if x.round_trip_us <= cut]
    n = len(kept)
    hm = sum(x.host_mid_us for x in kept) / n
    dm = sum(x.device_mid_us for x in kept) / n
    sxx = sum((x.host_mid_us - hm) ** 2 for x in kept)
    if n < 4:
        return math.nan, math.nan, n
    if sxx <= 0:  # every kept sample at one host time: no slope to fit
        return math.nan, math.nan, 0
    rate = sum((x.host_mid_us - hm) * (x.device_mid_us - dm) for x in kept) / sxx
    ss = sum((x.device_mid_us - dm - rate * (x.host_mid_us - hm)) ** 2 for x in kept)
    sigma = max(math.sqrt(ss / (n - 2)), 1.0) / math.sqrt(sxx)
    return (rate - 1.0) * 1e6, sigma * 1e6, n
