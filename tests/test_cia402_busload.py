"""drivers.cia402.busload against hand-computed frame lengths and loads."""

from __future__ import annotations

import pytest

from drivers.cia402.busload import bus_load, check_bus_load, frame_bits
from drivers.errors import ConfigurationError


@pytest.mark.parametrize(
    ("data_bytes", "bits"),
    [
        (0, 55),  # 47 + 0 + floor(33 / 4) = 47 + 8
        (1, 65),  # 47 + 8 + floor(41 / 4) = 55 + 10
        (4, 95),  # 47 + 32 + floor(65 / 4) = 79 + 16
        (6, 115),  # 47 + 48 + floor(81 / 4) = 95 + 20
        (8, 135),  # 47 + 64 + floor(97 / 4) = 111 + 24
    ],
)
def test_standard_frames(data_bytes: int, bits: int) -> None:
    assert frame_bits(data_bytes) == bits


@pytest.mark.parametrize(
    ("data_bytes", "bits"),
    [
        (0, 80),  # 67 + 0 + floor(53 / 4) = 67 + 13
        (8, 160),  # 67 + 64 + floor(117 / 4) = 131 + 29
    ],
)
def test_extended_frames(data_bytes: int, bits: int) -> None:
    assert frame_bits(data_bytes, extended=True) == bits


def test_a_frame_carries_at_most_8_bytes() -> None:
    with pytest.raises(ValueError, match=r"0\.\.8"):
        frame_bits(9)


def test_one_head_at_1_khz_on_1_mbit() -> None:
    # SYNC 55 + 2 drives x (RPDO 115 + TPDO1 115) = 515 bit per ms = 515 000 bit/s;
    # heartbeats 2 x 65 bit every 100 ms = 1300 bit/s.
    load = bus_load(1_000_000, 0.001, [100, 100])
    assert load.cycle_bits == 515
    assert load.heartbeat_bits_per_s == pytest.approx(1300.0)
    assert load.bits_per_s == pytest.approx(516_300.0)
    assert load.load == pytest.approx(0.5163)
    report = load.report()
    for number in ("51.6%", "1000 kbit/s", "1 ms", "55 bit", "2 drives", "RPDO 115", "TPDO1 115", "515 bit"):
        assert number in report
    assert "TPDO2" not in report


def test_the_velocity_pdo_adds_a_4_byte_frame_per_drive() -> None:
    # SYNC 55 + 2 drives x (RPDO 115 + TPDO1 115 + TPDO2 95) = 705 bit per ms.
    load = bus_load(1_000_000, 0.001, [100, 100], velocity_pdo=True)
    assert load.cycle_bits == 705
    assert load.load == pytest.approx(0.7063)
    assert "TPDO2 95" in load.report()


def test_two_heads_at_1_khz_overload_a_1_mbit_bus() -> None:
    # 55 + 4 x 230 = 975 bit per ms; heartbeats 4 x 65 x 20 / s (50 ms) = 5200 bit/s.
    load = bus_load(1_000_000, 0.001, [50] * 4)
    assert load.bits_per_s == pytest.approx(980_200.0)
    assert load.load == pytest.approx(0.9802)


def test_no_heartbeat_adds_nothing() -> None:
    assert bus_load(500_000, 0.002, [0, 0]).bits_per_s == pytest.approx(515 / 0.002)


def test_the_check_refuses_over_the_limit_unless_overload_is_allowed() -> None:
    over = bus_load(1_000_000, 0.001, [100, 100], velocity_pdo=True)  # 70.63 %
    with pytest.raises(ConfigurationError, match=r"70\.6% .* exceeds can\.max_bus_load = 70%"):
        check_bus_load(over, 0.70, allow_overload=False)
    warning = check_bus_load(over, 0.70, allow_overload=True)
    assert warning is not None and "exceeds can.max_bus_load" in warning
    assert check_bus_load(over, 0.71, allow_overload=False) is None
    half_rate = bus_load(1_000_000, 0.002, [100, 100], velocity_pdo=True)  # 352 500 + 1300 bit/s
    assert half_rate.load == pytest.approx(0.3538)
    assert check_bus_load(half_rate, 0.70, allow_overload=False) is None
