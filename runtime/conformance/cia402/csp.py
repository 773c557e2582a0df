"""The CSP run: a raised-cosine trajectory at the loop rate, judged for the following error and the
setpoint -> position delay (D6) and the TPDOs' count and timing (D7)."""

from __future__ import annotations

import itertools
import math
import statistics
from collections.abc import Sequence

from drivers.cia402.statemachine import ENABLE_OPERATION, STATUS_FAULT, SWITCH_ON, State, decode_statusword
from runtime.conformance.cia402.harness import NodeSuiteBase
from runtime.conformance.cia402.options import HOLD_CYCLES, MAX_DELAY_SEARCH
from runtime.conformance.cia402.recording import CyclicRun, _tpdo1_fields
from runtime.conformance.cia402_clauses import IN_CYCLE_FRACTION, STATE_TRANSITION_S

# ---------------------------------------------------------------- statistics


def _pct(values: Sequence[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def _rms(values: Sequence[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else math.nan


def _errors_at(targets: Sequence[int], positions: Sequence[int | None], start: int, delay: int) -> list[int]:
    """target[k] - position[k + delay] for the trajectory cycles k from ``start`` that have both."""
    out = []
    for k, target in enumerate(targets):
        j = start + k + delay
        if j < len(positions) and positions[j] is not None:
            out.append(target - positions[j])
    return out


def estimate_delay(
    targets: Sequence[int], positions: Sequence[int | None], start: int, max_delay: int = MAX_DELAY_SEARCH
) -> tuple[int, list[int]]:
    """The delay (cycles) at which ``positions`` best follow ``targets`` (least rms), and the errors there.

    ``targets`` are the setpoints of cycles ``start, start + 1, ...``; ``positions`` is per cycle
    of the whole run.  Delays with less than half the targets matched are not considered.
    """
    best: tuple[float, int, list[int]] | None = None
    for delay in range(max_delay + 1):
        errors = _errors_at(targets, positions, start, delay)
        if len(errors) * 2 < len(targets):
            continue
        rms = _rms(errors)
        if best is None or rms < best[0]:
            best = (rms, delay, errors)
    if best is None:
        return -1, []
    return best[1], best[2]


class CspSteps(NodeSuiteBase):
    """The CSP run of ``Cia402Conformance``."""

    # 3 ---------------------------------------------------------------- CSP

    def _csp(self) -> None:
        opts = self.options
        n = max(1, round(opts.duration_s / opts.period_s))
        csp_clauses = ("D6.1", "D6.2", "D7.1", "D7.2")
        with self.step("CSP run", csp_clauses):
            p0 = self.read(0x6064)
            targets = [
                p0 + round(opts.amplitude_counts * (1 - math.cos(2 * math.pi * j / n)) / 2) for j in range(n)
            ]
            hold_end = HOLD_CYCLES + n + HOLD_CYCLES + opts.max_delay_cycles
            marks: dict[str, int] = {}

            def then(j: int, k: int) -> tuple[int, int] | bool:
                latest = self._latest()
                if latest is not None and latest[0] & STATUS_FAULT:
                    marks["fault"] = k
                    return False
                if j < HOLD_CYCLES:
                    return ENABLE_OPERATION, p0
                if j < HOLD_CYCLES + n:
                    marks.setdefault("start", k)
                    return ENABLE_OPERATION, targets[j - HOLD_CYCLES]
                if j < hold_end:
                    return ENABLE_OPERATION, p0
                if j < hold_end + HOLD_CYCLES and (
                    latest is None or decode_statusword(latest[0]) is not State.SWITCHED_ON
                ):
                    return SWITCH_ON, p0  # disable operation, by RPDO1 as a host does
                return False

            run = self._cyclic(opts.period_s, self._enable_plan(p0, then))
            self._judge_csp(run, targets, marks)
        self.not_run(csp_clauses, "the CSP run did not complete")

    def _judge_csp(self, run: CyclicRun, targets: list[int], marks: dict[str, int]) -> None:
        opts = self.options
        n_sync = len(run.sync_at)
        host_gaps = [b - a for a, b in itertools.pairwise(run.sync_at)]
        self.ctx.host_sync_jitter_us = _pct([abs(g - opts.period_s) for g in host_gaps], 0.99) * 1e6
        self.report.properties["host SYNC jitter p99"] = f"{self.ctx.host_sync_jitter_us:.0f} us"
        self._judge_pdo_timing(run)
        if "start" not in marks:
            latest = self._latest()
            shown = f"0x{latest[0]:04X} ({decode_statusword(latest[0])})" if latest else "no TPDO1"
            problem = f"not in operation enabled {STATE_TRANSITION_S:g} s after enabling by RPDO1: {shown}"
            self.check("CSP run", ("D6.1", "D6.2"), False, f"{n_sync} SYNCs", problem)
            return
        start = marks["start"]
        positions = run.positions()
        per_cycle = run.answers(run.tpdo1)
        window = range(start - HOLD_CYCLES, min(n_sync, start + len(targets) + HOLD_CYCLES))
        not_enabled = sum(
            1
            for k in window
            if len(per_cycle[k]) == 1
            and (f := _tpdo1_fields(per_cycle[k][0][1])) is not None
            and decode_statusword(f[0]) is not State.OPERATION_ENABLED
        )
        delay, errors = estimate_delay(targets, positions, start)
        if delay < 0:
            self.check(
                "CSP run", ("D6.1", "D6.2"), False, f"{n_sync} SYNCs", "too few TPDO1 positions to compare"
            )
            return
        raw = _errors_at(targets, positions, start, 0)
        worst = max(abs(e) for e in errors)
        problems = []
        if "fault" in marks:
            problems.append(f"the drive faulted {marks['fault'] - start} cycles into the trajectory")
        if not_enabled:
            problems.append(f"{not_enabled} TPDO1 of the run show a state other than operation enabled")
        if worst > opts.max_following_error_counts:
            problems.append(f"following error up to {worst} counts (limit {opts.max_following_error_counts})")
        self.check(
            "CSP following error",
            ("D6.1",),
            not problems,
            f"{len(targets)} cycles, {opts.amplitude_counts} counts out and back:"
            f" following error at delay {delay}:"
            f" max {worst}, rms {_rms(errors):.1f} counts (against the same cycle's setpoint: max"
            f" {max((abs(e) for e in raw), default=0)}, rms {_rms(raw):.1f})",
            "; ".join(problems),
        )
        latencies = [t - run.sync_at[k] for k, frames in enumerate(per_cycle) for t, _ in frames]
        self.check(
            "setpoint to position delay",
            ("D6.2",),
            delay <= opts.max_delay_cycles,
            f"position follows the setpoint by {delay} cycles ({delay * opts.period_s * 1e3:g} ms);"
            f" SYNC -> TPDO1 latency p50 {_pct(latencies, 0.5) * 1e6:.0f} us,"
            f" p99 {_pct(latencies, 0.99) * 1e6:.0f} us",
            f"delay {delay} cycles (limit {opts.max_delay_cycles})",
        )

    def _judge_pdo_timing(self, run: CyclicRun) -> None:
        period = run.period_s
        n_sync = len(run.sync_at)
        counts = []
        late, received_total = 0, 0
        latencies: list[float] = []
        gaps: list[float] = []
        for name, frames in (("TPDO1", run.tpdo1), ("TPDO2", run.tpdo2)):
            answers = run.answers(frames)
            received = sum(len(f) for f in answers)
            counts.append((name, received, max(0, n_sync - received), max(0, received - n_sync)))
            delays = [t - run.sync_at[k] for k, f in enumerate(answers) for t, _ in f]
            late += sum(1 for k, f in enumerate(answers) for t, _ in f if t > run.due(k))
            received_total += received
            latencies += delays
            singles = [(k, f[0][0]) for k, f in enumerate(answers) if len(f) == 1]
            gaps += [tb - ta for (ka, ta), (kb, tb) in itertools.pairwise(singles) if kb == ka + 1]
        self.check(
            "TPDOs per SYNC",
            ("D7.1",),
            all(missing == 0 and extra == 0 for _, _, missing, extra in counts),
            f"{n_sync} SYNCs at {1 / period:g} Hz: "
            + ", ".join(
                f"{name} {got} (missing {missing}, extra {extra})" for name, got, missing, extra in counts
            ),
            "; ".join(
                f"{name}: {missing} missing, {extra} extra"
                for name, _, missing, extra in counts
                if missing or extra
            ),
        )
        in_cycle = 1 - late / received_total if received_total else 0.0
        gap_dev_us = _pct([abs(g - period) for g in gaps], 0.99) * 1e6
        jitter = statistics.pstdev(gaps) * 1e6 if len(gaps) > 1 else math.nan
        self.check(
            "TPDOs within the cycle",
            ("D7.2",),
            received_total > 0 and in_cycle >= IN_CYCLE_FRACTION,
            f"{in_cycle:.1%} before the next SYNC ({late} late); SYNC -> TPDO latency p50"
            f" {_pct(latencies, 0.5) * 1e6:.0f} us, p99 {_pct(latencies, 0.99) * 1e6:.0f} us; inter-arrival"
            f" jitter std {jitter:.0f} us, p99 |dev| {gap_dev_us:.0f} us;"
            f" host SYNC jitter p99 {self.ctx.host_sync_jitter_us:.0f} us",
            f"only {in_cycle:.1%} of the TPDOs arrived before the next SYNC"
            f" (at least {IN_CYCLE_FRACTION:.0%})"
            if received_total
            else "no TPDO arrived",
        )
