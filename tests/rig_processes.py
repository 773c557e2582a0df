"""Real processes for end-to-end tests: simulated drives behind slcan ptys, and ``gazeloop run`` in a
child process whose progress line tells when its loop is cycling (instead of a sleep)."""

from __future__ import annotations

import contextlib
import os
import pty
import select
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from runtime.config import dump_rig, mock_rig, parse_rig
from sim_backends.links.pty_server import DeviceProcess, spawn_device_process

ROOT = Path(__file__).resolve().parents[1]
STARTUP_DEADLINE_S = 120.0  # configure + activate take ~0.2 s; a loaded machine may take far longer
CAN_RATE_HZ = 500.0  # the slcan pty chain answers a SYNC in ~0.7 ms on this VM: too slow for 1 kHz


def realtime_rig(tmp_path: Path, *, slcan_heads: tuple[str, str] | None = None, boards: str = "sim") -> Path:
    """The mock rig on the real-time clock, written to ``tmp_path/rig.toml``: its boards with scheme
    ``boards``, its heads on the slcan ptys ``slcan_heads`` (then at ``CAN_RATE_HZ``) if given."""
    text = dump_rig(mock_rig()).replace('clock = "virtual"', 'clock = "realtime"')
    text = text.replace("sim://board/", f"{boards}://board/")
    if slcan_heads is not None:
        for view, pty_path in zip(("left", "right"), slcan_heads, strict=True):
            head = f"can://slcan/{pty_path}?sleep_after_open=0"
            text = text.replace(f'head = "sim://head/{view}"', f'head = "{head}"')
        text = text.replace("rate_hz = 1000.0", f"rate_hz = {CAN_RATE_HZ}")
        # A lab sets tight watchdogs (5 cycles, 10 ms at 500 Hz; SDO answers in 0.3 s); beside busy
        # processes this VM's stalls outlast them.  These tests are about stops and unplugs, not
        # the drives' timing: generous bounds.
        for key, lab, generous in (
            ("tpdo_timeout_cycles", "5", "50"),
            ("heartbeat_timeout_s", "0.35", "2.0"),
            ("sdo_timeout_s", "0.3", "2.0"),
            ("state_timeout_s", "1.0", "5.0"),
        ):
            assert f"{key} = {lab}\n" in text, key
            text = text.replace(f"{key} = {lab}\n", f"{key} = {generous}\n")
    parse_rig(text)  # the edits made a valid rig
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


@contextlib.contextmanager
def drives(nodes: str, *options: str) -> Iterator[DeviceProcess]:
    """``gazeloop sim pantilt`` serving ``nodes`` (``"1,2"``) behind an slcan pty, with ``options``."""
    argv = [sys.executable, "-m", "runtime.cli", "sim", "pantilt", "--slcan-pty", "--nodes", nodes, *options]
    with spawn_device_process([*argv, "--stdin-eof-stops"], cwd=ROOT) as proc:
        yield proc


class RunProcess:
    """``gazeloop run`` in a child process, its stderr on a pty so that it draws its progress line."""

    def __init__(self, rig: Path, *extra: str, duration_s: float = 60.0) -> None:
        master, slave = pty.openpty()
        self._master = master
        self.process = subprocess.Popen(
            [sys.executable, "-m", "runtime.cli", "run", str(rig), "--duration", str(duration_s), *extra],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=slave,
            text=True,
        )
        os.close(slave)
        self.err = b""

    def wait_until_cycling(self) -> None:
        """Return once the loop has drawn its progress line (it draws one at its first cycle)."""
        deadline = time.monotonic() + STARTUP_DEADLINE_S
        while b"[gazeloop]" not in self.err:
            assert self.process.poll() is None, self.err.decode(errors="replace")
            assert time.monotonic() < deadline, f"no progress line: {self.err!r}"
            self._read(0.5)

    def _read(self, timeout: float) -> bool:
        ready, _, _ = select.select([self._master], [], [], timeout)
        if not ready:
            return True
        try:
            chunk = os.read(self._master, 4096)
        except OSError:  # EIO: the child closed its end
            return False
        self.err += chunk
        return bool(chunk)

    def finish(self, timeout: float = 60.0) -> tuple[int, str, str]:
        out, _ = self.process.communicate(timeout=timeout)
        while self._read(0.1):
            pass
        os.close(self._master)
        return self.process.returncode, out, self.err.decode(errors="replace")

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
