"""Mask and reacquire in self-window mode (C6.7, C7.7).

Each command is judged twice on the frames watched after it.  C6.7: did it take effect at all,
judged on the frames' flags alone (the mask applies from some frame on, never before
applies_from_frame, and stays in force; REACQUIRE flags the frame it resets REACQUIRING and drops
the mask).  C7.7: did it take effect in time (within MASK_LATENESS_FRAMES of the first frame
exposed after its reception, the reception bounded on the device clock through the clock fit).
A device that applies a command late, such as a simulator starved of CPU, fails C7.7 and not C6.7.
A frame the judgement needs that never arrived (lost on the link, dropped by the device) leaves
that judgement NOT_RUN, never FAIL.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

from firmware_protocol import Features, MessageType, NakCode, SelfWindowMode, WindowFlags
from firmware_protocol.clauses import MASK_LATENESS_FRAMES
from firmware_protocol.mask_update import mask_update_fields
from runtime.conformance.cpv.base import SuiteBase
from runtime.conformance.cpv.frames import _seq_gap
from runtime.conformance.cpv.session import _Rx, _Sent

_MASKED = int(WindowFlags.MASKED)
_REACQUIRING = int(WindowFlags.REACQUIRING)


def _flags(r: _Rx) -> int:
    """The flags of a feature frame's first window (the one the mask phase configures)."""
    return int(r.msg["windows"][0]["flags"])


class ReacquireEffect(NamedTuple):
    """Where REACQUIRE took effect, as far as the frames received tell: on a frame in (``after``, ``by``].

    ``after``: the last frame known to come before the effect (None: not known); ``by``: the first
    frame known to show it (None: none received does); ``flagged``: ``by`` carries REACQUIRING;
    ``masked_again``: frames MASKED after ``by`` (the mask was not dropped).
    """

    after: int | None
    by: int | None
    flagged: bool
    masked_again: tuple[int, ...]


def reacquire_effect(
    prior: int | None, watched: Sequence[tuple[int, int]], *, masked: bool
) -> ReacquireEffect:
    """Where REACQUIRE took effect, from ``watched``: (frame_id, window flags) of the frames received after
    it was sent, in order; ``prior`` is the last frame id received before (exposed before its reception).

    With a mask in force (``masked``), the effect is the first frame without the mask: REACQUIRE drops it
    for the very frame it resets, so every MASKED frame before that one comes before the effect.
    Without one, the effect is the first REACQUIRING frame, and only an unbroken run of frame ids
    after ``prior`` without the flag is known to come before it: a missing frame may have been the one.
    """
    if masked:
        first = next((i for i, (_, fl) in enumerate(watched) if not fl & _MASKED), len(watched))
        before = [fid for fid, _ in watched[:first]] + ([prior] if prior is not None else [])
        after = max(before, default=None)
        if first == len(watched):
            return ReacquireEffect(after, None, False, ())
        by, flags = watched[first]
        again = tuple(fid for fid, fl in watched[first + 1 :] if fl & _MASKED)
        return ReacquireEffect(after, by, bool(flags & _REACQUIRING), again)
    after, unbroken = prior, prior is not None
    for fid, flags in watched:
        if flags & _REACQUIRING:
            return ReacquireEffect(after, fid, True, ())
        unbroken = unbroken and after is not None and fid == after + 1
        if unbroken:
            after = fid
    return ReacquireEffect(after, None, False, ())


def exposed_after(exposure_time_us: float, reception_us: float, period_us: float) -> bool:
    """C7.7: whether a frame counts as exposed after a command's reception, both on the device clock: its
    exposure_time_us (the middle of the exposure) more than one frame period after the reception."""
    return exposure_time_us - period_us > reception_us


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
        return mask_update_fields(window, applies_from, (math.nan if nan else eu, ev), lines[0], lines[1], 1)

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
        # The watches below end once the command shows its effect and enough frames followed, or after
        # a generous second more: a device late to apply it is judged late (C7.7), not ineffective.
        if mode is SelfWindowMode.MODE_3D:
            ex = s.command(MessageType.MASK_UPDATE, **self._mask_fields(caps["max_windows"], 0))
            self._expect_nak("MASK_UPDATE bad window index", ("C6.7",), ex, NakCode.BAD_VALUE)
            ex = s.command(MessageType.MASK_UPDATE, **self._mask_fields(0, 0, nan=True))
            self._expect_nak("MASK_UPDATE non-finite epipole", ("C6.7",), ex, NakCode.BAD_VALUE)
            off = self._mask_fields(0, 0)
            off["line1_c"] += 50.0 * math.hypot(off["line1_a"], off["line1_b"])  # 50 px off the epipole
            ex = s.command(MessageType.MASK_UPDATE, **off)
            self._expect_nak("MASK_UPDATE line off the epipole", ("C6.7",), ex, NakCode.BAD_VALUE)
            s.drain(0.005)
            last = [r for r in s.rx if r.msg.type is MessageType.FEATURE_FRAME][-1].msg["frame_id"]
            # Far enough ahead that the update surely arrives before that frame's exposure.
            lead = max(10, math.ceil(0.03 / period))
            applies = last + lead
            sent = s.send(MessageType.MASK_UPDATE, **self._mask_fields(0, applies))
            send_i = len(s.rx)
            window = self._frames_until(
                lambda fr: (
                    fr[-1].msg["frame_id"] >= applies + MASK_LATENESS_FRAMES + 10
                    and any(_flags(r) & _MASKED for r in fr if r.msg["windows"])
                ),
                1.0 + (lead + 20) * period,
                send_i,
            )
            self._judge_mask(sent, applies, window)
            # REACQUIRE: REACQUIRING within 2 frames, and the mask is gone.
            last = window[-1].msg["frame_id"] if window else applies
            self._reacquire(ack_i, last)
        else:
            self._reacquire(ack_i, frames[-1].msg["frame_id"])
            self.not_testable(
                "mask timing", ("C7.7",), "the device declares no 3D self-window mode (REACQUIRE tested)"
            )
        stop_i = self._stop("STOP in self-window mode")
        ctx.stream_segments.append((ack_i, stop_i))

    def _reacquire(self, stream_i: int, last: int) -> None:
        """Send REACQUIRE for window 0 while streaming (since rx index ``stream_i``), watch, judge.

        ``last``: a frame id the watch goes 10 frames past.  A mask is in force when the last frame
        received before REACQUIRE is MASKED (a device that ignored MASK_UPDATE has none to drop).
        """
        s = self.s
        sent = s.send(MessageType.REACQUIRE, window=0)
        since = len(s.rx)
        before = [r for r in s.of_type(MessageType.FEATURE_FRAME, stream_i, since) if r.msg["windows"]]
        masked = bool(before) and bool(_flags(before[-1]) & _MASKED)

        def shown(r: _Rx) -> bool:
            return bool(_flags(r) & _REACQUIRING or (masked and not _flags(r) & _MASKED))

        frames = self._frames_until(
            lambda fr: fr[-1].msg["frame_id"] >= last + 10 and any(shown(r) for r in fr if r.msg["windows"]),
            1.0 + 20 * self._period_s(),
            since,
        )
        prior = before[-1].msg["frame_id"] if before else None
        self._judge_reacquire(sent, since, prior, frames, masked=masked)

    def _frames_until(self, done: Callable[[list[_Rx]], bool], timeout: float, since: int) -> list[_Rx]:
        """The FEATURE_FRAMEs recorded from rx index ``since`` on, once ``done`` holds (or ``timeout`` s)."""
        s = self.s
        end = time.monotonic() + timeout
        while True:
            frames = [r for r in s.rx[since:] if r.msg.type is MessageType.FEATURE_FRAME]
            if (frames and done(frames)) or time.monotonic() >= end:
                return frames
            s.pump(0.01)

    def _reception_bound_us(self, sent: _Sent) -> float | None:
        """The latest device time ``sent`` can have been received: its host send time on the device clock
        (the clock fit) plus the worst round trip measured; None without a clock fit."""
        fit = self._clock_fit()
        if fit is None:
            return None
        return fit.to_device(sent.host_us) + max((smp.round_trip_us for smp in self.ctx.samples), default=0.0)

    def _judge_mask(self, sent: _Sent, applies: int, frames: list[_Rx]) -> None:
        watched = [(r.msg["frame_id"], bool(_flags(r) & _MASKED)) for r in frames if r.msg["windows"]]
        if not watched:
            self.check(
                "MASK_UPDATE applied", ("C6.7", "C7.7"), False, "no frames after MASK_UPDATE", "no frames"
            )
            return
        early = [fid for fid, m in watched if m and fid < applies]
        first = next((i for i, (_, m) in enumerate(watched) if m), None)
        first_masked = None if first is None else watched[first][0]
        unmasked = [] if first is None else [fid for fid, m in watched[first + 1 :] if not m]
        early_text = f"MASKED before applies_from_frame on {early[:3]}" if early else ""
        self.check(
            "MASK_UPDATE applied",
            ("C6.7",),
            not early and first_masked is not None and not unmasked,
            f"applies_from {applies}, first MASKED frame {first_masked}, {len(watched)} frames watched, "
            f"{len(unmasked)} not MASKED after it",
            "; ".join(
                p
                for p in (
                    early_text,
                    f"never MASKED in {len(watched)} frames" if first_masked is None else "",
                    f"the mask not kept: not MASKED on {unmasked[:3]}" if unmasked else "",
                )
                if p
            ),
        )
        # C7.7's F: the larger of applies_from_frame and the first frame exposed after the reception.
        f_first = applies
        bound = self._reception_bound_us(sent)
        if bound is not None:
            period_us = 1e6 * self._period_s()
            later = [
                r.msg["frame_id"]
                for r in frames
                if exposed_after(r.msg["exposure_time_us"], bound, period_us)
            ]
            if later:
                f_first = max(applies, later[0])
        deadline = f_first + MASK_LATENESS_FRAMES
        missing = [fid for fid, m in watched if not m and fid >= deadline]
        if not early and not missing and watched[-1][0] < deadline:
            self.not_run("MASK_UPDATE timing", ("C7.7",), f"no frame from frame {deadline} on received")
            return
        self.check(
            "MASK_UPDATE timing",
            ("C7.7",),
            not early and not missing,
            f"applies_from {applies}, first MASKED frame {first_masked} (latest allowed {deadline})",
            "; ".join(
                p
                for p in (
                    early_text,
                    f"not MASKED from frame {deadline} on: {missing[:3]}" if missing else "",
                )
                if p
            ),
            {} if first_masked is None else {"mask_lateness_frames": first_masked - f_first},
        )

    def _reacquire_deadline(self, sent: _Sent, since: int, first_after: int) -> int:
        """The last frame REACQUIRE may take effect on (C7.7): MASK_LATENESS_FRAMES after the first frame
        exposed after its reception (``exposed_after``).  That frame is the one after the last frame
        received that was not exposed after the reception bound (``first_after``, the first received
        after it was sent, without a clock fit): counting from received frames would skip one lost on
        the link."""
        bound = self._reception_bound_us(sent)
        if bound is not None:
            period_us = 1e6 * self._period_s()
            before = [
                r.msg["frame_id"]
                for r in self.s.rx[max(0, since - 400) :]
                if r.msg.type is MessageType.FEATURE_FRAME
                and not exposed_after(r.msg["exposure_time_us"], bound, period_us)
            ]
            if before:
                first_after = before[-1] + 1
        return first_after + MASK_LATENESS_FRAMES

    def _judge_reacquire(
        self, sent: _Sent, since: int, prior: int | None, frames: list[_Rx], *, masked: bool
    ) -> None:
        """C6.7 and C7.7 for a REACQUIRE ``sent`` at rx index ``since``; ``prior``: the last frame id
        received before it; ``frames``: the FEATURE_FRAMEs watched after it; ``masked``: a mask was in
        force."""
        watched = [(r.msg["frame_id"], _flags(r)) for r in frames if r.msg["windows"]]
        if not watched:
            self.check("REACQUIRE applied", ("C6.7", "C7.7"), False, "no frames after REACQUIRE", "no frames")
            return
        effect = reacquire_effect(prior, watched, masked=masked)
        self._judge_reacquire_effect(effect, watched, masked=masked, carried=self._flag_carried(since))
        self._judge_reacquire_timing(effect, watched, self._reacquire_deadline(sent, since, watched[0][0]))

    def _flag_carried(self, since: int) -> bool:
        """Whether REACQUIRING must show on a frame received after rx index ``since``: the device
        speaks 1.1, which carries a dropped frame's REACQUIRING to the next frame it sends (C4.5), and
        no message since was lost on the link (a seq gap), so every frame missing was dropped by it."""
        caps = self.ctx.caps
        if caps is None or caps["protocol_minor"] < 1:
            return False
        received = self.s.rx[max(0, since - 1) :]
        return not any(_seq_gap(a.msg, b.msg) for a, b in itertools.pairwise(received))

    def _judge_reacquire_effect(
        self, effect: ReacquireEffect, watched: Sequence[tuple[int, int]], *, masked: bool, carried: bool
    ) -> None:
        """C6.7 (and C4.5): the frame REACQUIRE reset carries REACQUIRING, or with ``carried`` the first
        frame the device sent after it did, and the mask (if one was in force) is gone."""
        name, clauses = "REACQUIRE applied", ("C6.7",)
        span = f"frames {watched[0][0]}..{watched[-1][0]}"
        # Every frame from the last one known before the effect up to the first that shows it (3D: the
        # first without the mask) or to the end (no REACQUIRING seen) was received.
        unbroken = effect.after is not None and (
            effect.by == effect.after + 1 if masked else effect.after == watched[-1][0]
        )
        if masked and effect.by is None:
            self.check(
                name, clauses, False, f"MASKED on every frame after REACQUIRE ({span})", "mask not dropped"
            )
        elif effect.masked_again:
            again = list(effect.masked_again[:3])
            self.check(
                name,
                clauses,
                False,
                f"mask dropped on frame {effect.by}, MASKED again on {again}",
                "mask not dropped",
            )
        elif effect.flagged:
            dropped = ", the mask dropped from it on" if masked else ""
            self.check(name, clauses, True, f"REACQUIRING on frame {effect.by}{dropped} ({span} watched)")
        elif unbroken or carried:
            missing = (
                f"frame {effect.by}, the first without the mask, carries no REACQUIRING"
                if masked
                else f"none of {span} carries REACQUIRING"
            )
            if unbroken:
                self.check(name, clauses, False, missing, missing)
            else:  # the frames missing were the device's drops: their flag comes on the next one sent
                why = "; the frames missing were dropped by the device (no seq gap), which carries it on"
                self.check(name, (*clauses, "C4.5"), False, missing + why, missing)
        else:
            start = "the frames" if effect.after is None else f"frames from {effect.after + 1}"
            self.not_run(
                name,
                clauses,
                f"{start} on, where REACQUIRE took effect, were not all received (lost on the link or "
                "dropped by the device): its REACQUIRING flag is not judged",
            )

    def _judge_reacquire_timing(
        self, effect: ReacquireEffect, watched: Sequence[tuple[int, int]], deadline: int
    ) -> None:
        """C7.7: REACQUIRE in effect by ``deadline`` (and no MASKED frame after it)."""
        name, clauses = "REACQUIRE timing", ("C7.7",)
        late_masked = [fid for fid, fl in watched if fid > deadline and fl & _MASKED]
        measured = f"in effect by frame {effect.by} (latest allowed {deadline})"
        # How many frames after the first one exposed after the reception it showed (at most 2 allowed).
        values = (
            {}
            if effect.by is None
            else {"reacquire_lateness_frames": effect.by - deadline + MASK_LATENESS_FRAMES}
        )
        if late_masked:
            problem = f"MASKED after frame {deadline} on {late_masked[:3]}"
            self.check(name, clauses, False, measured, problem, values)
        elif effect.by is not None and effect.by <= deadline:
            self.check(name, clauses, True, measured, values=values)
        elif effect.after is not None and effect.after >= deadline:
            self.check(name, clauses, False, measured, f"not in effect on frame {effect.after}", values)
        else:
            start = "the frames" if effect.after is None else f"frames {effect.after + 1}"
            self.not_run(
                name,
                clauses,
                f"{start}..{deadline} not all received (lost on the link or dropped by the device): "
                "when REACQUIRE took effect is not known",
            )
