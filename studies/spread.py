"""A condition's parameter that each run draws: ``d_alpha = {mean = 0.2, sd = 0.05}``.

A condition gives each of its physical errors (``d_alpha``, ``d_R``, ``shift``)
as a value, the same in every run, or as a :class:`Spread`, drawn once per run
from a normal distribution truncated at :data:`TRUNCATION_SD` standard
deviations. The truncation keeps every draw inside a range that is checked when
the study is loaded, so no run can fail on a drawn value.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.errors import ConfigError
from plant.validation import check_finite, check_std

__all__ = ["TRUNCATION_SD", "Spread", "as_spread_or_value", "bounds", "draw", "mean_of"]

#: Draws lie within mean +- this many sd.
TRUNCATION_SD = 4.0


@dataclass(frozen=True, slots=True)
class Spread:
    """A normal spread of a parameter over runs, truncated at ``TRUNCATION_SD`` sd.

    Parameters
    ----------
    mean
        Mean of the parameter over runs.
    sd
        Standard deviation over runs (0: every run gets ``mean``).

    Examples
    --------
    >>> s = Spread(0.2, 0.05)
    >>> s.low, s.high
    (0.0, 0.4)
    """

    mean: float
    sd: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean", check_finite("spread mean", self.mean))
        object.__setattr__(self, "sd", check_std("spread sd", self.sd))

    @property
    def low(self) -> float:
        """The smallest value a run can draw."""
        return self.mean - TRUNCATION_SD * self.sd

    @property
    def high(self) -> float:
        """The largest value a run can draw."""
        return self.mean + TRUNCATION_SD * self.sd

    def draw(self, rng: np.random.Generator) -> float:
        """One value: normal, redrawn until within ``[low, high]``."""
        if self.sd == 0.0:
            return self.mean
        while True:
            v = rng.normal(self.mean, self.sd)
            if self.low <= v <= self.high:
                return float(v)

    def to_dict(self) -> dict[str, float]:
        """As written in a study file."""
        return {"mean": self.mean, "sd": self.sd}


def as_spread_or_value(name: str, value: Any) -> float | Spread | Any:
    """``value`` as given, or a :class:`Spread` from a ``{mean, sd}`` table.

    Numbers pass through (their own checks come later); a table must have
    exactly the keys ``mean`` and ``sd``.
    """
    if isinstance(value, Spread):
        return value
    if isinstance(value, Mapping):
        keys = set(value)
        if keys != {"mean", "sd"}:
            extra = sorted(keys - {"mean", "sd"}, key=repr)
            what = f"unknown key {extra[0]!r}" if extra else "missing key 'mean' or 'sd'"
            raise ConfigError(f"{name} as a spread is {{mean = M, sd = S}}: {what}")
        try:
            return Spread(value["mean"], value["sd"])
        except ConfigError as exc:
            raise ConfigError(f"{name}: {exc}") from None
    return value


def mean_of(value: float | Spread) -> float:
    """A spread's mean, or the value itself."""
    return value.mean if isinstance(value, Spread) else value


def bounds(value: float | Spread) -> tuple[float, float]:
    """The range of values a run can get."""
    if isinstance(value, Spread):
        return value.low, value.high
    return value, value


def draw(value: float | Spread, rng: np.random.Generator) -> float:
    """A run's value: drawn from a spread (one or more normals from ``rng``), else as given."""
    return value.draw(rng) if isinstance(value, Spread) else value
