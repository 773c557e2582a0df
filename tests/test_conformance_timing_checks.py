"""The CPV suite's timing checks, each failed and passed on hand-made records with injected times.

Against a live simulator the timing clauses are only required to be judged (a busy machine really
makes the simulator late: tests/conformance_policy.py), so their logic is tested here: the frame
rate and the share of frames delivered (C7.4), the heartbeat (C7.6), the pong reply time (C7.3),
the clock fit's residual (C9.1, C9.2), mask and reacquire timing (C7.7) apart from whether the
command took effect at all (C6.7), and C6.5's first frame id after a late ACK.
"""

from __future__ import annotations

import pytest

from firmware_protocol import MessageType, message
from runtime.conformance import Status, format_table
from runtime.conformance.cpv import CpvConformance
from runtime.conformance.cpv.masks import reacquire_effect
from runtime.conformance.cpv.session import _Exchange, _Rx, _Sent
from tests.cpv_records import (
    MASKED,
    REACQUIRING,
    add_pongs,
    flags_of,
    frame,
    status,
    stream,
    suite_received,
)

# ---------------------------------------------------------------- C7.4 frame rate


@pytest.mark.parametrize(
    ("period_us", "drop_every", "ok", "problem"),
    [
        (4000, 0, True, ""),
        (4100, 0, False, "mean period 4100.0 us"),  # 2.5 % slow
        (4000, 6, False, "the device sent only 83.4% of the frames it captured"),  # 50 of 301
    ],
    ids=["on-rate", "slow", "dropping"],
)
def test_frame_rate_judges_the_period_and_the_frames_delivered(
    period_us: int, drop_every: int, ok: bool, problem: str
) -> None:
    # 1.2 s of frames; the device never sends every ``drop_every``-th one (a frame_id gap, no seq gap).
    fids = [f for f in range(301) if not drop_every or f % drop_every != 5]
    frames = [frame(f, seq, exposure_us=period_us * f) for seq, f in enumerate(fids)]
    suite = suite_received((m["exposure_time_us"] + 1500, m) for m in frames)
    suite.ctx.clean_window = (0, len(frames))
    suite._judge_rate()
    verdict = suite.report.verdict("C7.4")
    assert verdict.status is (Status.PASS if ok else Status.FAIL), format_table(suite.report)
    assert f"period mean {period_us:.1f} us" in verdict.measured and "worst 1-s mean" in verdict.measured
    assert problem in verdict.message


def test_frames_lost_on_the_link_are_not_frames_the_device_failed_to_send() -> None:
    # Every 6th frame lost on the link (seq gaps): C3.3's business; the device sent them all.
    suite = suite_received(stream(range(301), link_lost={f for f in range(301) if f % 6 == 5}))
    suite.ctx.clean_window = (0, len(suite.s.rx))
    suite._judge_rate()
    verdict = suite.report.verdict("C7.4")
    assert verdict.status is Status.PASS, format_table(suite.report)
    assert "0 dropped by the device, 50 lost on the link" in verdict.measured


# ---------------------------------------------------------------- C7.6 heartbeat


@pytest.mark.parametrize(
    ("late_gap_ms", "late_status_lost", "ok"),
    [(50, False, True), (150, False, False), (150, True, True)],
    ids=["every-50-ms", "150-ms-gap", "gap-around-a-status-lost-on-the-link"],
)
def test_heartbeat_judges_the_longest_gap_between_two_status(
    late_gap_ms: int, late_status_lost: bool, ok: bool
) -> None:
    # STATUS every 50 ms while streaming, then one ``late_gap_ms`` later; when the STATUS between
    # was lost on the link (its seq is missing), that interval is not the device's to answer for.
    times = [50_000 * k for k in range(6)] + [250_000 + 1000 * late_gap_ms]
    seqs = [0, 1, 2, 3, 4, 5, 7 if late_status_lost else 6]
    suite = suite_received((t + 500, status(seq, t)) for seq, t in zip(seqs, times, strict=True))
    suite.ctx.stream_segments = [(0, len(times) - 1)]
    suite._judge_heartbeat()
    verdict = suite.report.verdict("C7.6")
    assert verdict.status is (Status.PASS if ok else Status.FAIL), format_table(suite.report)
    longest = late_gap_ms if not late_status_lost else 50
    assert f"max {longest:.1f} ms (limit 100 ms)" in verdict.measured
    assert verdict.checks[0].values == {"streaming_max_ms": longest}  # for benchmarks/conformance_timing.py


# ---------------------------------------------------------------- C7.3 pong, C9 clock fit


def _exchanges(n: int, *, reply_us: int = 100, first_us: int = 1_000_000) -> list[tuple[int, int, int, int]]:
    """``n`` pings 20 ms apart from ``first_us``, 300 us there and back on the link, each answered
    ``reply_us`` after its reception: (t0, t3, device rx, device tx)."""
    out = []
    for k in range(n):
        t0 = first_us + 20_000 * k
        rx = t0 + 150
        out.append((t0, rx + reply_us + 150, rx, rx + reply_us))
    return out


@pytest.mark.parametrize(("slow_reply_us", "ok"), [(4000, True), (6000, False)])
def test_pong_reply_time_is_the_device_rx_to_tx_span(slow_reply_us: int, ok: bool) -> None:
    suite = suite_received([])
    add_pongs(suite, *_exchanges(10), *_exchanges(1, reply_us=slow_reply_us, first_us=1_200_000))
    suite._judge_timesync()
    verdict = suite.report.verdict("C7.3")
    assert verdict.status is (Status.PASS if ok else Status.FAIL), format_table(suite.report)
    assert f"max {slow_reply_us} us (limit 5000 us)" in verdict.measured


def test_clock_fit_fails_a_reception_stamped_before_the_ping_was_sent() -> None:
    exchanges = _exchanges(12)
    suite = suite_received([])
    add_pongs(suite, *exchanges)
    suite._judge_timesync()
    assert suite.report.verdict("C9.2").status is Status.PASS, format_table(suite.report)
    # The same, but one ping's reception (and pong) stamped 2.5 ms before the host sent the ping: a
    # device that read its clock, was descheduled and only then read the ping.
    t0, t3, _, _ = exchanges[6]
    exchanges[6] = (t0, t3, t0 - 2500, t0 - 2500)
    suite = suite_received([])
    add_pongs(suite, *exchanges)
    suite._judge_timesync()
    for cid in ("C9.1", "C9.2"):
        verdict = suite.report.verdict(cid)
        assert verdict.status is Status.FAIL and "residual rms" in verdict.message, format_table(suite.report)


# ---------------------------------------------------------------- C7.7 / C6.7 mask


def _mask_suite(first_masked: int | None) -> tuple[CpvConformance, list[_Rx]]:
    """MASK_UPDATE applies_from 20, sent at host 60 ms (frame 15) with a 1 ms round trip measured;
    frames 16..40 follow, MASKED from ``first_masked`` on."""
    masked = range(first_masked, 41) if first_masked is not None else ()
    suite = suite_received(stream(range(10, 41), flags=flags_of(masked=masked)))
    add_pongs(suite, (1000, 2000, 1500, 1500), (30_000, 31_000, 30_500, 30_500))
    since = next(i for i, r in enumerate(suite.s.rx) if r.host_us > 60_000)
    return suite, suite.s.rx[since:]


@pytest.mark.parametrize(
    ("first_masked", "applied", "in_time"),
    [(20, True, True), (22, True, True), (25, True, False), (None, False, False)],
    ids=["on-time", "at-the-limit", "3-frames-late", "never"],
)
def test_a_late_mask_fails_its_timing_not_its_effect(
    first_masked: int | None, applied: bool, in_time: bool
) -> None:
    suite, frames = _mask_suite(first_masked)
    sent = _Sent(1, int(MessageType.MASK_UPDATE), 60_000, True, "MASK_UPDATE")
    suite._judge_mask(sent, 20, frames)
    table = format_table(suite.report)
    assert suite.report.verdict("C6.7").status is (Status.PASS if applied else Status.FAIL), table
    assert suite.report.verdict("C7.7").status is (Status.PASS if in_time else Status.FAIL), table
    assert "latest allowed 22" in suite.report.verdict("C7.7").measured, table


def test_a_mask_that_lapses_fails_its_effect() -> None:
    suite = suite_received(stream(range(10, 41), flags=flags_of(masked=set(range(20, 41)) - {30})))
    sent = _Sent(1, int(MessageType.MASK_UPDATE), 60_000, True, "MASK_UPDATE")
    suite._judge_mask(sent, 20, suite.s.rx[6:])
    verdict = suite.report.verdict("C6.7")
    assert verdict.status is Status.FAIL and "not MASKED on [30]" in verdict.message, verdict


# ---------------------------------------------------------------- C7.7 / C6.7 reacquire


def _reacquire(link_lost: set[int], reacquiring: int, *, masked_until: int = 30) -> CpvConformance:
    """REACQUIRE sent at host 122.5 ms, between frames 30 and 31 (exposed at 120 and 124 ms), frames
    20..45 MASKED up to ``masked_until`` and REACQUIRING on ``reacquiring``.  One ping took 10 ms
    there and back: the reception bound lies 10 ms after the send, past frames 31..33, so the
    deadline is frame 36."""
    flags = flags_of(masked=range(20, masked_until + 1), reacquiring=(reacquiring,))
    suite = suite_received(stream(range(20, 46), link_lost=link_lost, flags=flags))
    add_pongs(suite, (0, 10_000, 5000, 5000), (100_000, 100_200, 100_100, 100_100))
    since = next(i for i, r in enumerate(suite.s.rx) if r.host_us > 122_500)
    sent = _Sent(1, int(MessageType.REACQUIRE), 122_500, True, "REACQUIRE")
    frames = [r for r in suite.s.rx[since:] if r.msg.type is MessageType.FEATURE_FRAME]
    suite._judge_reacquire(sent, since, 30, frames, masked=True)
    return suite


def test_reacquire_in_time_passes_both_clauses() -> None:
    report = _reacquire(set(), 31).report
    assert report.verdict("C6.7").status is Status.PASS, format_table(report)
    assert report.verdict("C7.7").status is Status.PASS, format_table(report)
    assert (
        "latest allowed 37" in report.verdict("C7.7").measured
    )  # G = 35: the first exposed more than a period after the reception


def test_reacquire_late_fails_its_timing_not_its_effect() -> None:
    report = _reacquire(set(), 40, masked_until=39).report
    assert report.verdict("C6.7").status is Status.PASS, format_table(report)
    assert report.verdict("C7.7").status is Status.FAIL, format_table(report)
    assert "MASKED after frame 37" in report.verdict("C7.7").message
    timing = next(c for c in report.checks if c.name == "REACQUIRE timing")
    assert timing.values == {"reacquire_lateness_frames": 5}  # frame 40, 5 after frame 35 (C7.7: G = 35)


def test_reacquire_that_never_drops_the_mask_fails_both() -> None:
    report = _reacquire(set(), 31, masked_until=45).report
    assert report.verdict("C6.7").status is Status.FAIL, format_table(report)
    assert report.verdict("C7.7").status is Status.FAIL, format_table(report)


def test_a_reacquiring_frame_lost_on_the_link_is_not_a_missing_reacquire() -> None:
    # Frame 31, the one REACQUIRE reset (REACQUIRING, no mask), is lost to a damaged byte; frames
    # 32 and 33 were also exposed before the reception bound, so counting from the bound alone
    # (frame 34 on, all received, none REACQUIRING) took the lost frame for a missing REACQUIRE.
    suite = _reacquire({31}, 31)
    report, table = suite.report, format_table(suite.report)
    effect = next(c for c in report.checks if c.name == "REACQUIRE applied")
    assert effect.status is Status.NOT_RUN and "frames from 31 on" in effect.message, table
    timing = next(c for c in report.checks if c.name == "REACQUIRE timing")
    assert timing.status is Status.PASS and "in effect by frame 32" in timing.measured, table
    assert not report.failed_clauses(), table


def _reacquire_unmasked(fids: range | list[int], link_lost: set[int], reacquiring: set[int], minor: int):
    """REACQUIRE sent between frames 30 and 31 with no mask in force, judged for a device of protocol
    1.``minor``; the frames ``fids`` sent (the others dropped by the device), ``link_lost`` lost on
    the link, REACQUIRING on ``reacquiring``."""
    flags = flags_of(reacquiring=reacquiring)
    suite = suite_received(stream(fids, link_lost=link_lost, flags=flags))
    suite.ctx.caps = {"protocol_major": 1, "protocol_minor": minor}
    add_pongs(suite, (0, 10_000, 5000, 5000), (100_000, 100_200, 100_100, 100_100))
    since = next(i for i, r in enumerate(suite.s.rx) if r.host_us > 122_500)
    sent = _Sent(1, int(MessageType.REACQUIRE), 122_500, True, "REACQUIRE")
    frames = [r for r in suite.s.rx[since:] if r.msg.type is MessageType.FEATURE_FRAME]
    suite._judge_reacquire(sent, since, 30, frames, masked=False)
    return next(c for c in suite.report.checks if c.name == "REACQUIRE applied")


_DROPPED_31 = [*range(20, 31), *range(32, 46)]  # the device dropped frame 31, the one REACQUIRE reset


def test_a_1_1_device_carries_a_dropped_frames_reacquiring_to_the_next_it_sends() -> None:
    assert _reacquire_unmasked(_DROPPED_31, set(), {32}, minor=1).status is Status.PASS
    missing = _reacquire_unmasked(_DROPPED_31, set(), set(), minor=1)
    assert missing.status is Status.FAIL and "dropped by the device" in missing.measured, missing
    assert missing.message == "none of frames 32..45 carries REACQUIRING" and "C4.5" in missing.clause_ids


def test_a_missing_reacquiring_is_not_judged_across_a_link_loss_or_from_a_1_0_device() -> None:
    lost = _reacquire_unmasked(range(20, 46), {31}, set(), minor=1)  # 31 sent, lost on the link
    assert lost.status is Status.NOT_RUN, lost
    older = _reacquire_unmasked(_DROPPED_31, set(), set(), minor=0)  # 1.0: no carry
    assert older.status is Status.NOT_RUN, older


def test_reacquire_effect_without_a_mask_needs_an_unbroken_run_of_frames() -> None:
    # No mask in force: only REACQUIRING shows the effect; a missing frame may have carried it.
    assert reacquire_effect(30, [(31, 0), (32, REACQUIRING)], masked=False) == (31, 32, True, ())
    assert reacquire_effect(30, [(31, 0), (33, 0), (34, 0)], masked=False) == (31, None, False, ())
    assert reacquire_effect(30, [(31, 0), (32, 0)], masked=False) == (32, None, False, ())
    # With one, the first frame without it is where it took effect, and MASKED ones came before.
    assert reacquire_effect(30, [(31, MASKED), (33, 0), (34, MASKED)], masked=True) == (31, 33, False, (34,))


# ---------------------------------------------------------------- C6.5 first frame id


@pytest.mark.parametrize(("first_id", "ok"), [(0, True), (2, True), (40, False)])
def test_first_frame_id_allows_the_frames_a_late_device_dropped(first_id: int, ok: bool) -> None:
    # START sent at host 1 ms and received at once; the device (starved of CPU) sends its ACK only at
    # 12 ms and drops frames 0 and 1 (exposed at 5 and 9 ms) as stale; frame 2 (13 ms) arrives at
    # 14.5 ms.  Up to 4 frames fit between the send and that arrival: an id of 2 is frames dropped,
    # one of 40 a frame counter START did not reset.
    ack = message(MessageType.ACK, seq=0, device_time_us=12_000, acked_seq=9, acked_type=MessageType.START)
    first = frame(first_id, 1, exposure_us=13_000)
    suite = suite_received([(12_500, ack), (14_500, first)])
    sent = _Sent(9, int(MessageType.START), 1000, True, "START")
    ex = _Exchange("START", sent, suite.s.rx[0], 1, 0, 1000)
    suite._first_frame_check(ex, 0, "first FEATURE_FRAME after START")
    verdict = suite.report.verdict("C6.5")
    assert verdict.status is (Status.PASS if ok else Status.FAIL), format_table(suite.report)
    assert suite.report.verdict("C7.5").status is Status.PASS  # 1 ms after the ACK on the device clock
