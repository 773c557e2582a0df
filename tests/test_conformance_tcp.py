"""The CPV conformance suite against ``gazeloop sim cpv --tcp`` at the board's default frame rate.

The board runs in a child process, as a user runs it, and the host opens it as
``serial://socket://127.0.0.1:PORT`` (pyserial's socket:// handler).  Nothing is
slowed down: the suite streams at the 1 kHz the board declares, for the CLI's
default 2 s.

At 1 kHz each frame must start leaving within 0.75 ms of being ready (C7.4), and
a process at normal priority on a 2-CPU machine beside two CPU-bound ones is
often woken 5-20 ms late: the board then drops 10-50 % of its frames, over a
pty as over TCP, and C7.4 fails at 10 %.  So the board serves at SCHED_FIFO
priority (``--priority``), as a real board has its own CPU; where the OS refuses
it, the board serves at normal priority and needs a machine that is not that busy.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from firmware_protocol import CLAUSES
from runtime.conformance import UNTESTABLE, Status, format_table, run_cpv_conformance
from sim_backends.cpv_firmware import DEFAULT_MAX_FRAME_RATE_HZ
from sim_backends.links.pty_server import spawn_device_process

REPO = Path(__file__).resolve().parents[1]
BOARD = [sys.executable, "-m", "sim_backends.cpv_firmware", "--tcp", "127.0.0.1:0", "--stdin-eof-stops"]


def test_tcp_board_passes_every_host_testable_clause_at_its_default_rate() -> None:
    with spawn_device_process([*BOARD, "--priority", "10", "seed=3"], cwd=REPO) as board:
        assert board.path.startswith("socket://127.0.0.1:")
        fifo = os.sched_getscheduler(board.pid) == os.SCHED_FIFO
        report = run_cpv_conformance(f"serial://{board.path}", duration_s=2.0)
    scheduling = "board at SCHED_FIFO 10" if fifo else "board at normal priority (SCHED_FIFO refused)"
    assert report.passed, f"{scheduling}\n{format_table(report)}"
    verdicts = {v.clause_id: v for v in report.verdicts()}
    assert list(verdicts) == [c.id for c in CLAUSES]
    for clause, verdict in verdicts.items():
        expected = Status.NOT_TESTABLE if clause in UNTESTABLE else Status.PASS
        assert verdict.status is expected, (clause, verdict.message)
    assert f"{DEFAULT_MAX_FRAME_RATE_HZ} Hz" in verdicts["C7.4"].measured  # streamed at the default
