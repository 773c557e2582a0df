"""The CPV conformance suite against ``gazeloop sim cpv --tcp`` at the board's default frame rate.

The board runs in a child process, as a user runs it, and the host opens it as
``serial://socket://127.0.0.1:PORT`` (pyserial's socket:// handler).  Nothing is
slowed down: the suite streams at the 1 kHz the board declares, for the CLI's
default 2 s.

The host read pyserial's socket:// port one byte per call (its ``in_waiting`` is 0
or 1), fell behind a 1 kHz board and failed 15 clauses; this is the test of that.
Its logic is held to every host-testable clause; its timing clauses are judged
(tests/conformance_policy.py): at 1 kHz each frame must start leaving within
0.75 ms of being ready (C7.4), and a process at normal priority on a 2-CPU
machine beside two CPU-bound ones is often woken 5-20 ms late.  The board serves
at SCHED_FIFO priority (``--priority``) all the same, as a real board has its own
CPU, so that a quiet or a lab machine measures its timing too.
"""

from __future__ import annotations

import sys
from pathlib import Path

from runtime.conformance import run_cpv_conformance
from sim_backends.cpv_firmware import DEFAULT_MAX_FRAME_RATE_HZ
from sim_backends.links.pty_server import spawn_device_process
from tests.conformance_policy import assert_sim_conforms

REPO = Path(__file__).resolve().parents[1]
BOARD = [sys.executable, "-m", "sim_backends.cpv_firmware", "--tcp", "127.0.0.1:0", "--stdin-eof-stops"]


def test_tcp_board_passes_every_host_testable_clause_at_its_default_rate() -> None:
    with spawn_device_process([*BOARD, "--priority", "10", "seed=3"], cwd=REPO) as board:
        assert board.path.startswith("socket://127.0.0.1:")
        report = run_cpv_conformance(f"serial://{board.path}", duration_s=2.0)
    assert_sim_conforms(report)
    assert report.properties["max frame rate"] == f"{DEFAULT_MAX_FRAME_RATE_HZ} Hz"  # the default
