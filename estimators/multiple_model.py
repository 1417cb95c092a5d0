"""Multiple-model adaptive estimation (MMAE): a bank of EKFs over a parameter grid.

The model's parameter states (the ``parameters`` group of its
:class:`~estimators.layout.StateLayout`: ``d_alpha``, ``d_R``, ``sensor_shift``, ...)
are not estimated continuously, as the EKF does, but hypothesised on a grid: one
extended Kalman filter (a *member*) per grid point, each with its parameters
pinned at that point's values, and every member weighted by how well it predicted
the measurements so far (Magill 1965; Maybeck 1982, ch. 10). The estimate is the
mixture of the members' Gaussians.

Grid (at :meth:`~estimators.base.Estimator.reset`)
    ``points`` values per parameter state, equally spaced over
    ``prior mean +- span * prior sd`` (``points = 1``: the mean alone; an odd count
    keeps the mean on the grid); the bank is their product, ``points ** n_p``
    members (at most :data:`MAX_MEMBERS`). The default ``span = sqrt(3)`` covers a
    uniform prior of that sd (half-width ``sqrt(3) sd``) end to end.
Initial weights
    ``initial_weights = "prior"`` (default): the prior's Gaussian density at the
    grid points, normalised; ``"uniform"``: equal weights.
Members
    Member ``i`` starts from the prior conditioned on its parameter values
    ``theta_i``: mean ``m_r + P_rp P_pp^+ (theta_i - m_p)``, covariance the Schur
    complement ``P_rr - P_rp P_pp^+ P_pr`` (``^+``: pseudo-inverse, so a parameter
    of prior variance 0 is conditioned on exactly), the parameter states' variance
    exactly 0 and their process noise zeroed (:class:`PinnedParameters` states it
    as a model). Such a member is a Kalman filter over the other states only: with
    the parameters' rows and columns of ``P`` zero, neither the predict nor the
    update can move them or give them variance, so each member carries only the
    reduced state (no jitter is needed, and every member covariance stays
    positive definite for the compiled kernels). Parameter states are constant by
    the layout's definition; their rows of ``f`` are not used.
Estimate
    The mixture's moments, with each gridded state's variance raised by its grid
    cell's own, ``spacing^2 / 12``: a grid point stands for the parameter values
    around it (Sheppard's correction), so a bank settled on one point knows the
    parameter to the grid's resolution, not exactly. (Measured without it, `joint`
    preset, 100 runs: the shift's sd at the end 0.009 against an rms error of 0.16.)
Each step
    All members predict and update together: one batched call of each model
    function over the bank and the EKF's own kernels
    (:func:`~estimators.kalman.predict_repaired`,
    :func:`~estimators.kalman.update_repaired`), as in
    :class:`~estimators.batch.BatchEKF` (states that a
    :class:`~estimators.augment.ConstantStates` appended are parameters, constant
    under ``f``: the bank calls the model they were appended to, on its own states).
    Log-weights gain
    ``log N(y; y_hat_i, S_i)`` (the member's predicted measurement and innovation
    covariance) and are normalised with a log-sum-exp; then every weight is raised
    to at least ``weight_floor`` and the weights renormalised (so a floored weight
    ends a little below the floor), which lets a member that was unlikely for a
    while recover. A missing measurement leaves the weights unchanged.
Estimate
    The mixture's moments, ``m = sum w_i m_i`` and
    ``P = sum w_i (P_i + (m_i - m)(m_i - m)^T)`` (symmetric PSD).
Diagnostics
    :class:`~estimators.base.StepInfo` carries the mixture's predicted measurement:
    ``innovation = y - sum w_i y_hat_i`` and
    ``innovation_cov = sum w_i (S_i + (y_hat_i - y_hat)(y_hat_i - y_hat)^T)``
    under the weights before the update, ``nis`` from these two, ``ess =
    1 / sum w_i^2`` (the bank's effective number of models, after the step) and
    the members' covariance repairs, summed.

Noise scales (``noise_scales``)
    The sensor's noise level as one more hypothesis of each member: the grid is
    repeated once per scale, each copy with the measurement's sensor noise times
    its scale, and the likelihood weights then learn the level as they learn the
    parameters (prior weights over the scales: ``noise_scale_weights``). Unlike a
    variational scale learned from the members' residuals
    (:class:`~estimators.noise_adaptive.NoiseAdaptive`), which the weights bias
    towards the members that fit best, a member with too small a noise is
    penalised by its own likelihood. Measured on the ``joint`` preset (40 runs per
    condition; shift grid, scales 0.25-4 with a prior of 0.75 on 1): under a
    sensor twice as noisy as assumed the coverage of T 0.99 instead of 0.725, the
    error after the stop 0.25 C instead of 0.78, and where the sensor is the
    assumed one errors within 0.01 C of the assumed noise alone's (with equal
    prior weights over the scales 0.01-0.06 C larger).

A model without parameter states and one noise scale gives a bank of one member:
the EKF, to the last bit (same kernels, same order of operations).

References
----------
Magill (1965), "Optimal adaptive estimation of sampled stochastic processes".
Maybeck (1982), *Stochastic Models, Estimation, and Control*, vol. 2, sec. 10.8.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numba
import numpy as np

from estimators.augment import ConstantStates
from estimators.base import Estimator, StepInfo, step_info
from estimators.ekf import EKFConfig, ExtendedKalmanFilter, lognormal_remainder_variance
from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.gaussian import Gaussian
from estimators.interfaces import (
    Dynamics,
    FloatArray,
    Measurement,
    linearize_dynamics,
    linearize_measurement,
)
from estimators.kalman import chol_solve, predict_repaired, symmetrize, update_repaired
from estimators.layout import PARAMETERS, StateLayout
from estimators.noise_adaptive import sensor_share

__all__ = ["MAX_MEMBERS", "MMConfig", "MultipleModelEstimator", "PinnedParameters", "make"]

#: The largest bank :class:`MultipleModelEstimator` builds (``points ** n_p`` members).
MAX_MEMBERS = 1000

_LOG_2PI = math.log(2.0 * math.pi)


def _positive_numbers(name: str, value: Any) -> tuple[float, ...]:
    """``value`` as a non-empty tuple of finite positive floats (EstimatorConfigError)."""
    items = tuple(value) if isinstance(value, list | tuple) else None
    if not items or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0
        for v in items
    ):
        raise EstimatorConfigError(
            f"{name} must be a non-empty list of positive numbers, got {value!r}"
        )
    return tuple(float(v) for v in items)


@dataclass(frozen=True, slots=True, kw_only=True)
class MMConfig:
    """Configuration of :class:`MultipleModelEstimator`.

    Parameters
    ----------
    points : int
        Grid values per parameter state (odd, >= 1: the prior mean is one of them).
    span : float
        Half-width of each parameter's grid in prior standard deviations (> 0);
        ``sqrt(3)`` spans a uniform prior of that standard deviation end to end.
    weight_floor : float
        Smallest weight a member keeps after each update (before renormalising);
        0 disables the floor. Must stay below ``1 / members``.
    grid_states : tuple of str, optional
        The parameter states to grid, by name; the model's other states, other
        parameter states included (a body-temperature offset, say), are each
        member's EKF states, estimated continuously. Default: every parameter state.
        States a :class:`~estimators.augment.ConstantStates` appended must be gridded.
    initial_weights : {"prior", "uniform"}
        The members' weights at reset: the prior's density at the grid points
        (normalised), or equal. ``"prior"`` is the Bayes weighting under the
        Gaussian prior the estimator is given; on the shipped model with the
        sensor's shift as the parameter (studies of 40 runs, shifts +-0.3 and
        drawn from the prior) the two differed by less than 0.01 C in the largest
        temperature error before the stop (within 1.5 standard errors either way),
        ``"prior"`` the smaller in about 3 runs of 4.

    noise_scales : tuple of float
        Hypotheses on the sensor's noise: each grid point once per scale, the
        member's measurement noise ``R(x) (1 + (scale - 1) w(x))`` (``w`` the
        measurement's ``sensor_share``, 1 without one, as in
        :class:`~estimators.noise_adaptive.ScaledNoise`). Default ``(1.0,)``: the
        assumed noise only. :attr:`MultipleModelEstimator.noise_scale` is then the
        weights' mean of the scales (None with one scale).
    noise_scale_weights : tuple of float, optional
        Prior weights of the noise scales, one positive number per scale
        (normalised); default equal. A larger weight on 1 says the sensor is
        probably the one specified: its members then lose less weight to those of
        another level while the readings cannot yet tell them apart.

    Notes
    -----
    The grid's resolution matters more than its weights: with ``points = 3`` a
    shift of +-0.3 lies half way between grid points (-0.6, 0, 0.6) and the bank
    settles on a wrong one, overconfident (95 % coverage 0.70-0.84 against the
    EKF's 0.90-0.95); with ``points = 5`` (the shift on the grid) it matched the
    EKF's temperature error and found the shift exactly, hence the default of 5
    (125 members for three parameter states).
    """

    points: int = 5
    span: float = math.sqrt(3.0)
    weight_floor: float = 1e-8
    grid_states: tuple[str, ...] | None = None
    initial_weights: Literal["prior", "uniform"] = "prior"
    lognormal_increments: tuple[str, ...] = ()
    noise_scales: tuple[float, ...] = (1.0,)
    noise_scale_weights: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        scales = _positive_numbers("noise_scales", self.noise_scales)
        if len(set(scales)) != len(scales):
            raise EstimatorConfigError(f"noise_scales has a value twice: {self.noise_scales!r}")
        object.__setattr__(self, "noise_scales", scales)
        if self.noise_scale_weights is not None:
            weights = _positive_numbers("noise_scale_weights", self.noise_scale_weights)
            if len(weights) != len(scales):
                raise EstimatorConfigError(
                    f"noise_scale_weights must be {len(scales)} numbers (one per noise "
                    f"scale), got {self.noise_scale_weights!r}"
                )
            object.__setattr__(self, "noise_scale_weights", weights)
        if self.grid_states is not None:
            names = self.grid_states
            if isinstance(names, str) or not all(isinstance(n, str) for n in names):
                raise EstimatorConfigError(
                    f"grid_states must be a list of state names, got {self.grid_states!r}"
                )
            object.__setattr__(self, "grid_states", tuple(names))
        if isinstance(self.points, bool) or int(self.points) != self.points:
            raise EstimatorConfigError(f"points must be an integer, got {self.points!r}")
        points = int(self.points)
        if points < 1 or points % 2 == 0:
            raise EstimatorConfigError(f"points must be odd and >= 1, got {self.points}")
        object.__setattr__(self, "points", points)
        span = float(self.span)
        if not (math.isfinite(span) and span > 0.0):
            raise EstimatorConfigError(f"span must be finite and > 0, got {self.span}")
        object.__setattr__(self, "span", span)
        floor = float(self.weight_floor)
        if not (math.isfinite(floor) and 0.0 <= floor < 1.0):
            raise EstimatorConfigError(f"weight_floor must be in [0, 1), got {self.weight_floor}")
        object.__setattr__(self, "weight_floor", floor)
        object.__setattr__(
            self,
            "lognormal_increments",
            EKFConfig(lognormal_increments=self.lognormal_increments).lognormal_increments,
        )
        if self.initial_weights not in ("prior", "uniform"):
            raise EstimatorConfigError(
                f"initial_weights must be 'prior' or 'uniform', got {self.initial_weights!r}"
            )


class PinnedParameters:
    """``base`` with the process noise of its parameter states zeroed.

    ``f`` and the Jacobians are the base model's; ``Q`` has the rows and columns of
    the states ``indices`` set to zero, the rest unchanged. With a prior whose
    variance on those states is zero too, an EKF over this model holds them fixed:
    a member of :class:`MultipleModelEstimator` (which computes the same filter on
    the other states only).

    Parameters
    ----------
    base
        The model (a :class:`~estimators.interfaces.Dynamics`).
    indices
        The states whose process noise is zeroed (default: the layout's
        ``parameters`` group).
    """

    def __init__(self, base: Any, indices: tuple[int, ...] | None = None) -> None:
        layout = StateLayout.of(base)
        if indices is None:
            indices = layout.indices(layout.group(PARAMETERS))
        idx = np.array(indices, dtype=np.intp)
        if idx.size and (idx.min() < 0 or idx.max() >= layout.dim):
            raise EstimatorConfigError(f"state indices {tuple(indices)} out of range")
        self._base = base
        self._idx = idx
        self.state_names = tuple(base.state_names)
        self.state_groups = dict(layout.groups)
        self.dt_s = getattr(base, "dt_s", None)

    @property
    def base(self) -> Any:
        """The wrapped model."""
        return self._base

    @property
    def dim(self) -> int:
        """State dimension (the base's)."""
        return int(self._base.dim)

    def f(self, x: FloatArray, u: Any) -> FloatArray:
        """The base model's next state."""
        return np.asarray(self._base.f(x, u), dtype=np.float64)

    def jacobian(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray]:
        """The base model's Jacobians."""
        F, G = self._base.jacobian(x, u)
        return np.asarray(F, dtype=np.float64), np.asarray(G, dtype=np.float64)

    def process_noise(self, x: FloatArray, u: Any) -> FloatArray:
        """The base model's ``Q`` with the pinned rows and columns zeroed."""
        return self._zeroed(np.asarray(self._base.process_noise(x, u), dtype=np.float64))

    def linearize(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F`` and the zeroed ``Q`` (the base's one-pass method when it has one)."""
        fx, F, Q = linearize_dynamics(self._base, x, u)
        return fx, F, self._zeroed(Q)

    def _zeroed(self, Q: FloatArray) -> FloatArray:
        Q = np.array(Q, dtype=np.float64)
        Q[..., self._idx, :] = 0.0
        Q[..., :, self._idx] = 0.0
        return Q


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """``idx`` as a slice when it is a contiguous run (cheaper indexing), else itself."""
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


def _logsumexp(a: FloatArray) -> float:
    """``log(sum(exp(a)))`` of a 1-D array, shifted by its maximum."""
    m = float(np.max(a))
    if not math.isfinite(m):
        return m
    return m + math.log(float(np.sum(np.exp(a - m))))


# ------------------------------------------------------------ compiled kernels
# The bank's per-step bookkeeping (a few dozen flops per member) in one call each:
# as numpy it took a dozen small calls, more time than the members' Kalman kernels.


@numba.njit(cache=True, error_model="numpy")
def _reweigh(
    logw: FloatArray, nis: FloatArray, logdet: FloatArray, p: int, floor: float
) -> tuple[FloatArray, FloatArray, float]:
    """Weights times ``N(y; y_hat_i, S_i)``, normalised, floored and renormalised.

    ``log N = -(nis_i + log det S_i + p log 2 pi) / 2``. Returns the new log-weights,
    the weights and their ESS ``1 / sum w^2``; ``ess`` is NaN when no weight is
    finite and positive (the caller raises).
    """
    M = logw.shape[0]
    out = np.empty(M)
    c = p * _LOG_2PI
    top = -np.inf
    for i in range(M):
        out[i] = logw[i] - 0.5 * (nis[i] + logdet[i] + c)
        if out[i] > top:
            top = out[i]
    w = np.empty(M)
    if not np.isfinite(top):
        w[:] = np.nan
        return out, w, np.nan
    total = 0.0
    for i in range(M):
        w[i] = math.exp(out[i] - top)
        total += w[i]
    low = np.inf
    for i in range(M):
        w[i] /= total
        low = min(low, w[i])
    if low < floor:
        total = 0.0
        for i in range(M):
            w[i] = max(w[i], floor)
            total += w[i]
        for i in range(M):
            w[i] /= total
        for i in range(M):
            out[i] = math.log(w[i])
    else:
        shift = top + math.log(total)
        for i in range(M):
            out[i] -= shift
    sq = 0.0
    for i in range(M):
        sq += w[i] * w[i]
    return out, w, 1.0 / sq


@numba.njit(cache=True, error_model="numpy")
def _mixture(
    w: FloatArray, X: FloatArray, P: FloatArray, r: np.ndarray
) -> tuple[FloatArray, FloatArray]:
    """Moments of the mixture ``sum w_i N(X_i, P_i)``, ``P_i`` given on the states ``r``
    (sorted).

    ``mean = sum w_i X_i``, ``cov = sum w_i (P_i + d_i d_i^T)`` with ``d_i = X_i - mean``
    (``P_i`` zero outside the rows and columns ``r``); the covariance is computed on
    and below the diagonal and mirrored, so it is exactly symmetric. Also the
    moments of the predicted measurements (``X``: ``y_hat (M, p)``, ``P``: ``S``,
    ``r``: every component).
    """
    M, n = X.shape
    mean = np.zeros(n)
    for i in range(M):
        for a in range(n):
            mean[a] += w[i] * X[i, a]
    cov = np.zeros((n, n))
    d = np.empty(n)
    for i in range(M):
        for a in range(n):
            d[a] = X[i, a] - mean[a]
        wi = w[i]
        for a in range(n):
            da = wi * d[a]
            for b in range(a + 1):
                cov[a, b] += da * d[b]
        for a in range(r.shape[0]):  # r is sorted: r[b] <= r[a] for b <= a
            ra = r[a]
            for b in range(a + 1):
                cov[ra, r[b]] += wi * P[i, a, b]
    for a in range(n):
        for b in range(a):
            cov[b, a] = cov[a, b]
    return mean, cov


class MultipleModelEstimator(Estimator):
    """A bank of EKFs over a grid of the parameter states, weighted by their likelihoods.

    Parameters
    ----------
    dynamics, measurement, config, rng
        See :class:`estimators.base.Estimator`; ``config`` is an :class:`MMConfig`;
        ``rng`` is unused. Both models must accept a batch of states ``(M, n)``
        (with inputs ``(M, m)``) when the bank has more than one member.

    Raises
    ------
    EstimatorConfigError
        If the grid would have more than :data:`MAX_MEMBERS` members, or the weight
        floor is not below ``1 / members``.

    Notes
    -----
    A model without parameter states makes a bank of one member, run by an
    :class:`~estimators.ekf.ExtendedKalmanFilter` (default config) itself: the same
    estimates bit for bit, and its diagnostics with ``ess = 1``.

    Examples
    --------
    >>> from estimators.linear import LinearDynamics, LinearMeasurement
    >>> from estimators.augment import ConstantStates
    >>> dyn = ConstantStates(LinearDynamics([[0.9]], [[0.0]], [[0.01]]), ("bias",))
    >>> mm = MultipleModelEstimator(dyn, LinearMeasurement([[1.0, 1.0]], [[0.01]]))
    >>> mm.reset(Gaussian([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]]))
    >>> mm.grid[:, 0].round(4)
    array([-1.7321,  0.    ,  1.7321])
    >>> for _ in range(20):
    ...     _ = mm.step(0.0, 1.7)
    >>> int(np.argmax(mm.weights))
    2
    """

    name: ClassVar[str] = "mm"
    config_type: ClassVar[type] = MMConfig

    def __init__(
        self,
        dynamics: Dynamics,
        measurement: Measurement,
        config: MMConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        super().__init__(dynamics, measurement, config, rng)
        cfg: MMConfig = self.config
        layout = StateLayout.of(dynamics)
        self.layout = layout
        parameters = layout.group(PARAMETERS)
        gridded = parameters if cfg.grid_states is None else cfg.grid_states
        for name in gridded:
            if name not in parameters:
                raise EstimatorConfigError(
                    f"mm: grid_states names {name!r}, not a parameter state of the model "
                    f"({', '.join(parameters) or 'none'})"
                )
        p_idx = np.array(sorted(layout.indices(gridded)), dtype=np.intp)
        r_idx = np.setdiff1d(np.arange(self._n), p_idx).astype(np.intp)
        self._p_idx, self._r_idx = p_idx, r_idx
        self._ps, self._rs = _as_slice(p_idx), _as_slice(r_idx)
        self._has_params = bool(p_idx.size)
        self._scales = np.array(cfg.noise_scales)
        self._scaled = bool(np.any(self._scales != 1.0))
        members = cfg.points ** int(p_idx.size) * self._scales.size
        if members > MAX_MEMBERS:
            raise EstimatorConfigError(
                f"mm: {cfg.points} points on each of {p_idx.size} parameter states "
                f"({', '.join(gridded)}) make {members} members, more than "
                f"{MAX_MEMBERS}; use fewer points or grid_states"
            )
        if cfg.weight_floor * members >= 1.0:
            raise EstimatorConfigError(
                f"mm: weight_floor {cfg.weight_floor:g} must be below 1 / {members} members"
            )
        self._members = members
        self._single = members == 1
        ekf_config = EKFConfig(lognormal_increments=cfg.lognormal_increments)
        self._ekf = (
            None
            if self._has_params or self._scaled
            else ExtendedKalmanFilter(dynamics, measurement, ekf_config)
        )
        # Each lognormal state's index among the members' own (non-parameter) states.
        r_list = r_idx.tolist()
        self._lognormal: list[int] = []
        for name in cfg.lognormal_increments:
            try:
                i = layout.index(name)
            except EstimatorConfigError as exc:
                raise EstimatorConfigError(f"mm: lognormal_increments: {exc}") from None
            if i not in r_list:
                raise EstimatorConfigError(
                    f"mm: lognormal_increments names {name!r}, a gridded parameter state"
                )
            self._lognormal.append(r_list.index(i))
        # The model the members' predict runs on: ConstantStates only append parameter
        # states (all pinned here, constant under f), so the bank calls the innermost
        # base model on its own states, once for the whole bank.
        core: Any = dynamics
        while isinstance(core, ConstantStates):
            core = core.base
        self._core = core
        self._n_core = int(core.dim)
        if r_idx.size and r_idx.max() >= self._n_core:
            raise EstimatorConfigError(
                "mm: grid_states must include every appended constant state ("
                + ", ".join(layout.names[self._n_core :])
                + ")"
            )
        # the non-parameter states, all among the core's (every appended state is one)
        self._core_full = bool(np.array_equal(r_idx, np.arange(self._n_core)))
        self._all = np.arange(self._p, dtype=np.intp)

    # ------------------------------------------------------------------ bank
    @property
    def members(self) -> int:
        """Number of members (grid points)."""
        return self._members

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The gridded parameter states, in the order of :attr:`grid`'s columns."""
        return tuple(self.layout.names[i] for i in self._p_idx)

    @property
    def grid(self) -> FloatArray:
        """Each member's parameter values, shape (M, n_p) (a copy)."""
        self._require_ready()
        return self._theta.copy()

    @property
    def weights(self) -> FloatArray:
        """The members' current weights, shape (M,), summing to 1 (a copy)."""
        self._require_ready()
        return self._w.copy()

    @property
    def member_means(self) -> FloatArray:
        """Each member's mean over every state, shape (M, n) (a copy)."""
        self._require_ready()
        if self._ekf is not None:
            return np.array(self._ekf._estimate().mean)[None, :]
        return np.array(self._X, dtype=np.float64).reshape(self._members, self._n)

    @property
    def member_covs(self) -> FloatArray:
        """Each member's covariance over every state, shape (M, n, n) (parameters: 0)."""
        self._require_ready()
        if self._ekf is not None:
            return np.array(self._ekf._estimate().cov)[None, :, :]
        P = np.zeros((self._members, self._n, self._n))
        r = self._r_idx
        P[:, r[:, None], r] = np.reshape(self._P, (self._members, r.size, r.size))
        return P

    @property
    def noise_scale(self) -> float | None:
        """The posterior mean of the sensor's noise scale over ``noise_scales`` (the
        weights' mean of the members' scales); None with a single scale (it learns none)."""
        if self._scales.size == 1:
            return None
        self._require_ready()
        return float(self._w @ self._member_scale)

    def posterior_components(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The belief as the mixture it is: ``(weights (M,), means (M, n), covs (M, n, n))``.

        Without the grid cells' widths that :attr:`estimate` adds to the gridded
        parameters: what :class:`~estimators.noise_adaptive.NoiseAdaptive` learns the
        sensor's noise from, each member's residual being its own.
        """
        return self.weights, self.member_means, self.member_covs

    # ----------------------------------------------------------------- hooks
    def _reset(self, prior: Gaussian) -> None:
        cfg: MMConfig = self.config
        if self._ekf is not None:
            self._theta = np.zeros((1, 0))
            self._logw = np.zeros(1)
            self._w = np.ones(1)
            self._ekf._reset(prior)
            return
        mean, cov = prior.mean, prior.cov
        p, r = self._p_idx, self._r_idx
        m_p, m_r = mean[p], mean[r]
        P_pp = cov[np.ix_(p, p)]
        P_rp = cov[np.ix_(r, p)]
        P_rr = cov[np.ix_(r, r)]
        sd = np.sqrt(np.maximum(np.diag(P_pp), 0.0))
        offsets = np.linspace(-1.0, 1.0, cfg.points) if cfg.points > 1 else np.zeros(1)
        axes = [m_p[j] + cfg.span * sd[j] * offsets for j in range(p.size)]
        spacing = np.array([a[1] - a[0] if a.size > 1 else 0.0 for a in axes])
        self._cell_var = spacing**2 / 12.0
        theta = (
            np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, p.size)
            if p.size
            else np.zeros((1, 0))
        )
        # Each grid point once per noise scale (the scale varying fastest).
        S = self._scales.size
        theta = np.repeat(theta, S, axis=0)
        self._member_scale = np.tile(self._scales, theta.shape[0] // S)
        if p.size:
            # Gaussian conditioning on theta: the pseudo-inverse for a degenerate P_pp
            P_pp_inv = np.linalg.pinv(P_pp, hermitian=True)
            d = theta - m_p
            gain = P_rp @ P_pp_inv  # (n_r, n_p)
            X_r = m_r + d @ gain.T
            P_cond = symmetrize(P_rr - gain @ P_rp.T)
        else:  # a bank over the noise scales alone
            X_r = np.broadcast_to(m_r, (theta.shape[0], m_r.size))
            P_cond = symmetrize(P_rr)
        if cfg.initial_weights == "prior" and p.size:
            logw = -0.5 * np.einsum("ij,jk,ik->i", d, P_pp_inv, d)
        else:
            logw = np.zeros(theta.shape[0])
        if cfg.noise_scale_weights is not None:
            prior_s = np.log(np.asarray(cfg.noise_scale_weights))
            logw = logw + np.tile(prior_s, theta.shape[0] // S)
        self._theta = theta
        self._logw = logw - _logsumexp(logw)
        self._w = np.exp(self._logw)
        self._ess_now = 1.0 / float(self._w @ self._w)
        X = np.empty((theta.shape[0], self._n))
        X[:, self._rs] = X_r
        X[:, self._ps] = theta
        if self._single:
            self._X = X[0].copy()
            self._P = P_cond
        else:
            self._X = X
            self._P = np.broadcast_to(P_cond, (theta.shape[0], *P_cond.shape)).copy()
            self._u = np.empty((theta.shape[0], 0))

    def _linearize_core(self, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F`` and ``Q`` of the non-parameter states at every member's mean."""
        X = self._X
        Xc = X if self._n_core == self._n else X[..., : self._n_core]
        if not self._single:  # one input per member: no broadcasting inside the model
            if self._u.shape[1] != u.shape[0]:
                self._u = np.empty((X.shape[0], u.shape[0]))
            self._u[:] = u
            u = self._u
        fx, F, Q = linearize_dynamics(self._core, Xc, u)
        if not self._core_full:
            r = self._r_idx
            fx, F, Q = fx[..., self._rs], F[..., r[:, None], r], Q[..., r[:, None], r]
        if self._lognormal:
            Q = np.array(Q, dtype=np.float64)
            x_r = X[..., self._rs]
            for i in self._lognormal:
                inc = fx[..., i] - x_r[..., i]
                Q[..., i, i] += lognormal_remainder_variance(inc, F[..., i, :], i, self._P)
        return fx, F, Q

    def _predict(self, u: FloatArray) -> StepInfo | None:
        if self._ekf is not None:
            return self._ekf._predict(u)
        fx_r, F, Q = self._linearize_core(u)
        x_r, P, repairs = predict_repaired(fx_r, self._P, F, Q)
        X = np.empty_like(self._X)
        X[..., self._rs] = x_r
        X[..., self._ps] = self._X[..., self._ps]
        self._X, self._P = X, P
        return step_info(ess=self._ess_now, repairs=repairs)

    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        if self._ekf is not None:
            return self._with_ess(self._ekf._update(y, measurement))
        X = self._X
        y_pred, H, R = linearize_measurement(measurement, X)
        if self._scaled:  # each member's sensor noise at its own scale
            factor = 1.0 + (self._member_scale - 1.0) * sensor_share(measurement, X)
            R = R * (factor[:, None, None] if np.ndim(X) > 1 else float(factor[0]))
        try:
            res, repairs = update_repaired(
                X[..., self._rs], self._P, y, y_pred, H[..., self._rs], R
            )
        except EstimatorError as exc:
            raise EstimatorError(f"{self.name}: {exc}") from None
        Xn = np.empty_like(X)
        Xn[..., self._rs] = res.x
        Xn[..., self._ps] = X[..., self._ps]
        self._X, self._P = Xn, res.P
        if self._single:  # weight 1: the member's own innovation statistics
            return step_info(
                updated=True,
                innovation=res.innovation,
                innovation_cov=res.S,
                nis=float(res.nis),
                ess=1.0,
                repairs=repairs,
            )
        S = res.S  # (M, p, p)
        # the mixture's predicted measurement, under the weights before this update
        all_p = self._all if self._all.size == S.shape[-1] else np.arange(S.shape[-1])
        y_hat, S_mix = _mixture(self._w, y_pred, S, all_p)
        e_mix = y - y_hat
        if S.shape[-1] == 1:
            nis_mix = float(e_mix[0]) ** 2 / float(S_mix[0, 0])
            logdet = np.log(S[:, 0, 0])
        else:
            nis_mix = float(e_mix @ chol_solve(S_mix, e_mix[:, None])[:, 0])
            logdet = np.linalg.slogdet(S)[1]
        logw, w, ess = _reweigh(
            self._logw, np.asarray(res.nis), logdet, S.shape[-1], self.config.weight_floor
        )
        if not ess == ess:
            raise EstimatorError(f"{self.name}: every member's likelihood is zero or not finite")
        self._logw, self._w, self._ess_now = logw, w, ess
        return step_info(
            updated=True,
            innovation=e_mix,
            innovation_cov=S_mix,
            nis=nis_mix,
            ess=ess,
            repairs=repairs,
        )

    def _step(self, u: FloatArray, y: FloatArray, measurement: Measurement) -> StepInfo:
        if self._ekf is not None:  # the EKF's fused step
            return self._with_ess(self._ekf._step(u, y, measurement))
        return self._merged(self._predict(u), self._update(y, measurement))

    @staticmethod
    def _with_ess(info: StepInfo) -> StepInfo:
        """The one member's diagnostics, with its ESS (1)."""
        return step_info(
            updated=info.updated,
            innovation=info.innovation,
            innovation_cov=info.innovation_cov,
            nis=info.nis,
            ess=1.0,
            resampled=False,
            repairs=info.repairs,
        )

    def _estimate(self) -> Gaussian:
        if self._ekf is not None:
            return self._ekf._estimate()
        if self._single:
            cov = np.zeros((self._n, self._n))
            r = self._r_idx
            cov[r[:, None], r] = self._P
            return Gaussian.handed_over(self._X, cov)
        mean, cov = _mixture(self._w, self._X, self._P, self._r_idx)
        p = self._p_idx
        cov[p, p] += self._cell_var
        return Gaussian.handed_over(mean, cov)


def make(
    dynamics: Dynamics,
    measurement: Measurement,
    config: MMConfig | None = None,
    rng: np.random.Generator | None = None,
) -> MultipleModelEstimator:
    """Factory used by the registry (the constructor)."""
    return MultipleModelEstimator(dynamics, measurement, config, rng)
