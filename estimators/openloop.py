"""Open-loop baseline: model prediction only.

The mean follows the dynamics and the covariance is propagated through the Jacobian
(``P' = F P F^T + Q``); measurements are never used, but the innovation and NIS they
would have produced are still reported, so the baseline can be shown beside every
filter (a filter is not always better than the model: under dose-model or sensor
errors it can read the mismatch as a state error).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from estimators.base import Estimator, StepInfo, step_info
from estimators.gaussian import Gaussian
from estimators.interfaces import (
    Dynamics,
    FloatArray,
    Measurement,
    linearize_dynamics,
    linearize_measurement,
)
from estimators.kalman import nis, predict_repaired, symmetrize
from estimators.numeric import NAN

__all__ = ["OpenLoop", "OpenLoopConfig", "make"]


@dataclass(frozen=True, slots=True, kw_only=True)
class OpenLoopConfig:
    """Configuration of :class:`OpenLoop` (it has no settings)."""


class OpenLoop(Estimator):
    """Model prediction with linearised covariance propagation; ignores measurements.

    Parameters
    ----------
    dynamics, measurement, config, rng
        See :class:`estimators.base.Estimator`; ``rng`` is unused.
    """

    name: ClassVar[str] = "openloop"
    config_type: ClassVar[type] = OpenLoopConfig
    uses_measurements: ClassVar[bool] = False

    def _reset(self, prior: Gaussian) -> None:
        self._x = np.array(prior.mean)
        self._P = np.array(prior.cov)

    def _predict(self, u: FloatArray) -> StepInfo | None:
        fx, F, Q = linearize_dynamics(self.dynamics, self._x, u)
        self._x, self._P, repairs = predict_repaired(fx, self._P, F, Q)
        return StepInfo(repairs=repairs) if repairs else None

    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        y_pred, H, R = linearize_measurement(measurement, self._x)
        S = symmetrize(H.dot(self._P).dot(H.T) + R)
        e = y - y_pred
        if S.shape == (1, 1):
            s, e0 = float(S[0, 0]), float(e[0])
            v = e0 * (e0 / s) if s > 0.0 else NAN  # nis(e, S) for a scalar measurement
        else:
            try:
                v = float(nis(e, S))
            except ValueError:
                v = NAN
        return step_info(updated=False, innovation=e, innovation_cov=S, nis=v)

    def _estimate(self) -> Gaussian:
        # the filter never writes into its arrays after this (each step makes new ones)
        return Gaussian.handed_over(self._x, self._P)


def make(
    dynamics: Dynamics,
    measurement: Measurement,
    config: OpenLoopConfig | None = None,
    rng: np.random.Generator | None = None,
) -> OpenLoop:
    """Factory used by the registry: ``OpenLoop(dynamics, measurement, config, rng)``."""
    return OpenLoop(dynamics, measurement, config, rng)
