"""Error model ``timing``: an imaging sensor that reports every few seconds, and late.

A monitoring modality (MR thermometry, ultrasound elastography) acquires a frame every
``frame_interval_s`` and delivers it ``latency_s`` after the acquisition. Between
deliveries the estimators see NaN; a delivered reading is the dose at its acquisition
time. The simulation loop applies it at its own time where the estimator can replay
(``control.simulation``); otherwise the estimator takes it on arrival, as if it were
of the present.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from plant.bioheat import TimeScheme
from plant.error_models import ErrorModel
from plant.errors import ConfigError
from plant.registry import Registration
from plant.sensors import Sensor
from plant.validation import check_nonnegative, check_positive

if TYPE_CHECKING:
    from plant.target import Truth

__all__ = ["TIMING", "SensorTiming", "TimedSensor", "at_capture_time", "latency_steps"]

#: Longest latency accepted (s).
MAX_LATENCY_S = 600.0


def _whole_steps(name: str, seconds: float, dt_s: float) -> int:
    steps = seconds / dt_s
    if not math.isclose(steps, round(steps), abs_tol=1e-9):
        raise ConfigError(f"{name} must be a whole number of {dt_s:g} s steps, got {seconds:g}")
    return round(steps)


@dataclass(frozen=True, slots=True)
class SensorTiming(ErrorModel):
    """A frame every ``frame_interval_s``, each delivered ``latency_s`` after it was taken.

    Parameters
    ----------
    frame_interval_s
        Time between acquisitions (s); a whole number of plant steps (1 s), >= 1 step.
    latency_s
        Delay from acquisition to delivery (s); a whole number of steps, >= 0.
    """

    frame_interval_s: float = 1.0
    latency_s: float = 0.0

    def __post_init__(self) -> None:
        check_positive("frame_interval_s", self.frame_interval_s)
        check_nonnegative("latency_s", self.latency_s)
        if self.latency_s > MAX_LATENCY_S:
            raise ConfigError(
                f"latency_s must be at most {MAX_LATENCY_S:g} s, got {self.latency_s:g}"
            )
        dt = TimeScheme().dt_s  # the studies' plant step
        if _whole_steps("frame_interval_s", self.frame_interval_s, dt) < 1:
            raise ConfigError(f"frame_interval_s must be at least one step ({dt:g} s)")
        _whole_steps("latency_s", self.latency_s, dt)

    @property
    def frame_steps(self) -> int:
        """Steps between acquisitions."""
        return round(self.frame_interval_s / TimeScheme().dt_s)

    @property
    def latency_steps(self) -> int:
        """Steps from acquisition to delivery."""
        return round(self.latency_s / TimeScheme().dt_s)

    def sensor(self, sensor: Sensor) -> Sensor:
        return TimedSensor(sensor, self.frame_steps, self.latency_steps)


class TimedSensor:
    """``sensor`` read every ``frame_steps`` and delivered ``latency_steps`` late (a ``Sensor``).

    The inner sensor is read at every step, so its random draws stay those of every
    other controller's run. ``latency_steps`` and :meth:`acquires` tell the
    simulation loop which steps a late reading belongs to.
    """

    def __init__(self, sensor: Sensor, frame_steps: int, latency_steps: int) -> None:
        self.inner = sensor
        self.frame_steps = int(frame_steps)
        self.latency_steps = int(latency_steps)
        self._taken: dict[int, np.ndarray] = {}

    def acquires(self, k: int) -> bool:
        """Whether a frame is taken at step ``k`` (and delivered at ``k + latency_steps``)."""
        return k % self.frame_steps == 0

    def observe(self, truth: Truth, k: int, rng: np.random.Generator) -> np.ndarray:
        """What arrives at step ``k``: the frame taken at ``k - latency_steps``, or NaN."""
        reading = np.array(self.inner.observe(truth, k, rng), dtype=float)
        if self.acquires(k):
            self._taken[k] = reading
        delivered = self._taken.pop(k - self.latency_steps, None)
        return np.full_like(reading, math.nan) if delivered is None else delivered


def latency_steps(errors: Iterable[ErrorModel]) -> int:
    """Steps by which ``errors`` delay a reading (0 without a timing error)."""
    return sum(e.latency_steps for e in errors if isinstance(e, SensorTiming))


def at_capture_time(y: np.ndarray, latency: int) -> np.ndarray:
    """Readings indexed by arrival, moved back to the step each was taken (NaN at the end)."""
    y = np.asarray(y, dtype=float)
    if latency <= 0:
        return y.copy()
    out = np.full_like(y, math.nan)
    out[:-latency] = y[latency:]
    return out


def _itself(params: SensorTiming) -> SensorTiming:
    return params


TIMING = Registration(
    "timing",
    _itself,
    SensorTiming,
    "a frame every frame_interval_s, delivered latency_s late (NaN in between)",
)
