"""Fixed-lag smoother: an adapter over gtsam's ``IncrementalFixedLagSmoother``.

The factor graph over states ``x[k]`` (integer keys ``X(k)``, timestamps ``k``, so
the lag is in steps) holds three kinds of factor:

- a prior on ``x[0]`` (``PriorFactorVector`` with the prior covariance);
- a process ``CustomFactor`` on ``(x[k], x[k+1])``: error ``x[k+1] - f(x[k], u[k])``,
  Jacobians ``(-F, I)``, noise ``Q(x, u)`` evaluated at the estimate of ``x[k]``;
- a measurement ``CustomFactor`` on ``x[k]``: error ``h(x[k]) - y[k]``, Jacobian
  ``H``; skipped when ``y`` is missing. Optionally robust (Huber).

The prediction that feeds the new factor's initial value, the NIS and the frozen
``R`` is linearised at iSAM2's linearisation point of ``x[k]`` rather than at its
current estimate (exact for linear dynamics; it saves one model pass per step).

Approximation: a state-dependent ``R(x)`` (relative sensor noise) and ``Q(x, u)`` are
frozen when their factor is created (at the predicted state and at the current
estimate respectively); the residuals and Jacobians are re-evaluated on
relinearisation, the noise models are not.

:meth:`FixedLagSmoother.predict` and :meth:`~FixedLagSmoother.update` queue factors;
the smoother is updated once per step, when the estimate is next needed. The
estimate is the newest state with ``marginalCovariance``; :meth:`smoothed` returns
the whole window. gtsam is imported in this module only.

References
----------
Kaess et al. (2012), "iSAM2: incremental smoothing and mapping using the Bayes tree".
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, ClassVar, Literal, NamedTuple

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from estimators.base import Estimator, StepInfo, step_info
from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.gaussian import Gaussian, Trajectory
from estimators.interfaces import Dynamics, FloatArray, Measurement, f_and_jacobian
from estimators.kalman import identity, nis, predict_repaired, symmetrize

__all__ = ["FLSConfig", "FixedLagSmoother", "SmoothedWindow", "make"]


@dataclass(frozen=True, slots=True, kw_only=True)
class FLSConfig:
    """Configuration of :class:`FixedLagSmoother`.

    Parameters
    ----------
    lag_steps : int
        Smoother lag in steps: states older than ``newest - lag_steps`` are
        marginalised out.
    huber_k : float or None
        Huber threshold (in standard deviations) for robust measurement factors;
        None for Gaussian ones.
    relinearize_threshold : float
        iSAM2 relinearises a variable whose update exceeds this (gtsam's default).
    relinearize_skip : int
        iSAM2 checks for relinearisation every this many updates (gtsam's default).
        Each relinearised process factor costs a Python call of ``f`` and its
        Jacobian, so ``1e-3`` / ``1`` is about four times slower per step.
    wildfire_threshold : float
        iSAM2 back-substitution stops where updates fall below this; 0 solves fully
        (exact smoothed states; cheap at these sizes).
    prior_jitter : float
        Added to the prior's variances (relative to its trace + 1) so a singular
        prior (e.g. a dose known to be zero) gives a valid noise model.
    factorization : {"qr", "cholesky"}
        iSAM2 elimination. QR is the default: with a nearly deterministic state
        (a dose that stops growing once the tissue cools) Cholesky squares the
        condition number and gtsam reports an indeterminate system.
    """

    lag_steps: int = 20
    huber_k: float | None = None
    relinearize_threshold: float = 0.1
    relinearize_skip: int = 10
    wildfire_threshold: float = 0.0
    prior_jitter: float = 1e-12
    factorization: Literal["qr", "cholesky"] = "qr"

    def __post_init__(self) -> None:
        if int(self.lag_steps) < 1:
            raise EstimatorConfigError(f"lag_steps must be >= 1, got {self.lag_steps}")
        object.__setattr__(self, "lag_steps", int(self.lag_steps))
        if self.huber_k is not None and not float(self.huber_k) > 0.0:
            raise EstimatorConfigError(f"huber_k must be positive, got {self.huber_k}")
        if int(self.relinearize_skip) < 1:
            raise EstimatorConfigError("relinearize_skip must be >= 1")
        object.__setattr__(self, "relinearize_skip", int(self.relinearize_skip))
        if self.factorization not in ("qr", "cholesky"):
            raise EstimatorConfigError(
                f"factorization must be qr or cholesky, got {self.factorization!r}"
            )
        for name in ("relinearize_threshold", "wildfire_threshold", "prior_jitter"):
            if float(getattr(self, name)) < 0.0:
                raise EstimatorConfigError(f"{name} must be >= 0")


class SmoothedWindow(NamedTuple):
    """The smoother's window: ``trajectory[i]`` is the smoothed ``x[steps[i]]``."""

    steps: np.ndarray
    trajectory: Trajectory


def _process_error(
    dynamics: Any,
    u: FloatArray,
    cache: tuple[FloatArray, FloatArray, FloatArray],
    this: gtsam.CustomFactor,
    values: gtsam.Values,
    H: Any,
) -> FloatArray:
    """Error ``x[k+1] - f(x[k], u)`` with Jacobians ``(-F, I)``.

    ``cache`` holds ``(x, f(x, u), F(x, u))`` from the prediction; it is used when
    ``x[k]`` is exactly that point (the usual first linearisation).
    """
    k0, k1 = this.keys()
    x0 = values.atVector(k0)
    x1 = values.atVector(k1)
    if (x0 == cache[0]).all():  # np.array_equal for two (n,) arrays, cheaper
        fx, F = cache[1], cache[2]
    elif H is None:
        return x1 - np.asarray(dynamics.f(x0, u), dtype=np.float64)
    else:
        fx, F = f_and_jacobian(dynamics, x0, u)
    if H is None:
        return x1 - fx
    H[0] = -F
    H[1] = identity(x0.shape[0])
    return x1 - fx


def _measurement_error(
    measurement: Measurement, y: FloatArray, this: gtsam.CustomFactor, values: gtsam.Values, H: Any
) -> FloatArray:
    """Error ``h(x) - y`` with Jacobian ``H``."""
    x = values.atVector(this.keys()[0])
    if H is not None:
        H[0] = np.asarray(measurement.jacobian(x), dtype=np.float64)
    return np.asarray(measurement.h(x), dtype=np.float64) - y


def _covariance_model(C: FloatArray) -> Any:
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(C, dtype=np.float64))


class FixedLagSmoother(Estimator):
    """Incremental fixed-lag smoother (gtsam iSAM2) behind the :class:`Estimator` API.

    Parameters
    ----------
    dynamics, measurement, config, rng
        See :class:`estimators.base.Estimator`; ``config`` is an :class:`FLSConfig`;
        ``rng`` is unused.
    """

    name: ClassVar[str] = "fls"
    config_type: ClassVar[type] = FLSConfig
    #: gtsam's smoother cannot be copied: a late measurement is taken on arrival.
    replayable: ClassVar[bool] = False

    def _params(self) -> gtsam.ISAM2Params:
        cfg: FLSConfig = self.config
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(float(cfg.relinearize_threshold))
        params.relinearizeSkip = cfg.relinearize_skip
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(float(cfg.wildfire_threshold))
        params.setOptimizationParams(gn)
        params.setFactorization(cfg.factorization.upper())
        return params

    def _reset(self, prior: Gaussian) -> None:
        cfg: FLSConfig = self.config
        self._smoother = gtsam.IncrementalFixedLagSmoother(float(cfg.lag_steps), self._params())
        self._k = 0
        cov = np.array(prior.cov)
        jitter = cfg.prior_jitter * (1.0 + float(np.trace(cov)))
        cov[np.diag_indices_from(cov)] += jitter
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps: dict[int, float] = {}
        self._graph.add(gtsam.PriorFactorVector(X(0), np.array(prior.mean), _covariance_model(cov)))
        self._values.insert(X(0), np.array(prior.mean))
        self._x_lin = np.array(prior.mean)
        self._stamps[X(0)] = 0.0
        self._dirty = True
        self._est = prior
        self._pred: tuple[FloatArray, FloatArray] | None = None

    def _flush(self) -> None:
        if not self._dirty:
            return
        try:
            self._smoother.update(self._graph, self._values, self._stamps)
        except RuntimeError as exc:
            # gtsam's messages run over many lines; the first says what happened
            first = (str(exc).strip().splitlines() or ["(no message)"])[0]
            raise EstimatorError(f"fls: gtsam update failed: {first}") from None
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._stamps = {}
        key = X(self._k)
        mean = np.array(self._smoother.calculateEstimateVector(key), dtype=np.float64)
        cov = symmetrize(np.asarray(self._smoother.marginalCovariance(key), dtype=np.float64))
        self._est = Gaussian.handed_over(mean, cov)
        self._dirty = False

    def _predict(self, u: FloatArray) -> StepInfo | None:
        self._flush()
        x, P = self._est.mean, self._est.cov  # read only
        # Linearise at iSAM2's linearisation point of x[k] (the value inserted for
        # it), where the new process factor is linearised too: one model pass serves
        # both. x_pred = f(x_lin) + F (x - x_lin) is exact for linear dynamics.
        x_lin = self._x_lin
        f_lin, F = f_and_jacobian(self.dynamics, x_lin, u)
        Q = np.array(self.dynamics.process_noise(x, u), dtype=np.float64)
        x_pred, P_pred, repairs = predict_repaired(f_lin + F.dot(x - x_lin), P, F, Q)
        k1 = self._k + 1
        cache = (x_lin, f_lin, F)
        self._graph.add(
            gtsam.CustomFactor(
                _covariance_model(Q),
                [X(self._k), X(k1)],
                partial(_process_error, self.dynamics, u, cache),  # u: owned (m,) array
            )
        )
        self._values.insert(X(k1), x_pred)
        self._x_lin = x_pred
        self._stamps[X(k1)] = float(k1)
        self._k = k1
        self._pred = (x_pred, P_pred)
        self._dirty = True
        # until the smoother runs, the estimate is the linearised prediction
        self._est = Gaussian.handed_over(x_pred, P_pred)  # neither is written to again
        return StepInfo(repairs=repairs) if repairs else None

    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        cfg: FLSConfig = self.config
        x_pred, P_pred = self._est.mean, self._est.cov  # read only
        R = np.asarray(measurement.noise(x_pred), dtype=np.float64)
        H = np.asarray(measurement.jacobian(x_pred), dtype=np.float64)
        e = y - np.asarray(measurement.h(x_pred), dtype=np.float64)
        S = symmetrize(H.dot(P_pred).dot(H.T) + R)
        model = _covariance_model(R)
        if cfg.huber_k is not None:
            model = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(float(cfg.huber_k)), model
            )
        self._graph.add(
            gtsam.CustomFactor(
                model,
                [X(self._k)],
                partial(_measurement_error, measurement, y),  # y: owned
            )
        )
        self._dirty = True
        if S.shape == (1, 1) and S[0, 0] > 0.0:
            e0 = float(e[0])
            v = e0 * (e0 / float(S[0, 0]))  # nis(e, S) for a scalar measurement
        else:
            v = float(nis(e, S))  # raises for an S that is not positive definite
        return step_info(updated=True, innovation=e, innovation_cov=S, nis=v)

    def _estimate(self) -> Gaussian:
        self._flush()
        return self._est

    def smoothed(self) -> SmoothedWindow:
        """Smoothed means and marginal covariances of every state in the window.

        Returns
        -------
        SmoothedWindow
            ``steps`` (ascending step indices ``k``) and a :class:`Trajectory` of
            the smoothed beliefs about ``x[k]``; the last entry equals
            :attr:`estimate`.
        """
        self._require_ready()
        self._flush()
        stamps = self._smoother.timestamps()
        keys = sorted(stamps, key=lambda key: stamps[key])
        steps = np.array([gtsam.Symbol(key).index() for key in keys], dtype=np.int64)
        means = np.array([self._smoother.calculateEstimateVector(key) for key in keys])
        covs = np.array([symmetrize(self._smoother.marginalCovariance(key)) for key in keys])
        return SmoothedWindow(steps, Trajectory(means, covs, tuple(self.dynamics.state_names)))


def make(
    dynamics: Dynamics,
    measurement: Measurement,
    config: FLSConfig | None = None,
    rng: np.random.Generator | None = None,
) -> FixedLagSmoother:
    """Factory used by the registry."""
    return FixedLagSmoother(dynamics, measurement, config, rng)
