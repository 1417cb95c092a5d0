"""Bootstrap particle filter, vectorised over particles.

Predict: each particle moves through ``f`` (one batched call) plus a draw from
``N(0, Q(x, u))``. Update: log-weights gain ``log N(y; h(x_i), R(x_i))`` (one batched
call each); weights are normalised with a log-sum-exp. Resampling is deferred to the
start of the next predict and happens only when the effective sample size fell below
``resample_threshold * n_particles``; the estimate after an update is therefore the
weighted mean and covariance of the (not yet resampled) particles, which has the
lower Monte Carlo variance.

Optional roughening (Gordon, Salmond & Smith 1993) adds, after resampling, Gaussian
jitter with per-component standard deviation ``roughening * E_j * N^(-1/n)`` where
``E_j`` is the range of component ``j`` over the particles.

The prior is sampled at :meth:`reset`, from the estimator's random stream.

References
----------
Gordon, Salmond & Smith (1993), "Novel approach to nonlinear/non-Gaussian Bayesian
state estimation".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from estimators.base import Estimator, StepInfo
from estimators.compiled import diagonal_noise
from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.gaussian import Gaussian
from estimators.interfaces import Dynamics, FloatArray, Measurement
from estimators.kalman import nis, psd_repair
from estimators.numeric import NAN
from estimators.resampling import get_resampler

__all__ = ["PFConfig", "ParticleFilter", "make"]

#: Factor on the resampling threshold that absorbs the round-off of the ESS: the ESS
#: of ``N`` equal weights ``exp(-log N)`` comes out a few ulps below ``N``, so with
#: ``resample_threshold = 1`` uniform weights would be resampled.
_ESS_ROUNDING = 1.0 - 1e-9


@dataclass(frozen=True, slots=True, kw_only=True)
class PFConfig:
    """Configuration of :class:`ParticleFilter`.

    Parameters
    ----------
    n_particles : int
        Number of particles ``N``.
    resample_threshold : float
        Resample when ESS < ``resample_threshold * N`` (1.0: whenever the weights
        are not uniform, i.e. after every update; 0: never).
    resampler : {"systematic", "stratified", "multinomial"}
        Resampling scheme (:mod:`estimators.resampling`).
    roughening : float
        Roughening constant ``K`` (0 disables it).
    process_noise_at : {"particles", "mean"}
        Where ``Q(x, u)`` is evaluated: at every particle (exact for state-dependent
        noise) or once at the weighted mean (one model call instead of a batch; an
        approximation when ``Q`` depends on the state).
    """

    n_particles: int = 2000
    resample_threshold: float = 0.5
    resampler: Literal["systematic", "stratified", "multinomial"] = "systematic"
    roughening: float = 0.0
    process_noise_at: Literal["particles", "mean"] = "particles"

    def __post_init__(self) -> None:
        if int(self.n_particles) < 2:
            raise EstimatorConfigError(f"n_particles must be >= 2, got {self.n_particles}")
        object.__setattr__(self, "n_particles", int(self.n_particles))
        if not 0.0 <= float(self.resample_threshold) <= 1.0:
            raise EstimatorConfigError(
                f"resample_threshold must be in [0, 1], got {self.resample_threshold}"
            )
        if float(self.roughening) < 0.0:
            raise EstimatorConfigError(f"roughening must be >= 0, got {self.roughening}")
        get_resampler(self.resampler)
        if self.process_noise_at not in ("particles", "mean"):
            raise EstimatorConfigError(
                f"process_noise_at must be particles or mean, got {self.process_noise_at!r}"
            )


def _batched_chol(M: FloatArray) -> tuple[FloatArray, bool]:
    """Cholesky factors of ``M (..., n, n)`` and whether they are all one matrix.

    A broadcast ``M`` (zero strides on the batch axes, as constant-noise models
    return) is factorised once and returned as a single ``(n, n)`` factor.
    """
    if M.ndim == 2 or all(s == 0 for s in M.strides[:-2]):
        return _chol1(M.reshape(-1, *M.shape[-2:])[0]), True
    try:
        return np.linalg.cholesky(M), False
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(M)
        return V * np.sqrt(np.maximum(lam, 0.0))[..., None, :], False


def _logsumexp(a: FloatArray) -> float:
    """``log(sum(exp(a)))`` of a 1-D array, shifted by its maximum (no overflow).

    scipy's ``logsumexp`` gives the same value with several times the overhead
    (array-API dispatch), which at 10,000 particles is a tenth of a PF step.
    """
    m = float(np.max(a))
    if not math.isfinite(m):
        return m  # all -inf (every weight zero), or a +inf / NaN weight
    return m + math.log(float(np.sum(np.exp(a - m))))


def _noise(M: FloatArray, z: FloatArray) -> FloatArray:
    """Draws ``L_i z_i`` with ``L_i L_i^T = M_i``, from standard normals ``z (N, n)``.

    ``M`` is ``(n, n)`` (one covariance for every particle) or ``(N, n, n)``. When
    every ``M_i`` is diagonal with a positive diagonal (the usual state-dependent
    process noise), ``L_i`` is the square root of that diagonal: the product is
    then an element-wise one, with the values the Cholesky route gives, without
    factorising ``N`` matrices.
    """
    if M.ndim == 3 and M.shape == (*z.shape, z.shape[1]) and M.strides[0] != 0:
        draws, diagonal = diagonal_noise(M, z)  # one compiled pass
        if diagonal:
            return draws
    L, single = _batched_chol(M)
    return z @ L.T if single else (L @ z[..., None])[..., 0]


def _chol1(M: FloatArray) -> FloatArray:
    try:
        return np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(0.5 * (M + M.T))
        return V * np.sqrt(np.maximum(lam, 0.0))


class ParticleFilter(Estimator):
    """Bootstrap particle filter with log-weights and ESS-triggered resampling.

    Parameters
    ----------
    dynamics, measurement, config, rng
        See :class:`estimators.base.Estimator`; ``config`` is a :class:`PFConfig`;
        ``rng`` is required.

    Attributes
    ----------
    particles : ndarray, shape (N, n)
        Current particles (read-only view).
    log_weights : ndarray, shape (N,)
        Normalised log-weights (read-only view).
    """

    name: ClassVar[str] = "pf"
    config_type: ClassVar[type] = PFConfig
    stochastic: ClassVar[bool] = True

    def __init__(
        self,
        dynamics: Dynamics,
        measurement: Measurement,
        config: PFConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        super().__init__(dynamics, measurement, config, rng)
        self._resample = get_resampler(self.config.resampler)
        self._ess_value: float | None = None
        self._w: FloatArray | None = None

    @property
    def particles(self) -> FloatArray:
        """Current particles, shape (N, n)."""
        v = self._X.view()
        v.setflags(write=False)
        return v

    @property
    def log_weights(self) -> FloatArray:
        """Normalised log-weights, shape (N,)."""
        v = self._logw.view()
        v.setflags(write=False)
        return v

    def _set_log_weights(self, logw: FloatArray) -> None:
        """Replace the normalised log-weights (and forget what was derived from them)."""
        self._logw = logw
        self._w = None
        self._ess_value = None

    def _weights(self) -> FloatArray:
        """``exp(log-weights)``, kept until they change (read only by convention)."""
        if self._w is None:
            self._w = np.exp(self._logw)
        return self._w

    def _ess(self) -> float:
        """Effective sample size of the current weights (kept until they change)."""
        if self._ess_value is None:
            w = self._weights()
            self._ess_value = float(1.0 / np.dot(w, w))
        return self._ess_value

    def _reset(self, prior: Gaussian) -> None:
        N, n = self.config.n_particles, self._n
        L = _chol1(np.array(prior.cov))
        self._X = prior.mean + self.rng.standard_normal((N, n)) @ L.T
        self._set_log_weights(np.full(N, -math.log(N)))

    def _predict(self, u: FloatArray) -> StepInfo:
        cfg: PFConfig = self.config
        N = cfg.n_particles
        resampled = False
        if self._ess() < cfg.resample_threshold * N * _ESS_ROUNDING:
            idx = self._resample(self._logw, self.rng)
            self._X = self._X[idx]
            self._set_log_weights(np.full(N, -math.log(N)))
            resampled = True
            if cfg.roughening > 0.0:
                spread = np.ptp(self._X, axis=0)
                sd = cfg.roughening * spread * N ** (-1.0 / self._n)
                self._X = self._X + self.rng.standard_normal(self._X.shape) * sd
        X = self._X
        mean_next = np.asarray(self.dynamics.f(X, u), dtype=np.float64)
        at = X if cfg.process_noise_at == "particles" else self._weights() @ X
        Q = np.asarray(self.dynamics.process_noise(at, u), dtype=np.float64)
        z = self.rng.standard_normal(X.shape)
        self._X = mean_next + _noise(Q, z)
        if not np.all(np.isfinite(self._X)):
            raise EstimatorError("pf: dynamics produced NaN or inf particles")
        return StepInfo(ess=self._ess(), resampled=resampled)

    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        X = self._X
        hx = np.asarray(measurement.h(X), dtype=np.float64)  # (N, p)
        R = np.asarray(measurement.noise(X), dtype=np.float64)  # (N, p, p)
        r = y - hx
        p = r.shape[-1]
        if p == 1:
            var = R[..., 0, 0]
            if not np.all(var > 0):
                raise EstimatorError("pf: measurement noise R must be positive for every particle")
            loglik = -0.5 * (r[:, 0] ** 2 / var + np.log(2.0 * math.pi * var))
        else:
            # The likelihood needs a triangular factor of each R (its log-determinant is
            # the log of the diagonal); a singular R has no density to weight with.
            try:
                L = np.broadcast_to(np.linalg.cholesky(R), R.shape)
            except np.linalg.LinAlgError:
                raise EstimatorError(
                    "pf: measurement noise R is not positive definite for some particle"
                ) from None
            z = np.linalg.solve(L, r[..., None])[..., 0]
            logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
            loglik = -0.5 * (np.sum(z * z, axis=-1) + logdet + p * math.log(2.0 * math.pi))
        w_prior = self._weights()
        # predictive moments of h(x) under the prior weights, for innovation and NIS
        h_mean = w_prior @ hx
        d = hx - h_mean
        S = (d * w_prior[:, None]).T @ d + np.einsum("i,ijk->jk", w_prior, R)
        logw = self._logw + loglik
        c = _logsumexp(logw)
        if not np.isfinite(c):
            raise EstimatorError("pf: every particle has zero likelihood (weights collapsed)")
        self._set_log_weights(logw - c)
        e = y - h_mean
        try:
            nis_val = float(nis(e, S))
        except EstimatorError:
            nis_val = NAN
        return StepInfo(innovation=e, innovation_cov=S, nis=nis_val, ess=self._ess())

    def _estimate(self) -> Gaussian:
        w = self._weights()
        mean = w @ self._X
        d = self._X - mean
        cov, _ = psd_repair((d * w[:, None]).T @ d)
        return Gaussian._trusted(mean, cov)


def make(
    dynamics: Dynamics,
    measurement: Measurement,
    config: PFConfig | None = None,
    rng: np.random.Generator | None = None,
) -> ParticleFilter:
    """Factory used by the registry."""
    return ParticleFilter(dynamics, measurement, config, rng)
