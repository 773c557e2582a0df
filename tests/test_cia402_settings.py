"""drivers.cia402.settings: validation names the field; the rig-file schema can carry the config."""

from __future__ import annotations

from dataclasses import replace

import pytest

from drivers.cia402.settings import CanHeadConfig, CanSettings, Cia402AxisSettings
from drivers.errors import ConfigurationError
from runtime.config_schema import dump, load


def test_defaults_are_valid_with_pan_1_and_tilt_2() -> None:
    config = CanHeadConfig().validate()
    assert (config.pan.node_id, config.tilt.node_id) == (1, 2)
    assert config.can.max_bus_load == 0.70
    assert config.can.allow_overload is False


@pytest.mark.parametrize(
    ("field", "value", "named"),
    [
        ("node_id", 0, "pan.node_id"),
        ("node_id", 128, "pan.node_id"),
        ("counts_per_rev", 0, "pan.counts_per_rev"),
        ("gear_ratio", 0.0, "pan.gear_ratio"),
        ("gear_ratio", float("nan"), "pan.gear_ratio"),
        ("direction", 0, "pan.direction"),
        ("direction", 2, "pan.direction"),
        ("zero_offset_rad", float("inf"), "pan.zero_offset_rad"),
        ("following_error_window_rad", -0.1, "pan.following_error_window_rad"),
        ("following_error_timeout_ms", 70000, "pan.following_error_timeout_ms"),
        ("max_velocity_rad_s", 0.0, "pan.max_velocity_rad_s"),
        ("max_acceleration_rad_s2", float("inf"), "pan.max_acceleration_rad_s2"),
        ("quick_stop_deceleration_rad_s2", -1.0, "pan.quick_stop_deceleration_rad_s2"),
        ("quick_stop_option_code", 4, "pan.quick_stop_option_code"),
    ],
)
def test_a_bad_axis_field_is_named(field: str, value: object, named: str) -> None:
    config = CanHeadConfig(pan=replace(Cia402AxisSettings(node_id=1), **{field: value}))
    with pytest.raises(ConfigurationError, match=rf"^{named}:"):
        config.validate()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("heartbeat_producer_ms", 0),
        ("heartbeat_timeout_s", 0.15),  # not above 1.5 periods of 100 ms
        ("tpdo_timeout_cycles", 0),
        ("sdo_timeout_s", 0.0),
        ("state_timeout_s", 61.0),
        ("max_bus_load", 0.0),
        ("max_bus_load", 1.2),
    ],
)
def test_a_bad_can_field_is_named(field: str, value: object) -> None:
    config = CanHeadConfig(can=replace(CanSettings(), **{field: value}))
    with pytest.raises(ConfigurationError, match=rf"^can\.{field}:"):
        config.validate()


def test_the_two_axes_of_a_head_need_distinct_node_ids() -> None:
    config = CanHeadConfig(pan=Cia402AxisSettings(node_id=3), tilt=Cia402AxisSettings(node_id=3))
    with pytest.raises(ConfigurationError, match=r"^tilt\.node_id: 3 is pan's node id too"):
        config.validate()


def test_the_rig_file_schema_loads_and_dumps_the_config() -> None:
    table = {
        "can": {"heartbeat_producer_ms": 50, "allow_overload": True},
        "pan": {"node_id": 3, "direction": -1},
    }
    config = load(CanHeadConfig, table)
    assert config.can.heartbeat_producer_ms == 50 and config.can.allow_overload
    assert (config.pan.node_id, config.pan.direction, config.tilt.node_id) == (3, -1, 2)
    text = dump(CanHeadConfig())
    assert "# drive faults when it lags its target by more (0x6065), rad" in text
    assert "node_id = 2" in text
