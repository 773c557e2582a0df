"""The CPV board driver's frame-id tracking: one continuous frame id across device restarts.

A device numbers its frames from 0 after each START (C6.5) in 32 bits.  ``FrameIdTracker.report``
takes each FEATURE_FRAME's device id and host exposure time (s) and gives the id the driver reports:
unwrapped, continuous over the whole run.  A gap in device ids counts its frames in ``dropped``; a
duplicate or older frame counts in ``stale_frames`` and is not reported (None: ids never go back).
A new session (``SessionFrameIds``) starts after an outage: its first frame's id is estimated from
the time since the last frame at the session's frame rate, and the frames lost meanwhile count in
``dropped``.  The counts go into the driver's counters dict.
"""

from __future__ import annotations

from dataclasses import dataclass

_U32 = 0xFFFFFFFF


@dataclass
class SessionFrameIds:
    """The frame ids of one session: the last device id and where the session's ids start."""

    first_frame: bool = True
    last_device_id: int = 0
    unwrapped_id: int = 0
    id_base: int = 0


class FrameIdTracker:
    """The reported frame ids of one board over all its sessions; see the module docstring."""

    def __init__(self, counts: dict[str, int]) -> None:
        self._counts = counts
        self._last_reported: int | None = None
        self._last_host_s = 0.0

    def report(self, session: SessionFrameIds, device_id: int, host_s: float, frame_rate: int) -> int | None:
        """The id to report for device frame ``device_id`` exposed at ``host_s``; None if it is stale."""
        if session.first_frame:
            session.first_frame = False
            session.unwrapped_id = 0
            if self._last_reported is None:
                session.id_base = device_id
                reported = device_id
            else:
                # Frame ids restart after a new START: estimate the outage's losses from the clock.
                lost = max(0, round((host_s - self._last_host_s) * frame_rate) - 1) if frame_rate else 0
                self._counts["dropped"] += lost
                reported = self._last_reported + 1 + lost
                session.id_base = reported
        else:
            step = (device_id - session.last_device_id) & _U32
            if step == 0 or step >= 0x80000000:
                self._counts["stale_frames"] += 1  # a duplicate or an older frame: never go back
                return None
            self._counts["dropped"] += step - 1
            session.unwrapped_id += step
            reported = session.id_base + session.unwrapped_id
        session.last_device_id = device_id
        self._last_reported = reported
        self._last_host_s = host_s
        return reported
