"""Hand-made records for the CPV suite's checks: a suite on no link, and the messages it judges.

In these records the device clock is the host clock (offset 0, rate 1) unless a test says
otherwise, and a stream's frames are ``PERIOD_US`` apart, each received on the host 1.5 ms after its
exposure (sent 1 ms after it).  A frame "lost on the link" uses its seq but never arrives (a seq
gap); a frame "dropped by the device" is never sent (a frame_id gap, no seq gap).
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable

from firmware_protocol import Message, MessageType, WindowFlags, encode, message
from runtime.conformance.cpv import CpvConformance
from runtime.conformance.cpv.session import _Rx

PERIOD_US = 4000
RATE_HZ = 1_000_000 // PERIOD_US
MASKED, REACQUIRING = int(WindowFlags.MASKED), int(WindowFlags.REACQUIRING)

WINDOW = {
    "flags": 0,
    "m00": 10,
    "m10": 320,
    "m01": 240,
    "m20": 10240,
    "m11": 7680,
    "m02": 5760,
    "f_max_u": 0xFFFF,
    "f_max_v": 0xFFFF,
    "f_min_u": 0xFFFF,
    "f_min_v": 0xFFFF,
}


class NoLink:
    """A link that is never read or written: the records are judged as they are."""

    name = "record"


def suite_with(*msgs: Message) -> CpvConformance:
    """A suite whose record holds ``msgs`` (and their bytes), received 1 ms apart."""
    suite = CpvConformance(NoLink())
    suite.s.rx = [_Rx(1000 * i, m) for i, m in enumerate(msgs)]
    suite.s.raw = bytearray(b"".join(encode(m) for m in msgs))
    return suite


def suite_received(received: Iterable[tuple[int, Message]]) -> CpvConformance:
    """A suite at ``RATE_HZ`` whose record is ``received``: (host time us, message), in order."""
    suite = CpvConformance(NoLink())
    suite.s.rx = [_Rx(host_us, m) for host_us, m in received]
    suite.ctx.rate_hz = RATE_HZ
    return suite


def frame(fid: int, seq: int, *, flags: int = 0, exposure_us: int | None = None) -> Message:
    """FEATURE_FRAME ``fid``, exposed ``fid`` periods after 0 (or at ``exposure_us``), sent 1 ms later."""
    exposure = PERIOD_US * fid if exposure_us is None else exposure_us
    return message(
        MessageType.FEATURE_FRAME,
        seq=seq,
        device_time_us=exposure + 1000,
        frame_id=fid,
        exposure_time_us=exposure,
        windows=[WINDOW | {"flags": flags}],
    )


def stream(
    fids: Iterable[int],
    *,
    first_seq: int = 0,
    link_lost: Collection[int] = (),
    flags: Callable[[int], int] = lambda fid: 0,
) -> list[tuple[int, Message]]:
    """The frames ``fids`` (one seq each, from ``first_seq``) as received, 1.5 ms after exposure;
    those in ``link_lost`` never arrive.  Ids left out of ``fids`` were dropped by the device."""
    out = []
    for k, fid in enumerate(fids):
        if fid not in link_lost:
            out.append((PERIOD_US * fid + 1500, frame(fid, first_seq + k, flags=flags(fid))))
    return out


def status(seq: int, time_us: int, *, dropped: int = 0) -> Message:
    """A STATUS sent at device time ``time_us`` while streaming."""
    return message(
        MessageType.STATUS,
        seq=seq,
        device_time_us=time_us,
        state=2,
        rx_crc_errors=0,
        rx_framing_errors=0,
        frames_dropped=dropped,
        naks_sent=0,
        overruns=0,
    )


def add_pongs(suite: CpvConformance, *exchanges: tuple[int, int, int, int]) -> None:
    """Put the TIME_PONGs of ``exchanges`` (t0 host send, t3 host receipt, device rx, device tx) first
    in the record, and their pings among those the suite sent."""
    pongs: list[_Rx] = []
    for k, (t0, t3, rx, tx) in enumerate(exchanges):
        msg = message(
            MessageType.TIME_PONG, seq=60000 + k, device_time_us=tx, host_time_us=t0, device_rx_time_us=rx
        )
        pongs.append(_Rx(t3, msg))
        suite.s.pings[t0] = t0
    suite.s.rx[:0] = pongs


def flags_of(*, masked: Collection[int] = (), reacquiring: Collection[int] = ()) -> Callable[[int], int]:
    """Window flags by frame id: MASKED on the ids in ``masked``, REACQUIRING on those in ``reacquiring``."""
    return lambda fid: (MASKED if fid in masked else 0) | (REACQUIRING if fid in reacquiring else 0)
