"""Particle filter, vectorised over particles, regularised by a kernel after resampling.

Predict: each particle moves through ``f`` (one batched call) plus a draw from
``N(0, Q(x, u))``. Update: log-weights gain ``log N(y; h(x_i), R(x_i))`` (one batched
call each); weights are normalised with a log-sum-exp. Resampling is deferred to the
start of the next predict and happens only when the effective sample size fell below
``resample_threshold * n_particles``; the estimate after an update is therefore the
weighted mean and covariance of the (not yet resampled) particles, which has the
lower Monte Carlo variance.

Regularisation. After resampling, the particles are copies of the heavier ones; a
model whose process noise is small next to the posterior spread (the shipped NSS:
``T`` sd 1.5e-3 C per step) cannot spread the copies apart again, so the cloud
collapses onto a few ancestors and stops responding to the measurements. With
``regularization`` set, the resampled particles are moved by a Gaussian kernel whose
covariance is ``h^2 C``, ``C`` the weighted covariance of the particles before
resampling and ``h`` the optimal bandwidth of a Gaussian kernel for a Gaussian
density, ``h = bandwidth_scale * (4 / (N (n + 2)))^(1/(n + 4))`` (:func:`kernel_move`,
:func:`silverman_bandwidth`):

``"gaussian_kernel"``
    the regularised particle filter of Musso, Oudjane & Le Gland (2001):
    ``x_i <- x_i + h L eps_i`` (``L L^T = C``). The kernel adds ``h^2 C`` to the
    covariance at each resampling, an extra process noise that does not vanish
    quickly with ``N`` (``h`` falls as ``N^(-1/(n + 4))``): on a linear-Gaussian
    system with small process noise its covariance ends well above the Kalman
    filter's.
``"shrinkage_kernel"`` (the default)
    the same draw, with the particles first shrunk towards their mean (West 1993):
    ``x_i <- s x_i + (1 - s) m + h L eps_i``, ``s = sqrt(1 - h^2)`` (``h`` capped at
    1), which keeps the particles' mean and covariance (in expectation) and still
    makes every particle distinct. It tracks the exact Kalman filter on
    linear-Gaussian systems (``tests/estimators/test_pf_regularization.py``).

States of the ``parameters`` group (:class:`estimators.layout.StateLayout`),
constant up to a small random walk, get Liu-West (2001) shrinkage instead,
``theta_i <- a theta_i + (1 - a) m_theta + sqrt(1 - a^2) V^(1/2) eps_i`` with
``a = (3 delta - 1) / (2 delta)`` from the discount factor ``delta``
(``parameter_discount``) and ``V`` their weighted covariance; it keeps their mean and
covariance. The other states keep their regression on the parameters (that part
moves with the parameters; the kernel acts on the residual), so the
cross-covariances are kept as well.

Why the shrinkage kernel at ``bandwidth_scale = 1.5`` is the default
(``tests/bench/bench_pf_particles.py``: the shipped ``default`` NSS, open loop, the
plant's R_high -20 %, 4 runs): at 500 particles the bootstrap filter's dose estimate
ends 18 min low with a mean NIS of 6 (its particles are copies), and its errors still
change between 3,000 and 10,000 particles (final CEM error -6.6 and -1.7 min). The
shrinkage kernel's errors are flat in ``N``: maximum T error before 100 s 1.18 C at
500 particles and 1.18 C at 10,000, final CEM error 0.3 and 0.9 min, NIS 1.17 and
1.09 (the EKF: 1.20 C, 1.0 min, 1.08). At scale 1 it still half-collapses in some
runs at 500 particles (here CEM error -1.9 +- 2.1 min, NIS 1.66; in 10-run sweeps
NIS 1.15-1.7), at 1.5 it did not in any sweep (NIS 1.04-1.20), and in the nominal and
R_high +20 % cases scales 1 and 1.5 give the same errors. The plain kernel does not
collapse either, but its extra noise costs accuracy where the model is right: in the
nominal case at 500 particles its maximum T error is 0.18 C against 0.15-0.16 C for
the shrinkage kernel, the bootstrap filter and the EKF (10 runs), and on a
linear-Gaussian system with small process noise its variances end 1.2-1.5 times the
Kalman filter's at scale 1 (1.7-2.5 times at 1.5).

Optional roughening (Gordon, Salmond & Smith 1993) adds, after resampling, Gaussian
jitter with per-component standard deviation ``roughening * E_j * N^(-1/n)`` where
``E_j`` is the range of component ``j`` over the particles; it is applied before the
kernel when both are set.

The prior is sampled at :meth:`reset`, from the estimator's random stream; every
draw (prior, process noise, resampling, kernel) comes from that stream.

References
----------
Gordon, Salmond & Smith (1993), "Novel approach to nonlinear/non-Gaussian Bayesian
state estimation", IEE Proceedings F 140(2).
Musso, Oudjane & Le Gland (2001), "Improving regularised particle filters", in
Doucet, de Freitas & Gordon (eds.), Sequential Monte Carlo Methods in Practice.
Liu & West (2001), "Combined parameter and state estimation in simulation-based
filtering", ibid.
West (1993), "Approximating posterior distributions by mixtures", JRSS B 55(2).
Silverman (1986), Density Estimation for Statistics and Data Analysis, sec. 4.3.2.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from estimators.base import Estimator, StepInfo
from estimators.compiled import diagonal_noise
from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.gaussian import Gaussian
from estimators.interfaces import Dynamics, FloatArray, Measurement, process_noise_diagonal
from estimators.kalman import nis, psd_repair
from estimators.layout import PARAMETERS, StateLayout
from estimators.numeric import NAN
from estimators.resampling import get_resampler

__all__ = [
    "PFConfig",
    "ParticleFilter",
    "kernel_move",
    "liu_west_shrinkage",
    "make",
    "silverman_bandwidth",
    "weighted_moments",
]

#: Regularisation schemes (:attr:`PFConfig.regularization`).
REGULARIZATIONS = ("shrinkage_kernel", "gaussian_kernel", "none")

#: The most particles a filter takes: 10 million states of a 10-state model are already
#: 800 MB an array, and a step holds several.
MAX_PARTICLES = 10_000_000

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
    regularization : {"shrinkage_kernel", "gaussian_kernel", "none"}
        What moves the particles after a resampling (see the module docstring): a
        draw from ``N(0, h^2 C)`` after shrinking them towards their mean (keeps the
        mean and covariance; the default), the same draw without shrinking (Musso et
        al.'s regularised particle filter; adds ``h^2 C`` to the covariance), or
        nothing (the bootstrap filter). Parameter states get Liu-West shrinkage
        under either kernel.
    bandwidth_scale : float
        Factor ``c > 0`` on the optimal bandwidth: ``h = c (4 / (N (n + 2)))^(1/(n + 4))``,
        ``n`` the state dimension. 1 is optimal for estimating a Gaussian density from
        the particles; the default, 1.5, is what measured best for the shrinkage kernel,
        whose larger moves cost no variance (see the module docstring); for the plain
        kernel, whose every move adds ``h^2 C``, and for multimodal posteriors use 1 or
        less.
    parameter_discount : float
        Liu-West discount factor ``delta`` in ``[1/3, 1]`` of the parameter states: the
        shrinkage ``a = (3 delta - 1) / (2 delta)`` and the kernel variance ``1 - a^2``
        (``delta = 1``: the parameters are not moved, and collapse like the bootstrap
        filter's; 0.95-0.99 is the usual range, smaller values move them more). 0.98:
        on a constant drift measured through its integral, the parameter's mean and
        variance track the Kalman filter's at 500 particles over 300 steps, where 0.99
        has twice the Monte Carlo error and 1 collapses.
    process_noise_at : {"particles", "mean"}
        Where ``Q(x, u)`` is evaluated: at every particle (exact for state-dependent
        noise) or once at the weighted mean (one model call instead of a batch; an
        approximation when ``Q`` depends on the state).
    """

    n_particles: int = 2000
    resample_threshold: float = 0.5
    resampler: Literal["systematic", "stratified", "multinomial"] = "systematic"
    roughening: float = 0.0
    regularization: Literal["shrinkage_kernel", "gaussian_kernel", "none"] = "shrinkage_kernel"
    bandwidth_scale: float = 1.5
    parameter_discount: float = 0.98
    process_noise_at: Literal["particles", "mean"] = "particles"

    def __post_init__(self) -> None:
        n = self.n_particles
        whole = isinstance(n, numbers.Integral) or (isinstance(n, float) and n.is_integer())
        if isinstance(n, bool) or not whole or not 2 <= int(n) <= MAX_PARTICLES:
            raise EstimatorConfigError(
                f"n_particles must be an integer in [2, {MAX_PARTICLES:,}], got {n!r}"
            )
        object.__setattr__(self, "n_particles", int(n))
        if not 0.0 <= float(self.resample_threshold) <= 1.0:
            raise EstimatorConfigError(
                f"resample_threshold must be in [0, 1], got {self.resample_threshold}"
            )
        if float(self.roughening) < 0.0:
            raise EstimatorConfigError(f"roughening must be >= 0, got {self.roughening}")
        if self.regularization not in REGULARIZATIONS:
            raise EstimatorConfigError(
                f"regularization must be {', '.join(REGULARIZATIONS)}, got {self.regularization!r}"
            )
        scale = float(self.bandwidth_scale)
        if not (math.isfinite(scale) and scale > 0.0):
            raise EstimatorConfigError(
                f"bandwidth_scale must be a finite number > 0, got {self.bandwidth_scale}"
            )
        object.__setattr__(self, "bandwidth_scale", scale)
        delta = float(self.parameter_discount)
        if not 1.0 / 3.0 <= delta <= 1.0:
            raise EstimatorConfigError(
                f"parameter_discount must be in [1/3, 1], got {self.parameter_discount}"
            )
        object.__setattr__(self, "parameter_discount", delta)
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


def silverman_bandwidth(n_particles: int, dim: int, scale: float = 1.0) -> float:
    """Bandwidth of the regularised particle filter's Gaussian kernel.

    ``h = scale * (4 / (N (n + 2)))^(1 / (n + 4))``: the bandwidth that minimises the
    mean integrated squared error of a Gaussian-kernel density estimate of a Gaussian
    density from ``N`` equally weighted samples in ``n`` dimensions (Silverman 1986;
    Musso, Oudjane & Le Gland 2001), in units of the samples' covariance.

    Parameters
    ----------
    n_particles : int
        ``N``.
    dim : int
        ``n``.
    scale : float
        Factor on the optimal value (below 1 when the density is multimodal).

    Returns
    -------
    float
    """
    return float(scale * (4.0 / (n_particles * (dim + 2.0))) ** (1.0 / (dim + 4.0)))


def liu_west_shrinkage(discount: float) -> float:
    """Liu-West shrinkage ``a = (3 delta - 1) / (2 delta)`` of a discount factor ``delta``.

    With it, ``a theta + (1 - a) mean + sqrt(1 - a^2) V^(1/2) eps`` keeps the mean and
    the covariance ``V`` of the parameter particles (Liu & West 2001, from West's
    discount of the kernel variance, ``h^2 = 1 - ((3 delta - 1) / (2 delta))^2``).
    """
    return (3.0 * discount - 1.0) / (2.0 * discount)


def weighted_moments(X: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Weighted mean ``(n,)`` and covariance ``(n, n)`` of particles ``X (N, n)``.

    ``w`` are normalised weights; the covariance is ``sum_i w_i d_i d_i^T`` with
    ``d_i = x_i - mean`` (the filter's own estimate, without a small-sample correction).
    """
    mean = w @ X
    d = X - mean
    return mean, (d * w[:, None]).T @ d


def _regression_on(C_xp: FloatArray, V: FloatArray) -> FloatArray:
    """``C_xp V^+``: the coefficients of the other states' regression on the parameters.

    The pseudo-inverse is taken on the correlation scale (so parameters of very
    different scales are treated alike); a parameter every particle agrees on
    (zero variance) gets a zero column.
    """
    d = np.sqrt(np.maximum(np.diag(V), 0.0))
    live = d > 0.0
    B = np.zeros_like(C_xp)
    if np.any(live):
        dl = d[live]
        corr = V[np.ix_(live, live)] / np.outer(dl, dl)
        B[:, live] = (C_xp[:, live] / dl) @ np.linalg.pinv(corr, rcond=1e-12, hermitian=True) / dl
    return B


def _factor(C: FloatArray) -> FloatArray:
    """A square root ``L`` of ``C`` (``L L^T = C``), after a PSD repair; see :func:`_chol1`."""
    return _chol1(psd_repair(C)[0])


def kernel_move(
    X: FloatArray,
    mean: FloatArray,
    cov: FloatArray,
    rng: np.random.Generator,
    *,
    bandwidth: float,
    shrink: bool = False,
    parameters: np.ndarray | None = None,
    parameter_shrinkage: float = 1.0,
) -> FloatArray:
    """Move (resampled) particles by a Gaussian kernel; Liu-West for parameter states.

    Without parameter states the move is ``x_i <- s x_i + (1 - s) m + h L eps_i``,
    ``eps_i ~ N(0, I)``, ``L L^T = C``: the added draw has covariance ``h^2 C``. With
    ``s = 1`` (``shrink=False``) this is the regularised particle filter's kernel
    (Musso, Oudjane & Le Gland 2001), which leaves the mean and adds ``h^2 C`` to the
    covariance; with ``s = sqrt(1 - h^2)`` (``shrink=True``, ``h`` capped at 1) the
    particles' mean ``m`` and covariance ``C`` are kept (West 1993).

    Parameter states ``theta`` (indices ``parameters``) get Liu-West (2001) shrinkage,
    ``theta_i <- a theta_i + (1 - a) m_theta + sqrt(1 - a^2) V^(1/2) eps_i`` with ``V``
    their covariance, which keeps their mean and covariance. The other states ``x``
    keep their regression on the parameters: ``x_i - m_x = B (theta_i - m_theta) + r_i``
    with ``B = C_x,theta V^+``; the regression part moves with the parameters and the
    residual ``r_i`` (covariance ``C_x|theta = C_xx - B C_theta,x``) gets the kernel
    above. So the cross-covariance is kept too, and the only change to the covariance
    is ``+ h^2 C_x|theta`` without shrinkage (none with it).

    ``C`` is repaired to be PSD and factorised by Cholesky or, when singular (a state
    every particle agrees on), through its eigenvectors with the negative eigenvalues
    clipped: a direction without spread is not moved.

    Parameters
    ----------
    X : ndarray, shape (N, n)
        Particles (equally weighted, after resampling).
    mean, cov : ndarray, shapes (n,) and (n, n)
        The weighted mean and covariance of the particles before resampling.
    rng : numpy.random.Generator
        Source of ``eps`` (one ``(N, n)`` standard-normal draw).
    bandwidth : float
        ``h`` of the non-parameter states.
    shrink : bool
        Shrink the non-parameter states towards their mean (variance-preserving).
    parameters : ndarray of int, optional
        Indices of the parameter states (none by default).
    parameter_shrinkage : float
        Liu-West ``a`` in ``[0, 1]``.

    Returns
    -------
    ndarray, shape (N, n)
        New particles (``X`` is not modified).
    """
    cov = np.asarray(cov, dtype=np.float64)
    h = min(bandwidth, 1.0) if shrink else bandwidth
    s = math.sqrt(1.0 - h * h) if shrink else 1.0
    eps = rng.standard_normal(X.shape)
    n = X.shape[1]
    p_idx = np.zeros(0, dtype=np.intp) if parameters is None else np.asarray(parameters, np.intp)
    if p_idx.size == 0:
        out = eps @ (h * _factor(cov)).T
        if s == 1.0:
            out += X
        else:
            out += (1.0 - s) * mean
            out += s * X
        return out
    x_idx = np.setdiff1d(np.arange(n), p_idx)
    a = parameter_shrinkage
    V = cov[np.ix_(p_idx, p_idx)]
    dtheta = X[:, p_idx] - mean[p_idx]
    dtheta_new = a * dtheta + math.sqrt(max(1.0 - a * a, 0.0)) * (eps[:, p_idx] @ _factor(V).T)
    out = np.empty_like(X)
    out[:, p_idx] = mean[p_idx] + dtheta_new
    if x_idx.size:
        C_xp = cov[np.ix_(x_idx, p_idx)]
        B = _regression_on(C_xp, V)
        C_res = cov[np.ix_(x_idx, x_idx)] - B @ C_xp.T
        r = X[:, x_idx] - mean[x_idx] - dtheta @ B.T
        r_new = s * r + h * (eps[:, x_idx] @ _factor(C_res).T)
        out[:, x_idx] = mean[x_idx] + dtheta_new @ B.T + r_new
    return out


class ParticleFilter(Estimator):
    """Particle filter with log-weights, ESS-triggered resampling and a kernel move.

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
        self._kernel: dict[str, Any] | None = None
        if self.config.regularization != "none":
            self._kernel = self._kernel_settings()

    def _kernel_settings(self) -> dict[str, Any]:
        """Keyword arguments of :func:`kernel_move` for this filter (fixed by the config)."""
        cfg: PFConfig = self.config
        return {
            "bandwidth": silverman_bandwidth(cfg.n_particles, self._n, cfg.bandwidth_scale),
            "shrink": cfg.regularization == "shrinkage_kernel",
            "parameters": np.arange(self._n)[StateLayout.of(self.dynamics).slice(PARAMETERS)],
            "parameter_shrinkage": liu_west_shrinkage(cfg.parameter_discount),
        }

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
            # the kernel is scaled by the moments of the weighted particles
            moments = None if self._kernel is None else weighted_moments(self._X, self._weights())
            idx = self._resample(self._logw, self.rng)
            self._X = self._X[idx]
            self._set_log_weights(np.full(N, -math.log(N)))
            resampled = True
            if cfg.roughening > 0.0:
                spread = np.ptp(self._X, axis=0)
                sd = cfg.roughening * spread * N ** (-1.0 / self._n)
                self._X = self._X + self.rng.standard_normal(self._X.shape) * sd
            if self._kernel is not None and moments is not None:
                self._X = kernel_move(self._X, *moments, self.rng, **self._kernel)
        X = self._X
        mean_next = np.asarray(self.dynamics.f(X, u), dtype=np.float64)
        z = self.rng.standard_normal(X.shape)
        self._X = mean_next + self._process_noise(X, u, z)
        if not np.all(np.isfinite(self._X)):
            raise EstimatorError("pf: dynamics produced NaN or inf particles")
        return StepInfo(ess=self._ess(), resampled=resampled)

    def _process_noise(self, X: FloatArray, u: FloatArray, z: FloatArray) -> FloatArray:
        """The process noise of every particle from standard normals ``z``.

        Where the dynamics give ``Q``'s diagonal (:func:`process_noise_diagonal`) and it
        is positive, ``z sqrt(diag)``: the floats the Cholesky route gives for a
        diagonal ``Q``, without building ``N`` matrices.
        """
        if self.config.process_noise_at == "particles":
            diag = process_noise_diagonal(self.dynamics, X, u)
            if diag is not None and diag.shape == X.shape and bool(np.all(diag > 0.0)):
                return z * np.sqrt(diag)
            at = X
        else:
            at = self._weights() @ X
        return _noise(np.asarray(self.dynamics.process_noise(at, u), dtype=np.float64), z)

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
