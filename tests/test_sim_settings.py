"""SimSettings: documented fields, defaults that validate, one-line errors naming the field."""

from __future__ import annotations

import dataclasses

import pytest

from drivers.errors import ConfigurationError
from sim_backends.settings import BoardSettings, NoiseSettings, SimSettings, TargetSettings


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
    "settings, field",
    [
        (SimSettings(scenario="orbit"), "sim.scenario"),
        (SimSettings(target=TargetSettings(semi_axes_m=(0.1, -0.05))), "sim.target.semi_axes_m"),
        (SimSettings(target=TargetSettings(semi_axes_m=(0.05, 0.1))), "sim.target.semi_axes_m"),
        (
            SimSettings(target=TargetSettings(axis_rotation_about=(0.0, 0.0, 0.0))),
            "sim.target.axis_rotation_about",
        ),
        (SimSettings(noise=NoiseSettings(pixel_flip_prob=1.5)), "sim.noise.pixel_flip_prob"),
        (SimSettings(noise=NoiseSettings(drop_prob=-0.1)), "sim.noise.drop_prob"),
        (SimSettings(noise=NoiseSettings(exposure_jitter_s=1e-3)), "sim.noise.exposure_jitter_s"),
        (SimSettings(board=BoardSettings(threshold=300)), "sim.board.threshold"),
        (SimSettings(board=BoardSettings(threshold=20)), "sim.board.threshold"),
        (SimSettings(board=BoardSettings(dilation_px=100_000)), "sim.board.dilation_px"),
        (SimSettings(board=BoardSettings(frame_rate_hz=0.0)), "sim.board.frame_rate_hz"),
    ],
)
def test_invalid_values_name_the_field(settings, field):
    # (Types and tuple lengths are the rig-file parser's job: tests/test_config.py.)
    with pytest.raises(ConfigurationError) as info:
        settings.validate()
    message = str(info.value)
    assert message.startswith(field + ":") and "\n" not in message


def test_unknown_scenario_lists_the_valid_ones():
    with pytest.raises(ConfigurationError, match="static, linear, circular, lissajous, random_walk"):
        SimSettings(scenario="orbit").validate()
