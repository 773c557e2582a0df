"""What a run is given: the suite's options (``SuiteOptions``), the ``can://`` address with its node
ids, and the suite's fixed pacing."""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import parse_qsl

from drivers.cia402.address import CanAddress, parse_can_address
from drivers.errors import ConfigurationError
from drivers.registry import DeviceAddress, parse_address
from runtime.conformance.cia402.objects import interpolation_period
from runtime.conformance.cia402_clauses import MAX_DELAY_CYCLES, MAX_FOLLOWING_ERROR_COUNTS

PDO_CHECK_PERIOD_S = 0.005  # D4.3 checks the mapping, not the timing: a relaxed SYNC rate
HOLD_CYCLES = 10  # setpoint held before and after the trajectory
DRAIN_S = 0.02  # wait for the TPDOs of the last SYNCs, beyond three periods
MAX_DELAY_SEARCH = 20  # cycles searched for the setpoint -> position delay

# ---------------------------------------------------------------- options and addresses


@dataclass(frozen=True)
class SuiteOptions:
    """What the command line sets: the loop, the test trajectory and the CSP limits."""

    period_s: float = 0.001  # SYNC period of the CSP run (the loop rate)
    duration_s: float = 1.0  # length of the test trajectory
    amplitude_counts: int = 2000  # travel of the trajectory (raised cosine, out and back)
    heartbeat_ms: int = 100  # written to 0x1017
    max_following_error_counts: int = MAX_FOLLOWING_ERROR_COUNTS
    max_delay_cycles: int = MAX_DELAY_CYCLES

    def validate(self) -> SuiteOptions:
        """Raise ``ConfigurationError`` naming the first bad option; returns self."""
        if not 100e-6 <= self.period_s <= 0.1:
            raise ConfigurationError(f"--period must lie in [0.0001, 0.1] s, got {self.period_s:g}")
        if not 0 < self.duration_s <= 60:
            raise ConfigurationError(f"--duration must lie in (0, 60] s, got {self.duration_s:g}")
        if self.duration_s / self.period_s < 10:
            raise ConfigurationError("--duration must cover at least 10 periods")
        if not 1 <= self.amplitude_counts <= 1_000_000:
            raise ConfigurationError(
                f"--amplitude must lie in 1..1000000 counts, got {self.amplitude_counts}"
            )
        if not 1 <= self.heartbeat_ms <= 0xFFFF:
            raise ConfigurationError(f"--heartbeat-ms must lie in 1..65535, got {self.heartbeat_ms}")
        if self.max_following_error_counts < 0:
            raise ConfigurationError("--max-following-error must be >= 0")
        if not 0 <= self.max_delay_cycles <= MAX_DELAY_SEARCH:
            raise ConfigurationError(f"--max-delay must lie in 0..{MAX_DELAY_SEARCH} cycles")
        interpolation_period(self.period_s)
        return self


def parse_conformance_address(text: str) -> tuple[CanAddress, tuple[int, ...]]:
    """``can://INTERFACE/CHANNEL?node=N[&node=M...]&...`` -> (the bus address, the node ids).

    ``node`` may repeat (``drivers.registry.parse_address`` keeps one value per key, and
    ``parse_can_address`` refuses keys that are not Bus parameters, so it is taken out here); the
    other options go to ``parse_can_address``.  ``ConfigurationError`` for a malformed address, a
    missing, repeated or out-of-range node id.
    """
    address = parse_address(text)
    query = text.partition("?")[2]
    pairs = parse_qsl(query, keep_blank_values=True)
    nodes: list[int] = []
    for key, value in pairs:
        if key != "node":
            continue
        try:
            node = int(value, 0)
        except ValueError:
            raise ConfigurationError(f"{text!r}: node must be an integer, got {value!r}") from None
        if not 1 <= node <= 127:
            raise ConfigurationError(f"{text!r}: node {node} is outside 1..127")
        if node in nodes:
            raise ConfigurationError(f"{text!r}: node {node} is given twice")
        nodes.append(node)
    if not nodes:
        raise ConfigurationError(f"{text!r}: name the drive(s) to test with ?node=N[&node=M...]")
    options = {k: v for k, v in pairs if k != "node"}
    can_address = parse_can_address(DeviceAddress(address.scheme, address.target, options, text))
    return can_address, tuple(nodes)
