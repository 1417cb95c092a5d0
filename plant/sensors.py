"""The necrosis (CEM) sensor: truth-side sampling and the estimator-side model.

A necrosis-monitoring modality reports the dose with a relative error,

    y = CEM (1 + shift + e),   e ~ Uniform(-r, r)  (or Gaussian of equal variance),

and may drop samples (reported as NaN). :class:`CemMeasurement` is the model an
estimator assumes; it satisfies the estimators' ``Measurement`` protocol
structurally (plant imports nothing from estimators).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from plant.errors import ConfigError
from plant.validation import (
    check_fraction,
    check_positive_std,
    check_sensor_factors,
)

if TYPE_CHECKING:
    from plant.target import Truth

__all__ = ["NOISE_LAWS", "CemMeasurement", "CemSensor", "SampledSensor", "Sensor"]

#: Laws of the sensor's random relative error.
NOISE_LAWS = ("uniform", "gaussian")
_NOISE_KINDS = NOISE_LAWS


@dataclass(frozen=True, slots=True, kw_only=True)
class CemSensor:
    """The true sensor (what the plant reports).

    Parameters
    ----------
    random_halfwidth
        r: half-width of the uniform relative error ("random +-r").
    shift
        Constant relative bias ("shifted").
    noise
        ``"uniform"`` (default) or ``"gaussian"``; the Gaussian has the uniform's
        variance r^2 / 3, so the two kinds compare at equal strength.
    dropout_prob
        Probability that a sample is missing (NaN).
    """

    random_halfwidth: float = 0.0
    shift: float = 0.0
    noise: str = "uniform"
    dropout_prob: float = 0.0

    def __post_init__(self) -> None:
        if self.noise not in _NOISE_KINDS:
            raise ConfigError(f"noise must be 'uniform' or 'gaussian', got {self.noise!r}")
        check_sensor_factors(self.random_halfwidth, self.shift, self.noise)
        check_fraction("dropout_prob", self.dropout_prob)

    @property
    def rel_std(self) -> float:
        """Standard deviation of the relative random error e."""
        return self.random_halfwidth / np.sqrt(3.0)

    def sample(self, cem_min: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Draw measurements for a series of true doses (same shape; NaN = dropped)."""
        cem = np.asarray(cem_min, dtype=float)
        r = self.random_halfwidth
        if self.noise == "uniform":
            e = rng.uniform(-r, r, size=cem.shape)
        else:
            e = rng.normal(0.0, self.rel_std, size=cem.shape)
        y = cem * (1.0 + self.shift + e)
        if self.dropout_prob > 0:
            y = np.where(rng.random(cem.shape) < self.dropout_prob, np.nan, y)
        return y


class Sensor(Protocol):
    """What a simulation reads from the truth at step ``k`` (NaN where nothing arrives)."""

    def observe(self, truth: Truth, k: int, rng: np.random.Generator) -> np.ndarray:
        """The measurement ``(p,)`` of ``truth`` at step ``k``."""
        ...


class SampledSensor:
    """A CEM sensor whose relative errors are drawn once for a whole run.

    Drawing the factors ``1 + shift + e`` (NaN where dropped) up front gives every
    controller of a run the same sensor errors (common random numbers), however
    the controllers move their plants.

    Parameters
    ----------
    law
        The error law.
    steps
        Steps of the run (factors for samples 0..steps).
    rng
        Generator of the run's sensor stream.
    """

    def __init__(self, law: CemSensor, steps: int, rng: np.random.Generator) -> None:
        self.law = law
        self.factors = law.sample(np.ones(steps + 1), rng)

    def observe(self, truth: Truth, k: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """The sensed dose ``(1,)`` at step ``k``: the true dose times the drawn factor."""
        return np.array([truth.CEM_min * self.factors[k]])


@dataclass(frozen=True, slots=True, kw_only=True)
class CemMeasurement:
    """Estimator-side measurement model of the CEM sensor (a ``Measurement``).

    ``h(x) = x[..., dose_index]`` (the ``CEM_min`` state; the others are not
    observed) with state-dependent noise

        R(x) = rel_std^2 (CEM^2 + floor_min^2).

    With ``shift_index``, the sensor's relative shift is a state too (named
    ``sensor_shift``, estimated jointly with the rest) and
    ``h(x) = CEM (1 + sensor_shift)``; ``R`` is unchanged, since the sensor's
    random error is relative to the true dose.

    Why the floor: relative noise vanishes at CEM = 0, where the learned model's
    own dose is least accurate in relative terms; without a floor every filter
    trusts the first, near-zero measurements absolutely and becomes overconfident.
    Why so low a floor (0.005 min, reached about 35 s into the paper's protocol
    at 5 mm): the dose doubles per degree above 43 C, so even doses of 0.01-1 min
    pin the temperature down; a floor of 0.5 min was measured to leave the EKF
    1.2 C low at the moment the safety stop must decide, against 0.2 C with 0.005.

    Parameters
    ----------
    rel_std
        Assumed relative standard deviation of the sensor.
    floor_min
        Dose (min) below which the noise stops shrinking.
    dose_index
        Index of the ``CEM_min`` state (a model's layout tells it:
        ``StateLayout.of(dynamics).index("CEM_min")``).
    shift_index
        Index of the ``sensor_shift`` state, or None for a sensor assumed unbiased.
    """

    rel_std: float
    floor_min: float = 0.005
    dose_index: int = 1
    output_names: tuple[str, ...] = ("CEM_min",)
    shift_index: int | None = None

    def __post_init__(self) -> None:
        check_positive_std("rel_std", self.rel_std)
        check_positive_std("floor_min", self.floor_min)
        for name in ("dose_index", "shift_index"):
            i = getattr(self, name)
            if i is None and name == "shift_index":
                continue
            if isinstance(i, bool) or not isinstance(i, int):
                raise ConfigError(f"{name} must be an integer, got {i!r}")
            if i < 0:
                raise ConfigError(f"{name} must be >= 0, got {i}")
        if self.shift_index == self.dose_index:
            raise ConfigError("shift_index and dose_index must be different states")

    @classmethod
    def for_sensor(
        cls,
        random_halfwidth: float,
        noise: str = "uniform",
        *,
        min_rel_std: float = 0.02,
        floor_min: float = 0.005,
        dose_index: int = 1,
        shift_index: int | None = None,
    ) -> CemMeasurement:
        """The model matched to a sensor with the given random error.

        ``min_rel_std`` keeps R positive for a nominally noise-free sensor (model
        error remains); ``dose_index`` is that of the ``CEM_min`` state,
        ``shift_index`` that of a ``sensor_shift`` state (None: none).
        """
        if noise not in _NOISE_KINDS:
            raise ConfigError(f"noise must be 'uniform' or 'gaussian', got {noise!r}")
        rel = max(random_halfwidth / np.sqrt(3.0), min_rel_std)
        return cls(
            rel_std=float(rel), floor_min=floor_min, dose_index=dose_index, shift_index=shift_index
        )

    def h(self, x: np.ndarray) -> np.ndarray:
        """Predicted measurement, shape (..., 1)."""
        i = self.dose_index
        x = np.asarray(x, dtype=float)
        if self.shift_index is None:
            return x[..., i : i + 1]
        j = self.shift_index
        return x[..., i : i + 1] * (1.0 + x[..., j : j + 1])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """dh/dx, shape (..., 1, n)."""
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:  # one state (a filter's per-step call): skip the general indexing
            H = np.zeros((1, x.shape[0]))
            self._fill_jacobian(H, x)
            return H
        H = np.zeros((*x.shape[:-1], 1, x.shape[-1]))
        self._fill_jacobian(H, x)
        return H

    def _fill_jacobian(self, H: np.ndarray, x: np.ndarray) -> None:
        if self.shift_index is None:
            H[..., 0, self.dose_index] = 1.0
            return
        H[..., 0, self.dose_index] = 1.0 + x[..., self.shift_index]
        H[..., 0, self.shift_index] = x[..., self.dose_index]

    def linearize(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``h(x)``, ``dh/dx`` and ``R(x)`` in one call (what an EKF update needs).

        The optional ``Measurement.linearize`` of :mod:`estimators.interfaces`;
        equal to :meth:`h`, :meth:`jacobian` and :meth:`noise` (the first a copy).
        """
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:  # a filter's per-step call, in floats (the same arithmetic)
            i, j = self.dose_index, self.shift_index
            c = float(x[i])
            y = np.empty(1)
            H = np.zeros((1, x.shape[0]))
            if j is None:
                y[0] = c
                H[0, i] = 1.0
            else:
                s = float(x[j])
                y[0] = c * (1.0 + s)
                H[0, i] = 1.0 + s
                H[0, j] = c
            R = np.empty((1, 1))
            R[0, 0] = self.rel_std**2 * (c * c + self.floor_min**2)
            return y, H, R
        return self.h(x).copy(), self.jacobian(x), self.noise(x)

    def sensor_share(self, x: np.ndarray) -> np.ndarray:
        """The share of ``R(x)`` that is the sensor's own random error, shape (...).

        ``CEM^2 / (CEM^2 + floor_min^2)``: the floor stands for the model's error at
        doses near zero, where a relative error reads nothing. An estimator that learns
        the sensor's noise level (:class:`estimators.noise_adaptive.NoiseAdaptive`)
        scales this share of ``R`` only.
        """
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:  # one state (a filter's step), in floats
            c = float(x[self.dose_index])
            return np.asarray(c * c / (c * c + self.floor_min**2))
        c = x[..., self.dose_index]
        return c * c / (c * c + self.floor_min**2)  # type: ignore[no-any-return]

    def noise(self, x: np.ndarray) -> np.ndarray:
        """Measurement noise covariance R(x), shape (..., 1, 1)."""
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:  # one state, in Python floats (same arithmetic)
            c = float(x[self.dose_index])
            return np.array([[self.rel_std**2 * (c * c + self.floor_min**2)]])
        cem = x[..., self.dose_index]
        var = self.rel_std**2 * (cem**2 + self.floor_min**2)
        return var[..., None, None]
