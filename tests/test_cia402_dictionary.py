"""drivers.cia402.dictionary: the object dictionary, the interpolation period and the configuration plan."""

from __future__ import annotations

import pytest
from canopen.objectdictionary import datatypes as dt

from drivers.cia402.dictionary import (
    Write,
    configuration,
    expected_values,
    interpolation_period,
    object_dictionary,
    object_name,
    pdo_writes,
)
from drivers.cia402.settings import CanSettings, Cia402AxisSettings
from drivers.errors import ConfigurationError
from drivers.types import AxisLimits


def test_the_dictionary_types_the_objects_the_head_uses() -> None:
    od = object_dictionary()
    types = {
        (0x6040, 0): dt.UNSIGNED16,
        (0x6064, 0): dt.INTEGER32,
        (0x6060, 0): dt.INTEGER8,
        (0x607D, 1): dt.INTEGER32,
        (0x60C2, 2): dt.INTEGER8,
        (0x1A01, 1): dt.UNSIGNED32,
        (0x1803, 2): dt.UNSIGNED8,
    }
    for (index, subindex), data_type in types.items():
        assert od.get_variable(index, subindex).data_type == data_type
    assert object_name(od, 0x607D, 2) == "0x607D:02 max position limit"
    assert object_dictionary() is not od  # one per node


@pytest.mark.parametrize(
    ("period", "pair"),
    [(0.001, (1, -3)), (0.0005, (5, -4)), (0.0025, (25, -4)), (0.01, (1, -2)), (0.000125, (125, -6))],
)
def test_interpolation_period(period: float, pair: tuple[int, int]) -> None:
    assert interpolation_period(period) == pair


def test_a_period_0x60c2_cannot_express_is_refused() -> None:
    with pytest.raises(ConfigurationError, match="interpolation period"):
        interpolation_period(1 / 3000)


def test_the_pdo_sequence_of_cia_301() -> None:
    assert pdo_writes(0x1800, 0x1A00, 0x185, (0x60410010, 0x60640020)) == [
        Write(0x1800, 1, 0x80000185),  # disable
        Write(0x1800, 2, 1),  # every SYNC
        Write(0x1A00, 0, 0),  # clear the mapping
        Write(0x1A00, 1, 0x60410010),  # statusword, 16 bit
        Write(0x1A00, 2, 0x60640020),  # position actual value, 32 bit
        Write(0x1A00, 0, 2),
        Write(0x1800, 1, 0x185),  # enable
    ]


def test_the_configuration_of_a_drive() -> None:
    axis = Cia402AxisSettings(
        node_id=4,
        counts_per_rev=4096,
        gear_ratio=2.5,  # 10240 counts per head revolution = 1629.7466 counts/rad
        direction=-1,
        following_error_window_rad=0.01,
        following_error_timeout_ms=20,
        max_velocity_rad_s=8.0,
        max_acceleration_rad_s2=500.0,
        quick_stop_deceleration_rad_s2=1000.0,
        quick_stop_option_code=6,
    )
    writes = configuration(
        axis, CanSettings(heartbeat_producer_ms=50), AxisLimits(-0.5, 0.25, 6.0, 300.0), 0.001
    )
    values = expected_values(writes)
    assert writes[0] == Write(0x6060, 0, 8)
    assert values[(0x6061, 0)] == 8  # the mode display must show CSP too
    assert (values[(0x60C2, 1)], values[(0x60C2, 2)]) == (1, -3)
    assert (values[(0x1400, 1)], values[(0x1600, 1)], values[(0x1600, 2)]) == (0x204, 0x60400010, 0x607A0020)
    assert values[(0x1800, 1)] == 0x184
    assert values[(0x1801, 1)] == 0x80000284 and (0x1A01, 0) not in values  # TPDO2 off by default
    assert values[(0x1017, 0)] == 50
    with_velocity = expected_values(
        configuration(
            axis,
            CanSettings(heartbeat_producer_ms=50, velocity_pdo=True),
            AxisLimits(-0.5, 0.25, 6.0, 300.0),
            0.001,
        )
    )
    assert (with_velocity[(0x1801, 1)], with_velocity[(0x1A01, 0)]) == (0x284, 1)
    # direction -1: 0.25 rad -> -407.4 counts (floor -408), -0.5 rad -> 814.9 (ceil 815)
    assert (values[(0x607D, 1)], values[(0x607D, 2)]) == (-408, 815)
    assert values[(0x607F, 0)] == 13038  # 8 x 1629.7466 = 13037.97, up
    assert values[(0x60C5, 0)] == values[(0x60C6, 0)] == 814874  # 500 x 1629.7466 = 814873.3, up
    assert values[(0x6085, 0)] == 1629747
    assert values[(0x605A, 0)] == 6
    assert (values[(0x6065, 0)], values[(0x6066, 0)]) == (17, 20)  # 16.3 counts, up


def test_the_last_write_of_an_object_is_what_must_read_back() -> None:
    values = expected_values([Write(0x1400, 1, 0x80000201), Write(0x1400, 1, 0x201)])
    assert values == {(0x1400, 1): 0x201}
