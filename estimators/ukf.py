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
from filterpy.kalman import MerweScaledSigmaPoints
from filterpy.kalman import UnscentedKalmanFilter as _FilterpyUKF
from filterpy.kalman import unscented_transform as _ut
from scipy.linalg.lapack import dpotrf as _dpotrf

from estimators.base import Estimator, StepInfo, step_info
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

    Notes
    -----
    The sigma points lie ``sqrt(alpha^2 (n + kappa))`` standard deviations from
    the mean: 3 sd for the joint model's ``n = 9`` states at the defaults, which
    puts a shift of prior sd 0.35 at -1.04 (a sensor reading negative doses) and
    d_alpha beyond the range the parametric model was trained on. ``kappa = 3 - n``
    (Julier's choice, ``sqrt 3`` sd, the centre weight then negative for the mean
    and 0 for the covariance at ``alpha = 1, beta = 2``) keeps them inside. Measured
    on the ``joint`` preset (20 runs per condition): the NIS rose from 0.1-0.5 to
    0.2-0.8 (latent noise 0.01), and at the preset's 0.002 the coverage under a
    -50 % shift rose from 0.78 to 0.85 while the mean NEES of T fell in 11 of the
    other 14 conditions, most of them already below its band (wider, not better
    calibrated), so the default is unchanged.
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
    """Upper factor ``U`` with ``U^T U = P``; falls back to a symmetric root when singular.

    The LAPACK call ``scipy.linalg.cholesky(P, lower=False, check_finite=False)``
    makes, without its argument handling (a few microseconds per call).
    """
    U, info = _dpotrf(P, lower=0, clean=1, overwrite_a=0)
    if info == 0:
        return U
    lam, V = np.linalg.eigh(symmetrize(P))
    return (V * np.sqrt(np.maximum(lam, 0.0))) @ V.T


class _BatchedUKF(_FilterpyUKF):
    """filterpy's UKF with batched sigma-point propagation and a Cholesky update.

    ``predict`` runs filterpy's steps (sigma points, batched ``f``, filterpy's
    unscented transform, sigma points re-drawn from the prediction) with the sigma
    points built in one array operation instead of filterpy's per-point loop; the
    values are the same as ``MerweScaledSigmaPoints.sigma_points``.
    """

    def __init__(self, dynamics: Any, n: int, p: int, points: MerweScaledSigmaPoints) -> None:
        super().__init__(
            dim_x=n, dim_z=p, dt=dynamics.dt_s, hx=None, fx=None, points=points, sqrt_fn=_sqrt_psd
        )
        self._dynamics = dynamics
        lambda_ = points.alpha**2 * (n + points.kappa) - n  # as in sigma_points
        self._scale = lambda_ + n

    def _sigma_points(self, x: FloatArray, P: FloatArray) -> FloatArray:
        """``points_fn.sigma_points(x, P)``: rows ``x``, ``x + U[k]``, ``x - U[k]``."""
        n = x.shape[0]
        U = _sqrt_psd(self._scale * P)
        sigmas = np.empty((2 * n + 1, n))
        sigmas[0] = x
        np.subtract(x, -U, out=sigmas[1 : n + 1])
        np.subtract(x, U, out=sigmas[n + 1 :])
        return sigmas

    def compute_process_sigmas(self, dt: float, fx: Any = None, **fx_args: Any) -> None:
        sigmas = self._sigma_points(self.x, self.P)
        u = fx_args["u"]
        # One input for every point, tiled to (2n + 1, m): models must broadcast a (m,)
        # input, but matching leading axes are the cheap case for array code (the
        # NSS spends about 8 us broadcasting otherwise).
        U = np.empty((sigmas.shape[0], u.shape[-1]))
        U[:] = u
        self.sigmas_f = np.asarray(self._dynamics.f(sigmas, U), dtype=np.float64)

    def predict(
        self, dt: float | None = None, UT: Any = None, fx: Any = None, **fx_args: Any
    ) -> None:
        self.compute_process_sigmas(dt, fx, **fx_args)
        self.x, self.P = _ut(self.sigmas_f, self.Wm, self.Wc, self.Q)
        # filterpy 2.0 re-draws the sigma points from the predicted mean and covariance
        self.sigmas_f = self._sigma_points(self.x, self.P)
        self.x_prior, self.P_prior = self.x, self.P  # never written in place

    def update_batched(
        self, z: FloatArray, R: FloatArray, measurement: Measurement
    ) -> tuple[FloatArray, FloatArray, float, int]:
        """Condition on ``z``; returns the innovation, ``S``, the NIS and the repairs."""
        sigmas_h = np.asarray(measurement.h(self.sigmas_f), dtype=np.float64)
        if sigmas_h.ndim < 2:
            sigmas_h = np.atleast_2d(sigmas_h)
        zp, S = _ut(sigmas_h, self.Wm, self.Wc, R)
        S = symmetrize(S)
        dx = self.sigmas_f - self.x
        dz = sigmas_h - zp
        Pxz = (dx * self.Wc[:, None]).T.dot(dz)  # (n, p)
        Kt = chol_solve(S, Pxz.T)  # S K^T = Pxz^T
        K = Kt.T
        e = z - zp
        self.x = self.x + K.dot(e)
        P, repairs = psd_repair(self.P - K.dot(S).dot(Kt))
        self.P = P
        self.S = S
        self.y = e
        self.K = K
        self.x_post, self.P_post = self.x, self.P  # never written in place
        if S.shape == (1, 1):
            e0 = float(e[0])
            v = e0 * (e0 / float(S[0, 0]))  # nis(e, S): chol_solve checked S > 0
        else:
            v = float(nis(e, S))
        return e, S, v, repairs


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

    def _predict(self, u: FloatArray) -> StepInfo | None:
        kf = self._kf
        kf.Q = np.array(self.dynamics.process_noise(kf.x, u), dtype=np.float64)
        kf.predict(u=u)
        kf.P, repairs = psd_repair(kf.P)
        return StepInfo(repairs=repairs) if repairs else None

    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        R = np.asarray(measurement.noise(self._kf.x), dtype=np.float64)
        e, S, v, repairs = self._kf.update_batched(y, R, measurement)
        return step_info(updated=True, innovation=e, innovation_cov=S, nis=v, repairs=repairs)

    def _estimate(self) -> Gaussian:
        # the adapter never writes into x or P after this (each step makes new ones)
        return Gaussian.handed_over(self._kf.x, self._kf.P)


def make(
    dynamics: Dynamics,
    measurement: Measurement,
    config: UKFConfig | None = None,
    rng: np.random.Generator | None = None,
) -> UnscentedKalmanFilter:
    """Factory used by the registry."""
    return UnscentedKalmanFilter(dynamics, measurement, config, rng)
