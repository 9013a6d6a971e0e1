"""Settings: every number has a range, values keep their exact type, floats are finite, and the
errors name the setting."""

from __future__ import annotations

import typing

import annotated_types
import pytest
from pydantic import BaseModel

from cloudvslam.config import BuildConfig, LocalizationConfig, load_config_file, make_settings
from cloudvslam.errors import ConfigError
from cloudvslam.mapping.settings import MappingConfig

MODELS = (LocalizationConfig, BuildConfig, MappingConfig)


def numeric_fields(model: type[BaseModel], prefix: str = ""):
    """(dotted name, field) of every int or float setting of a model, nested sections too."""
    for name, field in model.model_fields.items():
        annotation = field.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from numeric_fields(annotation, f"{prefix}{name}.")
            continue
        kinds = typing.get_args(annotation) or (annotation,)
        if int in kinds or float in kinds:
            yield f"{prefix}{name}", field


def bounds(field) -> tuple[bool, bool]:
    low = any(isinstance(item, annotated_types.Gt | annotated_types.Ge) for item in field.metadata)
    high = any(isinstance(item, annotated_types.Lt | annotated_types.Le) for item in field.metadata)
    return low, high


@pytest.mark.parametrize("model", MODELS, ids=lambda model: model.__name__)
def test_every_numeric_setting_declares_a_lower_and_an_upper_bound(model):
    unbounded = [name for name, field in numeric_fields(model) if bounds(field) != (True, True)]
    assert unbounded == []


@pytest.mark.parametrize(
    ("section", "key", "value", "why"),
    [
        ("pose", "pixel_sigma", 1e-300, "greater than or equal to 0.01"),
        ("pose", "depth_weight", 1e300, "less than or equal to 100"),
        ("pose", "depth_weight", float("inf"), "finite number"),
        ("pose", "pixel_sigma", float("nan"), "finite number"),
        ("verify", "iterations", 10_000_000_000_000, "less than or equal to 100000"),
        ("search", "grid", True, "valid integer"),
        ("search", "grid", "3", "valid integer"),
        ("search", "radius_m", "0.5", "valid number"),
        ("playback", "pipeline", "yes", "valid boolean"),
        ("match", "vocabulary_probes", 0, "greater than or equal to 1"),
    ],
)
def test_out_of_range_non_finite_and_mistyped_values_are_errors_naming_the_setting(
    section, key, value, why
):
    with pytest.raises(ConfigError, match=rf"{section}\.{key}: .*{why}"):
        make_settings(LocalizationConfig, {section: {key: value}})


def test_a_toml_file_with_a_mistyped_value_is_refused(tmp_path):
    path = tmp_path / "settings.toml"
    path.write_text('[search]\ngrid = "3"\n')
    with pytest.raises(ConfigError, match=r"search\.grid"):
        make_settings(LocalizationConfig, load_config_file(path))


def test_integers_are_taken_for_float_settings():
    config = make_settings(LocalizationConfig, {"search": {"radius_m": 1}, "playback": {"rate": 2}})
    assert config.search.radius_m == 1.0 and isinstance(config.search.radius_m, float)
    assert config.playback.rate == 2.0
