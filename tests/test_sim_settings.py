"""SimSettings: documented fields, defaults that validate, one-line errors naming the field."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import pytest

from drivers.errors import ConfigurationError
from drivers.fields import FieldError
from sim_backends.settings import (
    AxisPhysics,
    BoardSettings,
    HeadDynamicsSettings,
    MotionSettings,
    NoiseSettings,
    SimSettings,
    TargetSettings,
)


def all_fields(cls):
    for f in dataclasses.fields(cls):
        yield cls, f
        if dataclasses.is_dataclass(f.default_factory):  # a nested table
            yield from all_fields(f.default_factory)


def test_defaults_are_valid_and_frozen():
    settings = SimSettings()
    assert settings.validate() is settings
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.scenario = "static"  # type: ignore[misc]


def test_every_field_is_documented_on_one_line():
    seen = 0
    for cls, f in all_fields(SimSettings):
        doc = f.metadata.get("doc")
        assert doc and "\n" not in doc, f"{cls.__name__}.{f.name}"
        seen += 1
    assert seen > 30


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: SimSettings(scenario="orbit"), 'scenario = "orbit": unknown scenario'),
        (lambda: TargetSettings(semi_axes_m=(0.1, -0.05)), "semi_axes_m = [0.1, -0.05]: must lie in"),
        (lambda: TargetSettings(semi_axes_m=(0.05, 0.1)), "semi_axes_m = [0.05, 0.1]: a prolate spheroid"),
        (
            lambda: TargetSettings(axis_rotation_about=(0.0, 0.0, 0.0)),
            "axis_rotation_about = [0.0, 0.0, 0.0]: must be a non-zero direction",
        ),
        (lambda: NoiseSettings(pixel_flip_prob=1.5), "pixel_flip_prob = 1.5: must lie in 0..1"),
        (lambda: NoiseSettings(drop_prob=-0.1), "drop_prob = -0.1: must lie in 0..1"),
        (
            lambda: SimSettings(noise=NoiseSettings(exposure_jitter_s=1e-3)),
            "noise.exposure_jitter_s = 0.001: 3 sigma must be below half a frame period",
        ),
        (lambda: BoardSettings(threshold=300), "threshold = 300: must lie in 0..255"),
        (lambda: BoardSettings(threshold=20), "threshold = 20: must satisfy background_level < threshold"),
        (lambda: BoardSettings(dilation_px=100_000), "dilation_px = 100000: must lie in 0..32"),
        (lambda: BoardSettings(frame_rate_hz=0.0), "frame_rate_hz = 0.0: must lie in 1..10000"),
        (lambda: HeadDynamicsSettings(substeps=10**9), "substeps = 1000000000: must lie in 1..64"),
        (lambda: MotionSettings(random_walk_components=10**6), "random_walk_components = 1000000: must lie"),
        (lambda: AxisPhysics(control_rate_hz=1e9), "control_rate_hz = 1000000000.0: must lie in 100..100000"),
        (
            lambda: AxisPhysics(torque_limit_nm=0.001),
            "torque_limit_nm = 0.001: must exceed coulomb_friction_nm",
        ),
        (lambda: AxisPhysics(initial_position_rad=5.0), "initial_position_rad = 5.0: must lie between"),
        (lambda: AxisPhysics(inertia_kg_m2=float("nan")), "inertia_kg_m2 = nan: must lie in"),
    ],
)
def test_invalid_values_name_the_field(make: Callable[[], object], message: str):
    # (Types and tuple lengths are the rig-file parser's job: tests/test_config.py.)
    with pytest.raises(FieldError) as info:
        make()
    assert str(info.value).startswith(message) and "\n" not in str(info.value)
    assert isinstance(info.value, ConfigurationError)


def test_replace_checks_again():
    with pytest.raises(FieldError, match=r"^scenario = "):
        dataclasses.replace(SimSettings(), scenario="teleport")


def test_unknown_scenario_lists_the_valid_ones():
    with pytest.raises(ConfigurationError, match="static, linear, circular, lissajous, random_walk"):
        SimSettings(scenario="orbit")
