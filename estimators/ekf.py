"""Extended Kalman filter (the paper's estimator), with an optional iterated update.

Predict: ``x' = f(x, u)``, ``P' = F P F^T + Q(x, u)`` with ``F = df/dx`` at the
current mean. Update: linearise ``h`` at the predicted mean (or, with
``iterations > 1``, Gauss-Newton iterate the linearisation point as in the iterated
EKF), Cholesky-solved gain, Joseph-form covariance. ``R(x)`` is evaluated at the
linearisation point, which matters for relative (state-dependent) sensor noise.

Optional mean constraints (off by default) implement what the physics implies
without the estimator knowing the physics: ``nonnegative_states`` clips those
components of the mean at zero, ``nondecreasing_states`` keeps them at or above the
previous step's estimate. The projection moves the mean only (estimate projection);
the covariance is left as computed.

References
----------
Bell & Cathey (1993), "The iterated Kalman filter update as a Gauss-Newton method".
Simon (2010), "Kalman filtering with state constraints: a survey".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from estimators.base import Estimator, StepInfo, _step_info
from estimators.compiled import condition_scalar
from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.gaussian import Gaussian
from estimators.interfaces import Dynamics, FloatArray, Measurement, f_and_jacobian
from estimators.kalman import condition_on, predict_repaired, psd_repair

__all__ = ["EKFConfig", "ExtendedKalmanFilter", "make"]

_NAN = float("nan")
_F64 = np.dtype(np.float64)


def _indices(value: tuple[int, ...], name: str) -> tuple[int, ...]:
    try:
        out = tuple(int(i) for i in value)
    except (TypeError, ValueError):
        raise EstimatorConfigError(f"{name} must be a tuple of state indices") from None
    if any(i < 0 for i in out):
        raise EstimatorConfigError(f"{name} must hold non-negative state indices, got {out}")
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class EKFConfig:
    """Configuration of :class:`ExtendedKalmanFilter`.

    Parameters
    ----------
    iterations : int
        Gauss-Newton iterations of the update (1: the standard EKF).
    nonnegative_states : tuple of int
        State indices whose mean is clipped at zero (e.g. an accumulated dose).
    nondecreasing_states : tuple of int
        State indices whose mean may not fall below the previous step's estimate.
    """

    iterations: int = 1
    nonnegative_states: tuple[int, ...] = ()
    nondecreasing_states: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if int(self.iterations) < 1:
            raise EstimatorConfigError(f"iterations must be >= 1, got {self.iterations}")
        object.__setattr__(self, "iterations", int(self.iterations))
        for name in ("nonnegative_states", "nondecreasing_states"):
            object.__setattr__(self, name, _indices(getattr(self, name), name))


class ExtendedKalmanFilter(Estimator):
    """Extended Kalman filter over any :class:`~estimators.interfaces.Dynamics`.

    Parameters
    ----------
    dynamics, measurement, config, rng
        See :class:`estimators.base.Estimator`; ``config`` is an :class:`EKFConfig`;
        ``rng`` is unused.

    Examples
    --------
    >>> from estimators.linear import LinearDynamics, LinearMeasurement
    >>> ekf = ExtendedKalmanFilter(
    ...     LinearDynamics([[1.0]], [[0.0]], [[0.1]]), LinearMeasurement([[1.0]], [[1.0]])
    ... )
    >>> ekf.reset(Gaussian([0.0], [[1.0]]))
    >>> round(float(ekf.step(0.0, 1.0).mean[0]), 4)
    0.5238
    """

    name: ClassVar[str] = "ekf"
    config_type: ClassVar[type] = EKFConfig

    def __init__(
        self,
        dynamics: Dynamics,
        measurement: Measurement,
        config: EKFConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        super().__init__(dynamics, measurement, config, rng)
        cfg: EKFConfig = self.config
        for i in (*cfg.nonnegative_states, *cfg.nondecreasing_states):
            if i >= self._n:
                raise EstimatorConfigError(f"ekf: constrained state index {i} >= dim {self._n}")
        self._nonneg = np.array(cfg.nonnegative_states, dtype=np.intp)
        self._nondec = np.array(cfg.nondecreasing_states, dtype=np.intp)
        self._constrained = bool(self._nonneg.size or self._nondec.size)

    def _constrain(self) -> None:
        if self._nondec.size:
            self._x[self._nondec] = np.maximum(self._x[self._nondec], self._floor)
        if self._nonneg.size:
            self._x[self._nonneg] = np.maximum(self._x[self._nonneg], 0.0)

    def _reset(self, prior: Gaussian) -> None:
        self._x = np.array(prior.mean)
        self._P = np.array(prior.cov)
        self._floor = self._x[self._nondec].copy()

    def _predict(self, u: FloatArray) -> StepInfo | None:
        x = self._x
        fx, F = f_and_jacobian(self.dynamics, x, u)
        Q = np.asarray(self.dynamics.process_noise(x, u))
        if self._nondec.size:
            self._floor = x[self._nondec].copy()
        # x: a new array (the constraints write into it)
        self._x, self._P, repairs = predict_repaired(fx, self._P, F, Q)
        if self._constrained:
            self._constrain()
        return StepInfo(repairs=repairs) if repairs else None

    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        x0, P0 = self._x, self._P
        H = np.asarray(measurement.jacobian(x0), dtype=_F64)
        R = np.asarray(measurement.noise(x0), dtype=_F64)
        y_pred = np.asarray(measurement.h(x0), dtype=_F64)
        if self.config.iterations == 1 and H.shape == (1, self._n) and R.shape == (1, 1):
            return self._update_scalar(y - y_pred, H, R)
        res = first = condition_on(x0, P0, y, y_pred, H, R)
        for _ in range(self.config.iterations - 1):
            xi = res.x
            H = np.asarray(measurement.jacobian(xi))
            R = np.asarray(measurement.noise(xi))
            y_lin = np.asarray(measurement.h(xi)) + H @ (x0 - xi)
            res = condition_on(x0, P0, y, y_lin, H, R)
        self._P, repairs = psd_repair(res.P, symmetric=True)
        self._x = res.x  # a new array from the kernel (the constraints write into it)
        if self._constrained:
            self._constrain()
        # innovation statistics refer to the prior linearisation (the standard NIS)
        return _step_info(True, first.innovation, first.S, float(first.nis), _NAN, False, repairs)

    def _update_scalar(self, e: FloatArray, H: FloatArray, R: FloatArray) -> StepInfo:
        """The standard update for one scalar measurement, in one compiled call."""
        e0 = float(e[0])
        x, P, s, pd = condition_scalar(self._x, self._P, e0, H[0], float(R[0, 0]))
        if not s > 0.0:
            raise EstimatorError(f"{self.name}: innovation covariance is not positive definite")
        self._P, repairs = (P, 0) if pd else psd_repair(P, symmetric=True)
        self._x = x
        if self._constrained:
            self._constrain()
        return _step_info(True, e, np.array([[s]]), e0 * e0 / s, _NAN, False, repairs)

    def _estimate(self) -> Gaussian:
        # the filter never writes into its arrays after this (each step makes new ones)
        return Gaussian._owned(self._x, self._P)


def make(
    dynamics: Dynamics,
    measurement: Measurement,
    config: EKFConfig | None = None,
    rng: np.random.Generator | None = None,
) -> ExtendedKalmanFilter:
    """Factory used by the registry (the constructor)."""
    return ExtendedKalmanFilter(dynamics, measurement, config, rng)
