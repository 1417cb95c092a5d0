"""A third-party error model as a plug-in author would write it (used by test_plugins).

A sensor whose reading is scaled by a constant gain and reported only every
``every`` steps (NaN in between): it wraps the built sensor, which no field of a
condition can express. The test registers ``REGISTRATION`` in the entry-point group
``necrotherm.errors``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.error_models import ErrorModel
from plant.errors import ConfigError
from plant.registry import Registration


class _GainSensor:
    def __init__(self, inner, gain: float, every: int) -> None:
        self.inner, self.gain, self.every = inner, gain, every

    def observe(self, truth, k, rng):
        y = self.gain * np.asarray(self.inner.observe(truth, k, rng), dtype=float)
        return y if k % self.every == 0 else np.full_like(y, np.nan)


@dataclass(frozen=True, slots=True)
class SparseGain(ErrorModel):
    """The sensor reads ``gain`` times the dose, every ``every`` steps only."""

    gain: float = 1.0
    every: int = 1

    def __post_init__(self) -> None:
        if not self.gain > 0:
            raise ConfigError(f"gain must be > 0, got {self.gain}")
        if not isinstance(self.every, int) or self.every < 1:
            raise ConfigError(f"every must be an integer >= 1, got {self.every!r}")

    def sensor(self, sensor):
        return _GainSensor(sensor, self.gain, self.every)


REGISTRATION = Registration("sparse-gain", lambda p: p, SparseGain, SparseGain.__doc__ or "")
