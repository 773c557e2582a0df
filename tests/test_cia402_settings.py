"""drivers.cia402.settings: validation names the field; the rig-file schema can carry the config."""

from __future__ import annotations

from dataclasses import replace

import pytest

from drivers.cia402.settings import CanHeadConfig, CanSettings, Cia402AxisSettings
from drivers.fields import FieldError
from runtime.config_schema import dump, load


def test_defaults_are_valid_with_pan_1_and_tilt_2() -> None:
    config = CanHeadConfig().validate()
    assert (config.pan.node_id, config.tilt.node_id) == (1, 2)
    assert config.can.max_bus_load == 0.70
    assert config.can.allow_overload is False


@pytest.mark.parametrize(
    ("field", "value", "rule"),
    [
        ("node_id", 0, "must lie in 1..127"),
        ("node_id", 200, "must lie in 1..127"),
        ("counts_per_rev", 0, "must lie in 1..2147483647"),
        ("gear_ratio", 0.0, "must lie in 0.001..10000"),
        ("gear_ratio", float("nan"), "must lie in 0.001..10000"),
        ("direction", 0, "must be +1 or -1"),
        ("direction", 2, "must lie in -1..1"),
        ("zero_offset_rad", float("inf"), "must lie in -10..10"),
        ("following_error_window_rad", -0.1, "must lie in 1e-06..10"),
        ("following_error_timeout_ms", 70000, "must lie in 0..65535"),
        ("max_velocity_rad_s", 0.0, "must lie in 0.001..1000"),
        ("max_acceleration_rad_s2", float("inf"), "must lie in 0.001..1000000"),
        ("quick_stop_deceleration_rad_s2", -1.0, "must lie in 0.001..1000000"),
        ("quick_stop_option_code", 4, "must be one of 1, 2, 3, 5, 6, 7"),
    ],
)
def test_a_bad_axis_field_is_named(field: str, value: object, rule: str) -> None:
    with pytest.raises(FieldError) as info:
        replace(Cia402AxisSettings(), **{field: value})
    assert str(info.value) == f"{field} = {value!r}: {rule}"
    assert info.value.key == field


@pytest.mark.parametrize(
    ("field", "value", "rule"),
    [
        ("heartbeat_producer_ms", 0, "must lie in 1..65535"),
        ("heartbeat_timeout_s", 0.15, "must exceed 1.5 heartbeat periods (0.15 s)"),
        ("tpdo_timeout_cycles", 0, "must lie in 1..10000"),
        ("sdo_timeout_s", 0.0, "must lie in 0.001..60"),
        ("state_timeout_s", 61.0, "must lie in 0.001..60"),
        ("max_bus_load", 0.0, "must lie in 0.01..1"),
        ("max_bus_load", -1.0, "must lie in 0.01..1"),
        ("max_bus_load", 1.2, "must lie in 0.01..1"),
    ],
)
def test_a_bad_can_field_is_named(field: str, value: object, rule: str) -> None:
    with pytest.raises(FieldError) as info:
        replace(CanSettings(), **{field: value})
    assert str(info.value) == f"{field} = {value!r}: {rule}"


def test_the_two_axes_of_a_head_need_distinct_node_ids() -> None:
    config = CanHeadConfig(pan=Cia402AxisSettings(node_id=3), tilt=Cia402AxisSettings(node_id=3))
    with pytest.raises(FieldError, match=r"^tilt\.node_id = 3: pan's node id too$"):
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
    assert "# drive faults when it lags its target by more (0x6065), rad (1e-06..10)" in text
    assert "node_id = 2" in text
    with pytest.raises(Exception, match=r"^<config>: pan\.node_id = 0: must lie in 1\.\.127$"):
        load(CanHeadConfig, {"pan": {"node_id": 0}})
