"""Conformance of a CPV vision board to firmware_protocol/SPEC.md, tested from the host over its link.

``run_cpv_conformance(address)`` opens the byte link (``drivers.cpv_link``),
plays the host's side of a session and probes the device, and returns a
``ConformanceReport`` with one verdict per numbered clause of SPEC.md.
Clauses the host cannot test (they bind the host, or need a reset or an
internal fault) are reported as "not testable from host" with the reason.

How the run is organised, and why:

* Everything the device sends is recorded with the host time it arrived,
  in stream order; most clauses are judged afterwards on that record, so a
  check never races the stream.
* A clause passes only on evidence from the device.  The record holds only
  messages of device-to-host types: a host-to-device type coming back (a
  link that echoes the host's frames) is a C3.2 violation, reported and
  kept out of every other judgement.  A check with too little evidence
  (no frame, one frame where a step between two is judged, no CAPABILITIES
  to take the version from) is NOT_RUN with the reason, never PASS, and
  what a check reports as measured is only what it measured.
* Link damage is judged once, by the link-integrity clauses (C1.1, C2.1,
  C2.2 for frames that did not decode, C3.3 for frames lost from the
  device's sequence numbers).  Every other clause is judged only on the
  intact evidence (an interval is measured only between two frames with no
  seq gap), and commands and probes are resent as C8.2 says when their
  answer does not come.  So a noisy link fails the link clauses and not,
  by accident, the mask or the heartbeat clause.
* What the device does is judged apart from when it does it: lateness fails
  the clauses of its real-time behaviour (``TIMING_CLAUSES``: section 7,
  and C9.1/C9.2 on its timestamps), and no other.  A mask applied three
  frames late fails C7.7, not C6.7; a first frame id above 0 after START is
  checked against the frames the host clock says the device could have
  captured, not against the time on the device's (late) ACK.
* The probes of refused frames (bad CRC, unknown type, oversized,
  truncated, other major version, ...) are sent while the device streams,
  because C6.11 says they change nothing: the stream must go on unbroken
  (frame ids +1, STATUS still STREAMING, the refusals counted in STATUS).
* Times: answer latencies are measured on the host clock (an upper bound
  of the device's own reply time: it includes the link both ways); where
  that bound exceeds a limit the device-side estimate from the clock fit
  (C9.2) decides.  Frame rate, jitter and heartbeat are measured on the
  device's own timestamps, which the link does not disturb.

The package, a module a job: ``session`` (the host's side of the link and the record),
``frames`` (probe frames), ``base`` (the run's state and its checks), the clause groups
``state_machine``, ``streaming``, ``probes``, ``masks``, ``raw_frames``, ``integrity`` and
``clocksync``, ``runner`` (``CpvConformance``, ``run_link_conformance``, ``run_cpv_conformance``)
and ``cli`` (``main``).
"""

from runtime.conformance.cpv.base import SUITE_NAME, TIMING_CLAUSES, UNTESTABLE
from runtime.conformance.cpv.cli import main
from runtime.conformance.cpv.frames import raw_frame
from runtime.conformance.cpv.runner import CpvConformance, run_cpv_conformance, run_link_conformance
from runtime.conformance.cpv.session import SuiteAbort
from runtime.conformance.cpv.streaming import MIN_DELIVERED_FRACTION

__all__ = [
    "MIN_DELIVERED_FRACTION",
    "SUITE_NAME",
    "TIMING_CLAUSES",
    "UNTESTABLE",
    "CpvConformance",
    "SuiteAbort",
    "main",
    "raw_frame",
    "run_cpv_conformance",
    "run_link_conformance",
]
