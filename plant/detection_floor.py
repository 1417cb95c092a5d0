"""Error model ``detection_floor``: necrosis too faint to see, and noise that does not scale.

A monitoring modality does not see a dose below some level at all, and the error of
what it sees is not purely relative: an image's noise adds to the reading whatever
the dose. Below ``floor_min`` (of the dose the sensor would otherwise report) the
sensor reports nothing (NaN); above it, the reading gains additive Gaussian noise of
``noise_std_min``. The estimators' sensor model knows neither.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from plant.error_models import ErrorModel
from plant.registry import Registration
from plant.sensors import Sensor
from plant.validation import check_nonnegative

if TYPE_CHECKING:
    from plant.target import Truth

__all__ = ["DETECTION_FLOOR", "DetectionFloor", "FlooredSensor"]


@dataclass(frozen=True, slots=True)
class DetectionFloor(ErrorModel):
    """Nothing reported below ``floor_min``; additive noise ``noise_std_min`` above it.

    Parameters
    ----------
    floor_min
        Dose (min) below which the sensor reports nothing.
    noise_std_min
        Standard deviation (min) of the additive Gaussian noise on what it reports.
    """

    floor_min: float = 0.0
    noise_std_min: float = 0.0

    def __post_init__(self) -> None:
        check_nonnegative("floor_min", self.floor_min)
        check_nonnegative("noise_std_min", self.noise_std_min)

    def sensor(self, sensor: Sensor) -> Sensor:
        return FlooredSensor(sensor, self.floor_min, self.noise_std_min)


class FlooredSensor:
    """``sensor`` with a detection floor and additive noise (a ``Sensor``).

    One normal draw per step when ``noise_std_min > 0``, whether or not the reading
    is seen, so every controller of a run sees the same noise at the same step. A
    ``timing`` error applied before this one stays visible to the simulation loop:
    ``latency_steps`` and ``acquires`` are the inner sensor's.
    """

    def __init__(self, sensor: Sensor, floor_min: float, noise_std_min: float) -> None:
        self.inner = sensor
        self.floor_min = float(floor_min)
        self.noise_std_min = float(noise_std_min)

    @property
    def latency_steps(self) -> int:
        """The inner sensor's delay (a ``timing`` error inside this one), else 0."""
        return int(getattr(self.inner, "latency_steps", 0))

    def acquires(self, k: int) -> bool:
        """Whether the inner sensor takes a frame at step ``k`` (every step without timing)."""
        inner = getattr(self.inner, "acquires", None)
        return True if inner is None else bool(inner(k))

    def observe(self, truth: Truth, k: int, rng: np.random.Generator) -> np.ndarray:
        """The inner reading plus noise; NaN where the inner one is below the floor."""
        clean = np.array(self.inner.observe(truth, k, rng), dtype=float)
        noise = 0.0
        if self.noise_std_min > 0:
            noise = rng.normal(0.0, self.noise_std_min, size=clean.shape)
        seen = clean >= self.floor_min  # a NaN (dropped) reading stays NaN
        return np.where(seen, clean + noise, math.nan)


def _itself(params: DetectionFloor) -> DetectionFloor:
    return params


DETECTION_FLOOR = Registration(
    "detection_floor",
    _itself,
    DetectionFloor,
    "nothing sensed below floor_min; additive Gaussian noise noise_std_min above it",
)
