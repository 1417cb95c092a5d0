"""Error models: each one's effect on the plant or the sensor, their order, their checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from plant import BRAIN, CemParameters, CemSensor
from plant.error_models import (
    ERROR_MODELS,
    Diffusivity,
    DoseConstant,
    Dropout,
    ErrorModel,
    RandomSensorError,
    SensorShift,
    apply_errors,
    build_plant,
    error_model,
    wrap_sensor,
)
from plant.errors import ConfigError
from plant.geometry import Domain


def test_plant_errors_scale_the_true_parameters() -> None:
    nominal = build_plant(dim=1, cells_x=30)
    assert nominal.domain == Domain(dim=1, cells_x=30) and nominal.tissue == BRAIN
    config, law = apply_errors([Diffusivity(0.2), DoseConstant(-0.2)], nominal, CemSensor())
    assert config.tissue.k_W_per_m_C == pytest.approx(0.51 * 1.2, rel=1e-15)
    assert config.tissue.rho_kg_per_m3 == BRAIN.rho_kg_per_m3
    assert config.cem.R_high == pytest.approx(0.4, rel=1e-15)
    assert config.cem.R_low == CemParameters().R_low
    assert law == CemSensor()
    assert build_plant(dim=1, cells_x=30, errors=[Diffusivity(0.2)]).tissue == config.tissue


def test_sensor_errors_make_one_law() -> None:
    models = [RandomSensorError(0.2, "gaussian"), SensorShift(0.1), Dropout(0.3)]
    config, law = apply_errors(models, build_plant(), CemSensor())
    assert config == build_plant()
    assert law == CemSensor(random_halfwidth=0.2, noise="gaussian", shift=0.1, dropout_prob=0.3)


def test_the_combined_law_is_checked_as_a_whole() -> None:
    # Each is fine alone; together 1 + shift - r < 0 would give negative sensed doses.
    RandomSensorError(0.6)
    SensorShift(-0.5)
    with pytest.raises(ConfigError, match="shift"):
        apply_errors([RandomSensorError(0.6), SensorShift(-0.5)], build_plant(), CemSensor())


@pytest.mark.parametrize(
    ("name", "settings", "message"),
    [
        ("diffusivity", {"d_alpha": -1.0}, "d_alpha"),
        ("dose_constant", {"d_R": 1.0}, "d_R"),
        ("random", {"noise": "cauchy"}, "noise must be"),
        ("dropout", {"dropout_prob": 1.0}, "dropout_prob"),
        ("shift", {"shift": float("nan")}, "shift"),
        ("shift", {"bias": 0.1}, "unknown setting 'bias'"),
        ("drift", {}, "unknown error model 'drift'"),
    ],
)
def test_bad_parameters_are_one_line_errors(name, settings, message) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        error_model(name, settings)
    assert "\n" not in str(info.value)


def test_registry_builds_the_builtins_by_name() -> None:
    assert list(ERROR_MODELS.available())[:5] == [
        "diffusivity",
        "dose_constant",
        "random",
        "shift",
        "dropout",
    ]
    assert error_model("shift", {"shift": 0.5}) == SensorShift(0.5)
    assert error_model("random", {"random_halfwidth": 0.2}) == RandomSensorError(0.2)


@dataclasses.dataclass(frozen=True)
class _Doubling(ErrorModel):
    def sensor(self, sensor):
        outer = self

        class Twice:
            def observe(self, truth, k, rng):
                return 2.0 * sensor.observe(truth, k, rng)

        assert outer is self
        return Twice()


class _Const:
    def observe(self, truth, k, rng):
        return np.array([float(k)])


def test_sensor_wrappers_apply_in_order() -> None:
    wrapped = wrap_sensor([_Doubling(), SensorShift(0.3), _Doubling()], _Const())
    np.testing.assert_array_equal(wrapped.observe(None, 3, None), [12.0])
    assert wrap_sensor([], s := _Const()) is s
