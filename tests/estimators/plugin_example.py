"""A third-party estimator as a plug-in author would write it (used by test_registry).

The registry test copies this file into a temporary directory, next to a
``*.dist-info`` whose ``entry_points.txt`` registers ``REGISTRATION`` in the group
``necrotherm.estimators``, so the plug-in arrives through the real entry-point path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators import Estimator, Gaussian, Registration, StepInfo


@dataclass(frozen=True, slots=True, kw_only=True)
class InfoConfig:
    """Config of the example plug-in."""

    scale_q: float = 1.0


class InformationEKF(Estimator):
    """An EKF in information form (a second, independent implementation)."""

    name = "info-ekf"
    config_type = InfoConfig

    def _reset(self, prior: Gaussian) -> None:
        self._x, self._P = np.array(prior.mean), np.array(prior.cov)

    def _predict(self, u):
        F, _ = self.dynamics.jacobian(self._x, u)
        Q = self.config.scale_q * np.asarray(self.dynamics.process_noise(self._x, u))
        self._x = np.asarray(self.dynamics.f(self._x, u))
        P = F @ self._P @ F.T + Q
        self._P = 0.5 * (P + P.T)
        return None

    def _update(self, y, measurement):
        H = np.asarray(measurement.jacobian(self._x))
        R = np.asarray(measurement.noise(self._x))
        e = y - np.asarray(measurement.h(self._x))
        S = H @ self._P @ H.T + R
        Y = np.linalg.solve(self._P, np.eye(len(self._x))) + H.T @ np.linalg.solve(R, H)
        P = np.linalg.solve(Y, np.eye(len(self._x)))
        self._P = 0.5 * (P + P.T)
        self._x = self._x + self._P @ H.T @ np.linalg.solve(R, e)
        return StepInfo(innovation=e, innovation_cov=S, nis=float(e @ np.linalg.solve(S, e)))

    def _estimate(self) -> Gaussian:
        return Gaussian(self._x, self._P)


def make(dynamics, measurement, config=None, rng=None):
    """Information-form EKF (example plug-in)."""
    return InformationEKF(dynamics, measurement, config, rng)


REGISTRATION = Registration(
    name="info-ekf",
    factory=make,
    config_type=InfoConfig,
    summary="information-form EKF (test plug-in)",
    conformance={},
)
