"""Unscented Kalman filter: an adapter over ``filterpy.kalman.UnscentedKalmanFilter``.

filterpy supplies the Merwe scaled sigma points, their weights and the unscented
transform of the prediction. The adapter (a private subclass) changes three things:

- ``compute_process_sigmas`` pushes all ``2n + 1`` sigma points through
  ``dynamics.f`` in one batched call (filterpy calls ``fx`` once per point);
- ``Q`` is taken from ``dynamics.process_noise`` at the current mean before each
  predict, and ``R = measurement.noise(x_pred)`` is passed per update;
- the update evaluates ``h`` on all sigma points in one call and computes the gain
  with a Cholesky solve (filterpy inverts ``S``); the covariance is
  ``P - K S K^T``, symmetrised and PSD-checked.

The adapter owns the mapping between :class:`Gaussian` and filterpy's ``x``/``P``
fields; no caller sets them. filterpy is imported in this module only.

With ``alpha = 1, kappa = 0`` (the defaults) the centre weight is zero and the other
weights are ``1 / (2n)``, which keeps the transform well conditioned; the classic
``alpha = 1e-3`` gives centre weights near ``-1e6`` and loses about six digits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import scipy.linalg
from filterpy.kalman import MerweScaledSigmaPoints
from filterpy.kalman import UnscentedKalmanFilter as _FilterpyUKF
from filterpy.kalman import unscented_transform as _ut

from estimators.base import Estimator, StepInfo
from estimators.errors import EstimatorConfigError
from estimators.gaussian import Gaussian
from estimators.interfaces import Dynamics, FloatArray, Measurement
from estimators.kalman import chol_solve, nis, psd_repair, symmetrize

__all__ = ["UKFConfig", "UnscentedKalmanFilter", "make"]


@dataclass(frozen=True, slots=True, kw_only=True)
class UKFConfig:
    """Configuration of the unscented Kalman filter (Merwe scaled sigma points).

    Parameters
    ----------
    alpha : float
        Spread of the sigma points, in (0, 1].
    beta : float
        Prior-knowledge weight (2 is optimal for Gaussians).
    kappa : float
        Secondary scaling; ``n + kappa`` must be positive.
    """

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 < float(self.alpha) <= 1.0:
            raise EstimatorConfigError(f"alpha must be in (0, 1], got {self.alpha}")
        for name in ("alpha", "beta", "kappa"):
            object.__setattr__(self, name, float(getattr(self, name)))


def _sqrt_psd(P: FloatArray) -> FloatArray:
    """Upper factor ``U`` with ``U^T U = P``; falls back to a symmetric root when singular."""
    try:
        return scipy.linalg.cholesky(P, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(symmetrize(P))
        return (V * np.sqrt(np.maximum(lam, 0.0))) @ V.T


class _BatchedUKF(_FilterpyUKF):
    """filterpy's UKF with batched sigma-point propagation and a Cholesky update."""

    def __init__(self, dynamics: Any, n: int, p: int, points: MerweScaledSigmaPoints) -> None:
        super().__init__(
            dim_x=n, dim_z=p, dt=dynamics.dt_s, hx=None, fx=None, points=points, sqrt_fn=_sqrt_psd
        )
        self._dynamics = dynamics

    def compute_process_sigmas(self, dt: float, fx: Any = None, **fx_args: Any) -> None:
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = np.asarray(self._dynamics.f(sigmas, fx_args["u"]), dtype=np.float64)

    def update_batched(
        self, z: FloatArray, R: FloatArray, measurement: Measurement
    ) -> tuple[FloatArray, FloatArray, int]:
        sigmas_h = np.atleast_2d(np.asarray(measurement.h(self.sigmas_f), dtype=np.float64))
        zp, S = _ut(sigmas_h, self.Wm, self.Wc, R)
        S = symmetrize(S)
        dx = self.sigmas_f - self.x
        dz = sigmas_h - zp
        Pxz = (dx * self.Wc[:, None]).T @ dz  # (n, p)
        Kt = chol_solve(S, Pxz.T)  # S K^T = Pxz^T
        e = z - zp
        self.x = self.x + Kt.T @ e
        P, repairs = psd_repair(self.P - Kt.T @ S @ Kt)
        self.P = P
        self.S = S
        self.y = e
        self.K = Kt.T
        self.x_post, self.P_post = self.x.copy(), self.P.copy()
        return e, S, repairs


class UnscentedKalmanFilter(Estimator):
    """Unscented Kalman filter with sigma points pushed through ``f`` in one call.

    Parameters
    ----------
    dynamics, measurement, config, rng
        See :class:`estimators.base.Estimator`; ``config`` is a :class:`UKFConfig`;
        ``rng`` is unused.

    References
    ----------
    Wan & van der Merwe (2000), "The unscented Kalman filter for nonlinear estimation".
    R. Labbe, filterpy, ``filterpy.kalman.UnscentedKalmanFilter``.
    """

    name: ClassVar[str] = "ukf"
    config_type: ClassVar[type] = UKFConfig

    def __init__(
        self,
        dynamics: Dynamics,
        measurement: Measurement,
        config: UKFConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        super().__init__(dynamics, measurement, config, rng)
        cfg: UKFConfig = self.config
        if self._n + cfg.kappa <= 0:
            raise EstimatorConfigError(f"ukf: n + kappa must be positive (n = {self._n})")
        points = MerweScaledSigmaPoints(
            self._n, alpha=cfg.alpha, beta=cfg.beta, kappa=cfg.kappa, sqrt_method=_sqrt_psd
        )
        self._kf = _BatchedUKF(dynamics, self._n, self._p, points)

    def _reset(self, prior: Gaussian) -> None:
        self._kf.x = np.array(prior.mean)
        self._kf.P = np.array(prior.cov)

    def _predict(self, u: FloatArray) -> StepInfo:
        kf = self._kf
        kf.Q = np.array(self.dynamics.process_noise(kf.x, u), dtype=np.float64)
        kf.predict(u=u)
        kf.P, repairs = psd_repair(kf.P)
        return StepInfo(repairs=repairs)

    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        R = np.asarray(measurement.noise(self._kf.x), dtype=np.float64)
        e, S, repairs = self._kf.update_batched(y, R, measurement)
        return StepInfo(innovation=e, innovation_cov=S, nis=float(nis(e, S)), repairs=repairs)

    def _estimate(self) -> Gaussian:
        return Gaussian._trusted(self._kf.x, self._kf.P)


def make(
    dynamics: Dynamics,
    measurement: Measurement,
    config: UKFConfig | None = None,
    rng: np.random.Generator | None = None,
) -> UnscentedKalmanFilter:
    """Factory used by the registry."""
    return UnscentedKalmanFilter(dynamics, measurement, config, rng)
