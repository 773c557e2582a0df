"""The suite is tested too: a simulated board with one injected fault fails exactly the clauses it should.

Each board runs in a child process on a pty (``spawn_pty_device``), built by the factories below
from string options: ``FaultyDevice`` keys (``corrupt=``, ``drop=``) wrap the sim firmware, the
rest go to ``make_device``.  Faults are seeded; the assertions are on the set of failed clauses:
the expected ones, and of the rest only timing clauses, which a simulator starved of CPU may miss
(tests/conformance_policy.py).  A timing fault (the slow link, the drifting clock) must still fail
its clause.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from firmware_protocol import Message, MessageType, NakCode
from runtime.conformance import ConformanceReport, run_cpv_conformance
from sim_backends.cpv_firmware import SimCpvFirmware, make_device
from sim_backends.links.faults import FaultyDevice
from sim_backends.links.pty_server import spawn_pty_device
from tests.conformance_policy import assert_fails_exactly

REPO = Path(__file__).resolve().parents[1]
BASE = ("frame_rate=250", "seed=5")
_FAULT_KEYS = {"corrupt", "drop", "truncate", "duplicate", "byte_drop"}


def faulty_sim(*args: str) -> FaultyDevice:
    """The sim firmware behind a ``FaultyDevice``: ``corrupt=1e-4 drop=0.02 ...`` plus sim options."""
    faults = {k: float(v) for k, _, v in (a.partition("=") for a in args) if k in _FAULT_KEYS}
    rest = [a for a in args if a.partition("=")[0] not in _FAULT_KEYS]
    return FaultyDevice(make_device(*rest), seed=11, **faults)


class _MaskIgnoringFirmware(SimCpvFirmware):
    """Accepts MASK_UPDATE (validated, NAKed when bad) but never applies it: a bug only C6.7/C7.7 see."""

    def receive(self, data: bytes, now: float) -> None:
        super().receive(data, now)
        for window in self._masks:
            window.pending.clear()  # forget every accepted mask before a frame can use it


def mask_ignoring_sim(*args: str) -> SimCpvFirmware:
    """The sim firmware with MASK_UPDATE ignored (same options as ``make_device``)."""
    dev = make_device(*args)
    dev.__class__ = _MaskIgnoringFirmware
    return dev


class _UnfinishedV11Firmware(SimCpvFirmware):
    """Declares protocol 1.1 but keeps 1.0 habits: a stale hello_seq, intact refusals left uncounted,
    raw captures in CONFIGURED numbered as the next streamed frame, a HELLO whose protocol_major
    disagrees with its header refused as another version."""

    def _refuse(self, msg: Message, d: float, code: NakCode) -> None:
        if msg.type is MessageType.HELLO and code is NakCode.BAD_VALUE:  # its protocol_major disagreed
            code = NakCode.UNSUPPORTED_VERSION
        super()._refuse(msg, d, code)

    def _queue_answer(self, d: float, kind: Any, fields: dict[str, Any], *, force: bool = False) -> None:
        if kind == MessageType.CAPABILITIES:
            fields = {**fields, "hello_seq": (fields["hello_seq"] + 1) & 0xFFFF}
        super()._queue_answer(d, kind, fields, force=force)

    def _refuse_intact(self, d: float, seq: int, type_id: int, code: NakCode) -> None:
        self._nak(d, seq, type_id, code)

    def _queue_raw(self, binary: Any, frame_id: int, ready: float) -> None:
        super()._queue_raw(binary, self._next_frame_id, ready)


def unfinished_v11_sim(*args: str) -> SimCpvFirmware:
    """The sim firmware without its 1.1 duties (same options as ``make_device``)."""
    dev = make_device(*args)
    dev.__class__ = _UnfinishedV11Firmware
    return dev


def _run(factory: str, *args: str, rate: float | None = None) -> ConformanceReport:
    with spawn_pty_device(factory, *args, rate=rate, cwd=REPO) as dev:
        return run_cpv_conformance(f"serial://{dev.path}", duration_s=0.6)


@pytest.mark.parametrize(
    ("factory", "args", "rate", "expected"),
    [
        # Bit flips on the device->host stream: frames fail their CRC and vanish from the seq.
        (
            "tests.test_conformance_faults:faulty_sim",
            ("corrupt=1e-4",),  # ~10 damaged frames a run; the suite resends what a damaged answer
            None,  # left unanswered, so only the stream's clauses fail
            {"C1.1", "C2.1", "C2.2", "C3.3"},
        ),
        # Whole frames lost on the link: only the sequence numbers show it (resends cover answers).
        ("tests.test_conformance_faults:faulty_sim", ("drop=0.02",), None, {"C3.3"}),
        # A firmware that ignores MASK_UPDATE: only the mask clauses.
        ("tests.test_conformance_faults:mask_ignoring_sim", (), None, {"C6.7", "C7.7"}),
        # A link too slow for the declared rate: the device drops (and counts) frames: the rate
        # clause (and at times C7.3: a TIME_PONG can wait behind a feature frame already on the
        # wire, ~8 ms at 12.5 kB/s, past C7.3's 5 ms).
        ("sim_backends.cpv_firmware:make_device", (), 12500.0, {"C7.4"}),
        # A device clock 2 % fast (an MCU left on its untrimmed internal RC oscillator): the clock
        # clause.  A clock nearer the 100 ppm limit is out of spec too, but C7.8 fails a clock only
        # beyond 100 ppm + 3 sigma, and 0.6 s of pings from a loaded host resolve the rate only to
        # ±1000 ppm at worst (3 of 30 runs beside two busy processes did not fail a 0.2 % clock).
        ("sim_backends.cpv_firmware:make_device", ("drift_ppm=20000",), None, {"C7.8"}),
        # A 1.1 board with 1.0 habits: CAPABILITIES names the wrong HELLO (C6.10), refusals of intact
        # frames are not counted by code (C6.11), a raw capture in CONFIGURED takes a stream frame id
        # (C6.8), a HELLO disagreeing with its header's version is refused as another version (C6.2).
        (
            "tests.test_conformance_faults:unfinished_v11_sim",
            (),
            None,
            {"C6.2", "C6.8", "C6.10", "C6.11"},
        ),
    ],
    ids=["corrupt", "drop", "mask-ignored", "slow-link", "clock-drift", "unfinished-1.1"],
)
def test_injected_fault_fails_exactly_its_clauses(
    factory: str, args: tuple[str, ...], rate: float | None, expected: set[str]
) -> None:
    assert_fails_exactly(_run(factory, *BASE, *args, rate=rate), expected)
