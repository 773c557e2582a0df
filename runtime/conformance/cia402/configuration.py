"""Step 1: NMT reset and boot-up (D1.1), identity (D2), the host's configuration by SDO, each value
read back (D3), the heartbeat at that period (D1.2) and through the NMT states (D1.3)."""

from __future__ import annotations

import itertools
import statistics
import time

from drivers.cia402.statemachine import POLL_S
from runtime.conformance.cia402.harness import NodeSuiteBase
from runtime.conformance.cia402.objects import (
    CSP_SUPPORTED_BIT,
    HB_BOOT_UP,
    HB_OPERATIONAL,
    HB_PRE_OPERATIONAL,
    HB_STOPPED,
    MODE_CSP,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_START,
    NMT_STOP,
    interpolation_period,
)
from runtime.conformance.cia402_clauses import (
    BOOT_UP_S,
    FAULT_STEP_COUNTS,
    HEARTBEAT_INTERVALS,
    HEARTBEAT_MAX_FACTOR,
    HEARTBEAT_MEAN_TOLERANCE,
    HEARTBEAT_SLACK_S,
    NMT_STATE_PERIODS,
    STATE_TRANSITION_S,
)


class ConfigurationSteps(NodeSuiteBase):
    """Step 1 of ``Cia402Conformance``."""

    # 1 ---------------------------------------------------------------- NMT, identity, configuration

    def _boot_up(self) -> None:
        with self.step("boot-up after NMT reset communication", ("D1.1",)):
            mark = len(self.rec.heartbeats)
            sent = time.time()
            self.nmt(NMT_RESET_COMMUNICATION)
            self.rec.wait_for(lambda: self.rec.first_state(mark, HB_BOOT_UP) is not None, BOOT_UP_S)
            at = self.rec.first_state(mark, HB_BOOT_UP)
            self.check(
                "boot-up after NMT reset communication",
                ("D1.1",),
                at is not None,
                f"boot-up {(at - sent) * 1e3:.1f} ms after reset communication"
                if at is not None
                else f"no boot-up within {BOOT_UP_S:g} s",
                f"no boot-up message within {BOOT_UP_S:g} s of NMT reset communication",
            )

    def _identity(self) -> None:
        with self.step("device type", ("D2.1",)):
            device_type = self.read(0x1000)
            self.report.properties["device type"] = f"0x{device_type:08X}"
            profile = device_type & 0xFFFF
            self.check(
                "device type",
                ("D2.1",),
                profile == 0x0192,
                f"0x1000 = 0x{device_type:08X} (profile {profile},"
                f" additional information 0x{device_type >> 16:04X})",
                f"device profile {profile}, not 402",
            )
        with self.step("identity object", ("D2.2",)):
            count = self.read(0x1018, 0)
            names = ("vendor", "product", "revision", "serial")
            values = [f"{name} 0x{self.read(0x1018, i):08X}" for i, name in enumerate(names[:count], 1)]
            text = ", ".join(values)
            self.report.properties["identity"] = text
            self.check(
                "identity object",
                ("D2.2",),
                count >= 4,
                f"0x1018 sub 0 = {count}: {text}",
                f"0x1018 has {count} entries, not 4",
            )

    def _configure(self) -> None:
        opts = self.options
        with self.step("CSP mode", ("D3.1",)):
            modes = self.read(0x6502)
            if not modes & CSP_SUPPORTED_BIT:
                self.check(
                    "CSP mode", ("D3.1",), False, f"0x6502 = 0x{modes:08X}", "0x6502 bit 7 (CSP) is clear"
                )
            else:
                self.write(0x6060, MODE_CSP)
                back = self.read(0x6060)
                display = self._await_mode(MODE_CSP)
                self.ctx.csp = back == MODE_CSP and display == MODE_CSP
                self.check(
                    "CSP mode",
                    ("D3.1",),
                    self.ctx.csp,
                    f"0x6502 = 0x{modes:08X}; 0x6060 <- 8, reads {back}; 0x6061 shows {display}",
                    f"0x6060 reads {back} and 0x6061 shows {display} after writing 8",
                )
        with self.step("interpolation period", ("D3.2",)):
            value, index = interpolation_period(opts.period_s)
            self.write(0x60C2, value, 1)
            self.write(0x60C2, index, 2)
            back = (self.read(0x60C2, 1), self.read(0x60C2, 2))
            self.check(
                "interpolation period",
                ("D3.2",),
                back == (value, index),
                f"0x60C2 <- {value} x 10^{index} s, reads {back[0]} x 10^{back[1]} s",
                f"0x60C2 reads {back} after writing {(value, index)}",
            )
        with self.step("software position limits", ("D3.3",)):
            self._position_limits()
        with self.step("heartbeat time", ("D3.4",)):
            self.write(0x1017, opts.heartbeat_ms)
            back = self.read(0x1017)
            self.ctx.heartbeat_s = back / 1e3 if back else None
            self.report.properties["heartbeat"] = f"{back} ms"
            self.check(
                "heartbeat time",
                ("D3.4",),
                back == opts.heartbeat_ms,
                f"0x1017 <- {opts.heartbeat_ms} ms, reads {back} ms",
                f"0x1017 reads {back} after writing {opts.heartbeat_ms}",
            )

    def _await_mode(self, mode: int) -> int:
        """0x6061 once it shows ``mode`` (a mode change may take the drive a moment), or after the timeout."""
        t0 = time.monotonic()
        while (display := self.read(0x6061)) != mode and time.monotonic() - t0 < STATE_TRANSITION_S:
            time.sleep(POLL_S)
        return display

    def _position_limits(self) -> None:
        """Write limits around the present position, wide enough for every motion of the run.

        Inside the drive's own limits where it has valid ones (min < max), so the test never widens
        a real head's travel; the originals are restored when the run ends.
        """
        position = self.read(0x6064)
        lo0, hi0 = self.read(0x607D, 1), self.read(0x607D, 2)
        margin = 8 * (self.options.amplitude_counts + FAULT_STEP_COUNTS)
        lo, hi = max(position - margin, -(2**31)), min(position + margin, 2**31 - 1)
        if lo0 < hi0:
            lo, hi = max(lo, lo0), min(hi, hi0)
        self.save(0x607D, 1, lo0)
        self.save(0x607D, 2, hi0)
        # A drive may check min < max at each write: move the bound first that keeps it true.
        if lo > hi0:
            self.write(0x607D, hi, 2)
            self.write(0x607D, lo, 1)
        else:
            self.write(0x607D, lo, 1)
            self.write(0x607D, hi, 2)
        back = (self.read(0x607D, 1), self.read(0x607D, 2))
        self.check(
            "software position limits",
            ("D3.3",),
            back == (lo, hi),
            f"0x607D <- [{lo}, {hi}] (was [{lo0}, {hi0}], position {position}), reads [{back[0]}, {back[1]}]",
            f"0x607D reads {list(back)} after writing {[lo, hi]}",
        )

    def _heartbeat(self) -> None:
        period = self.ctx.heartbeat_s
        if period is None:
            self.not_run(("D1.2", "D1.3"), "no heartbeat period configured (D3.4)")
            return
        self._heartbeat_period(period)
        self._nmt_states(period)

    def _heartbeat_period(self, period: float) -> None:
        with self.step("heartbeat period", ("D1.2",)):
            mark = len(self.rec.heartbeats)
            need = HEARTBEAT_INTERVALS + 2  # the first heartbeat after the write may be off-phase
            window = need * period * HEARTBEAT_MAX_FACTOR + 0.1
            self.rec.wait_for(lambda: len(self.rec.heartbeats) - mark >= need, window)
            beats = [t for t, state in self.rec.heartbeats[mark:] if state != HB_BOOT_UP]
            gaps = [b - a for a, b in itertools.pairwise(beats[1:need])]
            if len(gaps) < HEARTBEAT_INTERVALS:
                self.check(
                    "heartbeat period",
                    ("D1.2",),
                    False,
                    f"0x1017 {period * 1e3:g} ms: {len(beats)} heartbeats in {window:.2f} s",
                    f"{len(beats)} heartbeats in {window:.2f} s at a period of {period * 1e3:g} ms",
                )
                return
            mean = statistics.fmean(gaps)
            worst = max(abs(g - period) for g in gaps)
            ok = (
                abs(mean - period) <= HEARTBEAT_MEAN_TOLERANCE * period
                and max(gaps) <= HEARTBEAT_MAX_FACTOR * period
            )
            self.check(
                "heartbeat period",
                ("D1.2",),
                ok,
                f"0x1017 {period * 1e3:g} ms: {len(gaps)} intervals, mean {mean * 1e3:.2f} ms, jitter std"
                f" {statistics.pstdev(gaps) * 1e3:.2f} ms, max |dev| {worst * 1e3:.2f} ms",
                f"mean interval {mean * 1e3:.2f} ms, longest {max(gaps) * 1e3:.2f} ms",
            )

    def _nmt_states(self, period: float) -> None:
        with self.step("NMT state in the heartbeat", ("D1.3",)):
            limit = NMT_STATE_PERIODS * period + HEARTBEAT_SLACK_S
            seen, missing = [], []
            # Each command is sent whatever the previous one showed: the last leaves the node pre-operational.
            for command, state, name in (
                (NMT_START, HB_OPERATIONAL, "operational"),
                (NMT_STOP, HB_STOPPED, "stopped"),
                (NMT_PRE_OPERATIONAL, HB_PRE_OPERATIONAL, "pre-operational"),
            ):
                mark = len(self.rec.heartbeats)
                sent = time.time()
                self.nmt(command)
                self.rec.wait_for(lambda m=mark, s=state: self.rec.first_state(m, s) is not None, limit)
                at = self.rec.first_state(mark, state)
                if at is None:
                    missing.append(name)
                else:
                    seen.append(f"{name} after {(at - sent) * 1e3:.0f} ms")
            self.check(
                "NMT state in the heartbeat",
                ("D1.3",),
                not missing,
                ", ".join(seen) or "no state seen",
                f"no heartbeat showed {', '.join(missing)} within {limit * 1e3:.0f} ms of the command",
            )
