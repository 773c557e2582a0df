"""Judged on the whole record: link integrity and exact layout (C1.1, C1.2, C2.x, C3.1-C3.4, C4.1),
header times (C7.8), one answer per frame and how soon (C6.10, C7.2), and the contents and flags
of the feature frames (C4.4, C4.5)."""

from __future__ import annotations

import statistics
from collections.abc import Sequence

from firmware_protocol import (
    NO_POINT,
    PROTOCOL_VERSION,
    Message,
    MessageType,
    NakCode,
    ProtocolError,
    WindowFlags,
    encode_frame,
    parse_frame,
)
from firmware_protocol import cobs as _cobs
from firmware_protocol.clauses import COMMAND_REPLY_S
from runtime.conformance.cpv.base import SuiteBase
from runtime.conformance.cpv.frames import _seq_gap
from runtime.conformance.cpv.session import _Exchange, is_device_message

_HOST_COMMANDS = (MessageType.CONFIGURE, MessageType.START, MessageType.STOP)
_DAMAGE_CODES = (NakCode.BAD_CRC, NakCode.OVERSIZED, NakCode.BAD_LENGTH)


def _damage_hint_for_another(answer: Message, type_id: int) -> bool:
    """A NAK of a damaged frame (damage code) whose type is not ``type_id``: not that frame's answer."""
    return (
        answer.type is MessageType.NAK
        and answer["code"] in _DAMAGE_CODES
        and answer["offending_type"] != type_id
    )


class RecordChecks(SuiteBase):
    """The checks of ``CpvConformance`` judged on the record of frames and answers."""

    # -- judged on the whole record -------------------------------------------

    def _judge_integrity(self) -> None:
        s = self.s
        errs = [e for _, e in s.errors]
        kinds: dict[str, int] = {}
        for e in errs:
            kinds[type(e).__name__] = kinds.get(type(e).__name__, 0) + 1
        n = len(s.rx)
        link = ("C1.1", "C2.1", "C2.2")
        if self.enough("device frames intact", link, n, 1, "device-to-host frames"):
            self.check(
                "device frames intact",
                link,
                not errs,
                f"{n} device-to-host frames decoded, {len(errs)} damaged" + (f" ({kinds})" if kinds else ""),
                f"{len(errs)} frames from the device failed to decode: {kinds}",
            )
        self._judge_layout()
        self._judge_version()
        self._judge_types()

    def _judge_types(self) -> None:
        """C3.2: the device sends device-to-host types only (a host type coming back fails it at once)."""
        s = self.s
        wrong = [r.msg.name for r in s.wrong_way]
        unknown = s.decoder.counters["unknown_type"]
        name = "device-to-host type ids"
        if not (wrong or unknown) and not self.enough(name, ("C3.2",), len(s.rx), 1, "device-to-host frames"):
            return
        self.check(
            name,
            ("C3.2",),
            not wrong and unknown == 0,
            f"{len({r.msg.name for r in s.rx})} device-to-host types in {len(s.rx)} frames, "
            f"{len(wrong)} frames of host-to-device types, {unknown} of unknown types",
            f"host-to-device types from the device: {sorted(set(wrong))} ({len(wrong)} frames); "
            f"{unknown} unknown",
        )

    def _judge_layout(self) -> None:
        """C1.2 canonical COBS and C4.1/C2.4 exact layout: re-encoding reproduces every device frame."""
        s = self.s
        noncanon = relayout = intact = 0
        # Every delimited chunk (the bytes after the last 0x00 are a frame still arriving); the first
        # may be a frame cut by the session start, which fails to decode and so is not judged.
        for chunk in bytes(s.raw).split(b"\x00")[:-1]:
            if not chunk:
                continue
            try:
                frame = _cobs.decode(chunk)
                msg = parse_frame(frame)
            except ProtocolError:
                continue
            if not is_device_message(msg):
                continue  # not the device's encoding to judge; C3.2 reports it
            intact += 1
            if _cobs.encode(frame) != chunk:
                noncanon += 1
            if msg.version[1] <= PROTOCOL_VERSION[1] and encode_frame(msg) != frame:
                relayout += 1
        what = "intact device-to-host frames"
        if self.enough("canonical COBS", ("C1.2",), intact, 1, what):
            self.check(
                "canonical COBS",
                ("C1.2",),
                noncanon == 0,
                f"{intact} intact device-to-host frames, {noncanon} not canonically encoded",
                f"{noncanon} frames not in canonical COBS",
            )
        if self.enough("payload layout and encodings", ("C4.1", "C2.4"), intact, 1, what):
            self.check(
                "payload layout and encodings",
                ("C4.1", "C2.4"),
                relayout == 0,
                f"{intact} device-to-host frames re-encode byte for byte, {relayout} differ",
                f"{relayout} frames differ from their re-encoding (padding, text or layout)",
            )

    def _judge_version(self) -> None:
        """C3.1: every frame in the version CAPABILITIES declares (none received: not judged)."""
        s, caps = self.s, self.ctx.caps
        if caps is None:
            self.not_run(
                "version byte", ("C3.1",), "no CAPABILITIES received: the device's version is unknown"
            )
            return
        versions = {r.msg.version for r in s.rx}
        want = (caps["protocol_major"], caps["protocol_minor"])
        other_major = s.decoder.counters["bad_version"]
        self.check(
            "version byte",
            ("C3.1",),
            versions == {want} and other_major == 0,
            f"frame versions {sorted(versions)} in {len(s.rx)} frames, CAPABILITIES says {want[0]}.{want[1]}",
            f"frame versions {sorted(versions)} (CAPABILITIES {want}), {other_major} of another major",
        )

    def _judge_sequence(self) -> None:
        s = self.s
        if not self.enough("sequence continuity", ("C3.3",), len(s.rx), 2, "device-to-host frames"):
            return
        gaps = [_seq_gap(a.msg, b.msg) for a, b in zip(s.rx, s.rx[1:], strict=False)]
        bad = [g for g in gaps if g]
        self.check(
            "sequence continuity",
            ("C3.3",),
            not bad,
            f"{len(s.rx)} frames, {len(bad)} seq gaps ({sum(bad)} frames lost)",
            f"{len(bad)} gaps in the device's seq, {sum(bad)} frames missing",
        )

    def _judge_time(self) -> None:
        s = self.s
        if self.enough("header time non-decreasing", ("C3.4", "C7.8"), len(s.rx), 2, "device-to-host frames"):
            back = [
                (a.msg.device_time_us, b.msg.device_time_us)
                for a, b in zip(s.rx, s.rx[1:], strict=False)
                if b.msg.device_time_us < a.msg.device_time_us
            ]
            span = (s.rx[-1].msg.device_time_us - s.rx[0].msg.device_time_us) / 1e6
            self.check(
                "header time non-decreasing",
                ("C3.4", "C7.8"),
                not back,
                f"{len(s.rx)} frames over {span:.2f} s of device clock, {len(back)} steps back",
                f"{len(back)} steps back, e.g. {back[:2]}",
                {"steps_back": len(back)},
            )
        frames = s.of_type(MessageType.FEATURE_FRAME)
        name = "exposure time at most the header time"
        if self.enough(name, ("C7.8",), len(frames), 1, "FEATURE_FRAMEs"):
            late = [r.msg for r in frames if r.msg["exposure_time_us"] > r.msg.device_time_us]
            self.check(
                name,
                ("C7.8",),
                not late,
                f"{len(late)} of {len(frames)} frames with exposure_time_us after their header time",
                f"{len(late)} frames, e.g. frame {late[0]['frame_id'] if late else ''}",
                {"frames_exposed_after_sending": len(late)},
            )

    def _judge_answers(self) -> None:
        s = self.s
        per_seq: dict[int, list[Message]] = {}
        for r in s.rx:
            m = r.msg
            if m.type is MessageType.ACK:
                per_seq.setdefault(m["acked_seq"], []).append(m)
            elif m.type is MessageType.NAK:
                per_seq.setdefault(m["offending_seq"], []).append(m)
        if self.enough("one answer per frame, naming it", ("C6.10",), len(per_seq), 1, "ACK/NAK"):
            self._judge_one_answer(per_seq)
        cmds = [
            e for e in s.exchanges if e.sent.type_id in [int(t) for t in _HOST_COMMANDS] or not e.sent.intact
        ]
        cmds = [
            e
            for e in cmds
            if e.answer is not None and e.answer.msg.type in (MessageType.ACK, MessageType.NAK)
        ]
        self._latency_check_device("command answer time", ("C7.2",), cmds, COMMAND_REPLY_S)

    def _judge_one_answer(self, per_seq: dict[int, list[Message]]) -> None:
        """C6.10 on the ACK/NAKs received, by the seq they name."""
        s = self.s
        problems = []
        for seq, answers in per_seq.items():
            sent = s.sent.get(seq)
            if sent is None:
                # A damaged frame's NAK names whatever bytes stood where a seq would be (a hint,
                # C6.11): garbage may name any seq.  Any other answer must name a frame we sent.
                hints = all(a.type is MessageType.NAK and a["code"] in _DAMAGE_CODES for a in answers)
                if not hints:
                    problems.append(f"answer to seq {seq} that was never sent")
                continue
            # Such a hint can land on the seq of a frame we did send (the garbage before C1.3's
            # ping names a fixed seq, which the counter reaches in some runs): it is told apart
            # by its damage code and a type that is not that frame's.
            answers = [a for a in answers if not _damage_hint_for_another(a, sent.type_id)]
            if len(answers) > 1:
                problems.append(f"{len(answers)} answers to {sent.label} (seq {seq})")
            for a in answers:
                if a.type is MessageType.ACK:
                    if sent.type_id not in [int(t) for t in _HOST_COMMANDS]:
                        problems.append(f"ACK of {sent.label}")
                    if a["acked_type"] != sent.type_id:
                        problems.append(f"ACK of {sent.label} names type {a['acked_type']:#04x}")
                elif sent.intact and a["offending_type"] != sent.type_id:
                    problems.append(f"NAK of {sent.label} names type {a['offending_type']:#04x}")
        self.check(
            "one answer per frame, naming it",
            ("C6.10",),
            not problems,
            f"{sum(len(v) for v in per_seq.values())} ACK/NAK for {len(s.sent)} frames sent, "
            f"{len(problems)} problems",
            "; ".join(problems[:4]),
        )

    def _latency_check_device(
        self, name: str, clauses: Sequence[str], exchanges: Sequence[_Exchange], limit_s: float
    ) -> None:
        """Host round trip per answer; over the limit, the device-side estimate from the clock fit decides."""
        fit = self.ctx.fit or self._clock_fit()
        host = []
        dev = []
        for e in exchanges:
            if e.latency_us is None or e.attempts != 1 or e.answer is None:
                continue
            host.append(e.latency_us)
            if fit is not None:
                dev.append(e.answer.msg.device_time_us - fit.to_device(e.sent.host_us))
        if not host:
            self.not_run(name, clauses, "no first-attempt ACK/NAK to time")
            return
        limit = limit_s * 1e6
        # An answer is late when its host round trip and (with a clock fit) its device-side time are.
        judged = [min(h, dev[i]) if dev else h for i, h in enumerate(host)]
        over = [i for i, j in enumerate(judged) if j > limit]
        self.check(
            name,
            clauses,
            not over,
            f"{len(host)} answers, host round trip median {statistics.median(host) / 1e3:.2f} ms, "
            f"max {max(host) / 1e3:.2f} ms"
            + (f", device-side max {max(dev) / 1e3:.2f} ms" if dev else "")
            + f" (limit {limit_s * 1e3:g} ms)",
            f"{len(over)} answers later than {limit_s * 1e3:g} ms "
            f"(worst {max(host) / 1e3:.2f} ms round trip)",
            {"max_ms": max(judged) / 1e3, "host_max_ms": max(host) / 1e3},
        )

    def _judge_features(self) -> None:
        s, ctx = self.s, self.ctx
        frames = [r.msg for r in s.rx if r.msg.type is MessageType.FEATURE_FRAME]
        if not self.enough(
            "feature frame contents", ("C4.4", "C4.5", "C2.4"), len(frames), 1, "FEATURE_FRAMEs"
        ):
            return
        w = ctx.window
        problems: list[str] = []
        flags_bad: list[str] = []
        for m in frames[:5000]:
            wins = m["windows"]
            if len(wins) != 1:
                problems.append(f"frame {m['frame_id']}: {len(wins)} windows, configured 1")
                continue
            x = wins[0]
            fl = x["flags"]
            if fl & 0xF0:
                flags_bad.append(f"frame {m['frame_id']}: reserved flag bits {fl:#x}")
            lost = bool(fl & WindowFlags.LOST)
            if lost != (x["m00"] == 0):
                flags_bad.append(f"frame {m['frame_id']}: LOST={lost} with m00={x['m00']}")
            if fl & WindowFlags.SATURATED:
                continue
            if x["m00"] == 0:
                if any(x[k] for k in ("m10", "m01", "m20", "m11", "m02")):
                    problems.append(f"frame {m['frame_id']}: m00 = 0 with non-zero moments")
            else:
                cu, cv = x["m10"] / x["m00"], x["m01"] / x["m00"]
                if not (w["x0"] <= cu < w["x1"] and w["y0"] <= cv < w["y1"]):
                    problems.append(
                        f"frame {m['frame_id']}: centroid ({cu:.1f}, {cv:.1f}) outside the window"
                    )
                if x["m20"] * x["m00"] < x["m10"] ** 2 or x["m02"] * x["m00"] < x["m01"] ** 2:
                    problems.append(f"frame {m['frame_id']}: negative variance")
        stream_none = self._stream_frames()
        frontier = [
            r.msg["frame_id"]
            for r in stream_none
            for x in r.msg["windows"]
            if (x["f_max_u"], x["f_max_v"], x["f_min_u"], x["f_min_v"]) != (NO_POINT,) * 4
        ]
        if frontier:
            problems.append(f"{len(frontier)} frames with frontier points outside 3D mode")
        masked = [
            r.msg["frame_id"]
            for r in stream_none
            for x in r.msg["windows"]
            if x["flags"] & WindowFlags.MASKED
        ]
        if masked:
            flags_bad.append(f"{len(masked)} frames MASKED without a mask")
        self.check(
            "feature frame contents",
            ("C4.4",),
            not problems,
            f"{len(frames)} frames: window counts, moments consistent, frontier 0xFFFF outside 3D mode",
            "; ".join(problems[:3]),
        )
        self.check(
            "window flags",
            ("C4.5", "C2.4"),
            not flags_bad,
            f"{len(frames)} frames: LOST iff m00 = 0, reserved bits 0",
            "; ".join(flags_bad[:3]),
        )
