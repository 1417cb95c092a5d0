"""Extended Kalman filter over many independent runs at once (for Monte Carlo).

:class:`BatchEKF` holds ``B`` beliefs (means ``(B, n)``, covariances ``(B, n, n)``)
and advances all of them with one batched call of each model function per step, then
the EKF's own predict and update (:func:`estimators.kalman.predict_repaired` and
:func:`estimators.kalman.update_repaired`, which take one belief or a batch).
Run ``b`` of a ``BatchEKF`` equals an ``ExtendedKalmanFilter`` (default config) fed the
same inputs and measurements, to round-off (with a scalar measurement both run the
same compiled per-belief kernels of :mod:`estimators.compiled`).

It is not an :class:`~estimators.base.Estimator` (whose beliefs are single
Gaussians); it has the same verbs over a batch axis.
"""

from __future__ import annotations

import numpy as np

from estimators.errors import EstimatorError
from estimators.gaussian import Gaussian
from estimators.interfaces import (
    ArrayLike,
    Dynamics,
    FloatArray,
    Measurement,
    linearize_dynamics,
    linearize_measurement,
)
from estimators.kalman import predict_repaired, update_repaired

__all__ = ["BatchEKF"]


class BatchEKF:
    """Vectorised EKF over ``B`` independent runs.

    Parameters
    ----------
    dynamics : Dynamics
        Must accept ``x (B, n)`` with ``u (B, m)``.
    measurement : Measurement
        Must accept ``x (B, n)``.

    Examples
    --------
    >>> from estimators.linear import LinearDynamics, LinearMeasurement
    >>> bekf = BatchEKF(
    ...     LinearDynamics([[1.0]], [[0.0]], [[0.1]]), LinearMeasurement([[1.0]], [[1.0]])
    ... )
    >>> bekf.reset(Gaussian([0.0], [[1.0]]), batch=3)
    >>> means, covs = bekf.step(np.zeros(3), np.array([[1.0], [np.nan], [2.0]]))
    >>> np.round(means[:, 0], 4)
    array([0.5238, 0.    , 1.0476])
    """

    def __init__(self, dynamics: Dynamics, measurement: Measurement) -> None:
        if not isinstance(dynamics, Dynamics) or not isinstance(measurement, Measurement):
            raise EstimatorError("BatchEKF needs a Dynamics and a Measurement")
        self.dynamics = dynamics
        self.measurement = measurement
        self._n = int(dynamics.dim)
        self._p = len(measurement.output_names)
        self._x: FloatArray | None = None
        self._P: FloatArray | None = None
        self.nis: FloatArray = np.empty(0)
        """NIS of the last update per run, shape (B,) (NaN where y was missing)."""
        self.repairs = 0
        """Covariance repairs made since :meth:`reset`."""

    def reset(
        self,
        prior: Gaussian | tuple[ArrayLike, ArrayLike],
        batch: int | None = None,
    ) -> None:
        """Start from a common prior (``Gaussian`` and ``batch``) or per-run ``(means, covs)``."""
        if isinstance(prior, Gaussian):
            if batch is None or batch < 1:
                raise EstimatorError("BatchEKF.reset: give batch >= 1 with a Gaussian prior")
            x = np.broadcast_to(prior.mean, (batch, self._n)).copy()
            P = np.broadcast_to(prior.cov, (batch, self._n, self._n)).copy()
        else:
            x = np.array(prior[0], dtype=np.float64)
            P = np.array(prior[1], dtype=np.float64)
            if x.ndim != 2 or x.shape[1] != self._n or P.shape != (x.shape[0], self._n, self._n):
                raise EstimatorError(
                    f"BatchEKF.reset: need means (B, {self._n}) and covs (B, {self._n}, "
                    f"{self._n}), got {x.shape} and {P.shape}"
                )
        self._x, self._P = x, P
        self.nis = np.full(x.shape[0], np.nan)
        self.repairs = 0

    def _ready(self) -> tuple[FloatArray, FloatArray]:
        if self._x is None or self._P is None:
            raise EstimatorError("BatchEKF: call reset first")
        return self._x, self._P

    @property
    def batch(self) -> int:
        """Number of runs ``B``."""
        return int(self._ready()[0].shape[0])

    @property
    def means(self) -> FloatArray:
        """Current means, shape (B, n) (a copy)."""
        return self._ready()[0].copy()

    @property
    def covs(self) -> FloatArray:
        """Current covariances, shape (B, n, n) (a copy)."""
        return self._ready()[1].copy()

    def predict(self, u: ArrayLike) -> None:
        """Propagate every run; ``u`` has shape (B,) (scalar inputs) or (B, m)."""
        x, P = self._ready()
        ua = np.asarray(u, dtype=np.float64)
        if ua.ndim == 1:
            ua = ua[:, None]
        if ua.ndim != 2 or ua.shape[0] != x.shape[0]:
            raise EstimatorError(f"BatchEKF.predict: u must be (B,) or (B, m), got {ua.shape}")
        if not np.all(np.isfinite(ua)):
            raise EstimatorError("BatchEKF.predict: u contains NaN or inf")
        fx, F, Q = linearize_dynamics(self.dynamics, x, ua)
        self._x, self._P, r = predict_repaired(fx, P, F, Q)  # the EKF's predict
        self.repairs += r

    def update(self, y: ArrayLike) -> None:
        """Condition every run on its row of ``y (B, p)`` (or ``(B,)`` for p = 1).

        A row with any NaN is missing: that run is left as predicted.
        """
        x, P = self._ready()
        ya = np.asarray(y, dtype=np.float64)
        if ya.ndim == 1 and self._p == 1:
            ya = ya[:, None]
        if ya.shape != (x.shape[0], self._p):
            raise EstimatorError(
                f"BatchEKF.update: y must be ({x.shape[0]}, {self._p}), got {ya.shape}"
            )
        seen = ~np.any(np.isnan(ya), axis=1)
        self.nis = np.full(x.shape[0], np.nan)
        if not seen.any():
            return
        all_seen = bool(seen.all())
        xs, Ps, ys = (x, P, ya) if all_seen else (x[seen], P[seen], ya[seen])
        y_pred, H, R = linearize_measurement(self.measurement, xs)
        res, r = update_repaired(xs, Ps, ys, y_pred, H, R)  # the EKF's update
        x_post, P_post, nis = res.x, res.P, np.asarray(res.nis, dtype=np.float64)
        self.repairs += r
        if all_seen:
            self._x, self._P = x_post, P_post
            self.nis = nis
        else:
            self._x = x.copy()
            self._P = P.copy()
            self._x[seen], self._P[seen] = x_post, P_post
            self.nis[seen] = nis

    def step(self, u: ArrayLike, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``predict(u)`` then ``update(y)``; returns ``(means, covs)``."""
        self.predict(u)
        self.update(y)
        return self.means, self.covs
