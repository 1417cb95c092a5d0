"""Error models: what a study condition does to the truth, behind one interface.

An error model changes the plant, the sensor or both, never the estimators'
assumed model. It has three hooks, each the identity unless the model needs it:

- :meth:`ErrorModel.plant` returns a changed :class:`~plant.dataset.PlantConfig`
  (tissue properties, dose constants);
- :meth:`ErrorModel.sensor_law` returns a changed :class:`~plant.sensors.CemSensor`,
  the law of the sensor's relative errors, drawn once per run;
- :meth:`ErrorModel.sensor` wraps the built sensor (a ``Sensor`` with
  ``observe(truth, k, rng)``), for errors that are not a factor on the dose.

Each model is a frozen dataclass of its validated parameters, registered by name
(:data:`ERROR_MODELS`, entry-point group ``necrotherm.errors``), so a study names
it in TOML (``errors = [{ model = "shift", shift = 0.5 }]``) and a plug-in adds one
in one file. The paper's errors are the built-ins below; the errors of real monitoring
are built-ins with a file each: ``perfusion`` (:mod:`plant.perfusion`), ``timing``
(:mod:`plant.sensor_timing`) and ``detection_floor`` (:mod:`plant.detection_floor`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from plant.dataset import PlantConfig
from plant.dose import CemParameters
from plant.errors import ConfigError
from plant.geometry import Domain
from plant.registry import Registration, Registry
from plant.sensors import NOISE_LAWS, CemSensor, Sensor
from plant.tissue import BRAIN, TissueProperties
from plant.validation import check_fraction, check_relative_error, check_sensor_factors

__all__ = [
    "ENTRY_POINT_GROUP",
    "ERROR_MODELS",
    "Diffusivity",
    "DoseConstant",
    "Dropout",
    "ErrorModel",
    "RandomSensorError",
    "SensorShift",
    "apply_errors",
    "build_plant",
    "error_model",
    "wrap_sensor",
]

ENTRY_POINT_GROUP = "necrotherm.errors"


class ErrorModel:
    """Base of the error models: every hook is the identity."""

    def plant(self, config: PlantConfig) -> PlantConfig:
        """The plant under this error."""
        return config

    def sensor_law(self, law: CemSensor) -> CemSensor:
        """The law of the sensor's relative errors under this error."""
        return law

    def sensor(self, sensor: Sensor) -> Sensor:
        """The sensor under this error (a wrapper, or ``sensor`` itself)."""
        return sensor


@dataclass(frozen=True, slots=True)
class Diffusivity(ErrorModel):
    """The plant's thermal diffusivity is ``(1 + d_alpha)`` times the nominal one."""

    d_alpha: float = 0.0

    def __post_init__(self) -> None:
        check_relative_error("d_alpha", self.d_alpha)

    def plant(self, config: PlantConfig) -> PlantConfig:
        return dataclasses.replace(config, tissue=config.tissue.with_errors(self.d_alpha))


@dataclass(frozen=True, slots=True)
class DoseConstant(ErrorModel):
    """The plant's CEM43 constant above the breakpoint is ``(1 + d_R) R_high``."""

    d_R: float = 0.0

    def __post_init__(self) -> None:
        CemParameters().with_errors(self.d_R)  # the dose constants' own range check

    def plant(self, config: PlantConfig) -> PlantConfig:
        return dataclasses.replace(config, cem=config.cem.with_errors(self.d_R))


@dataclass(frozen=True, slots=True)
class RandomSensorError(ErrorModel):
    """Random relative sensor error: uniform in +-random_halfwidth, or Gaussian as wide."""

    random_halfwidth: float = 0.0
    noise: str = "uniform"

    def __post_init__(self) -> None:
        if self.noise not in NOISE_LAWS:
            raise ConfigError(f"noise must be 'uniform' or 'gaussian', got {self.noise!r}")
        check_sensor_factors(self.random_halfwidth, 0.0, self.noise)

    def sensor_law(self, law: CemSensor) -> CemSensor:
        return dataclasses.replace(law, random_halfwidth=self.random_halfwidth, noise=self.noise)


@dataclass(frozen=True, slots=True)
class SensorShift(ErrorModel):
    """Constant relative bias of the sensor."""

    shift: float = 0.0

    def __post_init__(self) -> None:
        check_sensor_factors(0.0, self.shift, "uniform")

    def sensor_law(self, law: CemSensor) -> CemSensor:
        return dataclasses.replace(law, shift=self.shift)


@dataclass(frozen=True, slots=True)
class Dropout(ErrorModel):
    """Each measurement is missing (NaN) with probability ``dropout_prob``."""

    dropout_prob: float = 0.0

    def __post_init__(self) -> None:
        check_fraction("dropout_prob", self.dropout_prob)

    def sensor_law(self, law: CemSensor) -> CemSensor:
        return dataclasses.replace(law, dropout_prob=self.dropout_prob)


def _itself(params: ErrorModel) -> ErrorModel:
    return params


DIFFUSIVITY = Registration(
    "diffusivity", _itself, Diffusivity, "thermal diffusivity x (1 + d_alpha)"
)
DOSE_CONSTANT = Registration("dose_constant", _itself, DoseConstant, "CEM43's R_high x (1 + d_R)")
RANDOM = Registration(
    "random",
    _itself,
    RandomSensorError,
    "sensed dose x (1 + e), e uniform in +-random_halfwidth (or Gaussian: noise)",
)
SHIFT = Registration("shift", _itself, SensorShift, "sensed dose x (1 + shift)")
DROPOUT = Registration(
    "dropout", _itself, Dropout, "each measurement missing with probability dropout_prob"
)

#: Every error model by name: the built-ins, then plug-ins of :data:`ENTRY_POINT_GROUP`.
ERROR_MODELS = Registry(
    ENTRY_POINT_GROUP,
    "error model",
    {
        name: f"plant.error_models:{attribute}"
        for name, attribute in (
            ("diffusivity", "DIFFUSIVITY"),
            ("dose_constant", "DOSE_CONSTANT"),
            ("random", "RANDOM"),
            ("shift", "SHIFT"),
            ("dropout", "DROPOUT"),
        )
    }
    | {
        "perfusion": "plant.perfusion:PERFUSION",
        "timing": "plant.sensor_timing:TIMING",
        "detection_floor": "plant.detection_floor:DETECTION_FLOOR",
    },
)


def error_model(name: str, settings: Mapping[str, Any] | None = None) -> ErrorModel:
    """The error model ``name`` with validated ``settings``."""
    registration = ERROR_MODELS.get(name)
    return registration.factory(ERROR_MODELS.params(name, settings))  # type: ignore[no-any-return]


def build_plant(
    *,
    dim: int = 2,
    cells_x: int = 200,
    tissue: TissueProperties = BRAIN,
    cem: CemParameters | None = None,
    errors: Iterable[ErrorModel] = (),
) -> PlantConfig:
    """The truth plant: domain, tissue and dose constants, then ``errors`` applied in order.

    The one plant builder of the project (studies, the CLI's ``simulate`` and
    ``dataset``).
    """
    config = PlantConfig(
        domain=Domain(dim=dim, cells_x=cells_x), tissue=tissue, cem=cem or CemParameters()
    )
    for error in errors:
        config = error.plant(config)
    return config


def wrap_sensor(errors: Iterable[ErrorModel], sensor: Sensor) -> Sensor:
    """The built sensor under ``errors``' wrappers, applied in order."""
    for error in errors:
        sensor = error.sensor(sensor)
    return sensor


def apply_errors(
    errors: Iterable[ErrorModel], config: PlantConfig, law: CemSensor
) -> tuple[PlantConfig, CemSensor]:
    """The plant and the sensor law under ``errors``, applied in order.

    The combined law is validated as a whole (a random error and a shift that
    together could make a sensed dose negative are refused here).
    """
    for error in errors:
        config = error.plant(config)
        law = error.sensor_law(law)
    return config, law
