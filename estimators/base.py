"""The :class:`Estimator` base class (template methods) and its diagnostics record.

Public methods validate their arguments and handle missing measurements; a subclass
implements four private hooks:

``_reset(prior)``
    start from ``prior`` (a validated :class:`Gaussian` of the right dimension);
``_predict(u)``
    propagate the belief through the dynamics under input ``u`` (float64, ``(m,)``);
    may return a :class:`StepInfo` (e.g. with ``repairs``);
``_update(y, measurement)``
    condition on ``y`` (float64, ``(p',)``, finite) under ``measurement`` (the
    estimator's measurement model, or a view of the observed components when ``y``
    was partially missing); returns a :class:`StepInfo`;
``_estimate()``
    return the current belief as a :class:`Gaussian`.

One optional hook, for estimators that can fuse the two halves of a step:

``_step(u, y, measurement)``
    ``_predict(u)`` then ``_update(y, measurement)``, returning the step's merged
    :class:`StepInfo`; :meth:`Estimator.step` calls it when ``y`` has an observed
    component. The default does exactly that; an override must give the same
    result (the conformance suite checks ``step`` against ``predict`` + ``update``).

Only :meth:`Estimator.run` has a default built on :meth:`Estimator.step`; nothing
defaults back to ``run``.

Time index: ``step(u[k], y[k+1])`` turns the estimate of ``x[k]`` into that of
``x[k+1]``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, final

import numpy as np

from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.gaussian import Gaussian, Trajectory
from estimators.interfaces import ArrayLike, Dynamics, FloatArray, Measurement
from estimators.numeric import NAN

__all__ = ["Estimator", "StepInfo", "step_info"]


@dataclass(frozen=True, slots=True, kw_only=True)
class StepInfo:
    """Diagnostics of the last :meth:`Estimator.step` (or predict/update).

    Built by keyword (``StepInfo(updated=True, nis=...)``); fields left out take
    their defaults.

    Attributes
    ----------
    updated : bool
        Whether a measurement was used (False when ``y`` was missing).
    innovation : ndarray, shape (p,), or None
        ``y - h(x_pred)`` (for particle filters, ``y`` minus the predicted mean of ``h``).
    innovation_cov : ndarray, shape (p, p), or None
        Its predicted covariance ``S``.
    nis : float
        Normalised innovation squared ``e^T S^-1 e`` (NaN without an update).
    ess : float
        Effective sample size after the step (particle filters; NaN otherwise).
    resampled : bool
        Whether particles were resampled.
    repairs : int
        Covariance matrices that had to be repaired to stay PSD during the step.
    """

    updated: bool = False
    innovation: FloatArray | None = None
    innovation_cov: FloatArray | None = None
    nis: float = NAN
    ess: float = NAN
    resampled: bool = False
    repairs: int = 0


def step_info(
    *,
    updated: bool = False,
    innovation: FloatArray | None = None,
    innovation_cov: FloatArray | None = None,
    nis: float = NAN,
    ess: float = NAN,
    resampled: bool = False,
    repairs: int = 0,
) -> StepInfo:
    """``StepInfo(**fields)``, with the slots set directly: the per-step constructor.

    The frozen dataclass's ``__init__`` goes through ``object.__setattr__`` once per
    field; setting the slots directly saves about 2.5 us per filter step (CPU time
    of a 300-step EKF run on the shipped NSS, with one or the other, interleaved).
    Keyword-only, each slot set by its name: the same fields and defaults as
    :class:`StepInfo` (``tests/estimators/test_fast_paths.py`` checks both).
    """
    info = _new(StepInfo)
    _set_updated(info, updated)
    _set_innovation(info, innovation)
    _set_innovation_cov(info, innovation_cov)
    _set_nis(info, nis)
    _set_ess(info, ess)
    _set_resampled(info, resampled)
    _set_repairs(info, repairs)
    return info


_new = object.__new__
_slot_setters = {name: StepInfo.__dict__[name].__set__ for name in StepInfo.__slots__}
_set_updated = _slot_setters["updated"]
_set_innovation = _slot_setters["innovation"]
_set_innovation_cov = _slot_setters["innovation_cov"]
_set_nis = _slot_setters["nis"]
_set_ess = _slot_setters["ess"]
_set_resampled = _slot_setters["resampled"]
_set_repairs = _slot_setters["repairs"]

_EMPTY = StepInfo()
"""Diagnostics with nothing to report (shared: StepInfo is frozen)."""


class _ObservedSubset:
    """A view of a :class:`Measurement` restricted to some output components."""

    def __init__(self, base: Measurement, index: np.ndarray) -> None:
        self._base = base
        self._idx = index
        self.output_names = tuple(base.output_names[i] for i in index)

    def h(self, x: FloatArray) -> FloatArray:
        return np.asarray(self._base.h(x))[..., self._idx]

    def jacobian(self, x: FloatArray) -> FloatArray:
        return np.asarray(self._base.jacobian(x))[..., self._idx, :]

    def noise(self, x: FloatArray) -> FloatArray:
        R = np.asarray(self._base.noise(x))
        return R[..., self._idx, :][..., :, self._idx]


class Estimator(ABC):
    """Base class of every recursive state estimator.

    Parameters
    ----------
    dynamics : Dynamics
        State model, ``x[k+1] = f(x[k], u[k]) + w``.
    measurement : Measurement
        Measurement model, ``y = h(x) + v``.
    config : dataclass instance or None
        An instance of the subclass's ``config_type`` (None: its defaults).
    rng : numpy.random.Generator or None
        Random stream. Required by stochastic estimators (``stochastic = True``).
        :meth:`reset` rewinds it to its state at construction, so a rerun after
        ``reset`` is identical; pass ``reset(prior, rng=...)`` for a fresh stream.

    Attributes
    ----------
    name : str
        Registry name (class attribute).
    config_type : type
        Frozen dataclass of the configuration (class attribute).
    stochastic : bool
        Whether the estimator draws random numbers (class attribute).
    uses_measurements : bool
        False for estimators that ignore measurements (the open-loop baseline).
    replayable : bool
        Whether a copy (``copy.deepcopy``) continues exactly as the original would,
        so that a late measurement can be applied at its own time by replaying the
        steps since then from a copy (``control.simulation``); False for an
        estimator holding state that cannot be copied (the gtsam smoother).
    """

    name: ClassVar[str] = "estimator"
    config_type: ClassVar[type] = type(None)
    stochastic: ClassVar[bool] = False
    uses_measurements: ClassVar[bool] = True
    replayable: ClassVar[bool] = True

    def __init__(
        self,
        dynamics: Dynamics,
        measurement: Measurement,
        config: Any = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not isinstance(dynamics, Dynamics):
            raise EstimatorConfigError(
                f"{self.name}: dynamics lacks the Dynamics protocol "
                "(state_names, dt_s, dim, f, jacobian, process_noise)"
            )
        if not isinstance(measurement, Measurement):
            raise EstimatorConfigError(
                f"{self.name}: measurement lacks the Measurement protocol "
                "(output_names, h, jacobian, noise)"
            )
        if config is None:
            config = self.config_type()
        if not isinstance(config, self.config_type):
            raise EstimatorConfigError(
                f"{self.name}: config must be a {self.config_type.__name__}, "
                f"got {type(config).__name__}"
            )
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise EstimatorConfigError(f"{self.name}: rng must be a numpy.random.Generator")
        if rng is None and self.stochastic:
            raise EstimatorConfigError(f"{self.name}: needs an explicit numpy.random.Generator")
        self.dynamics = dynamics
        self.measurement = measurement
        self.config = config
        self._rng0 = copy.deepcopy(rng)
        self.rng = rng
        self._n = int(dynamics.dim)
        self._p = len(measurement.output_names)
        self._yshape = (self._p,)
        self._ready = False
        self._last = _EMPTY

    # ------------------------------------------------------------------ hooks
    @abstractmethod
    def _reset(self, prior: Gaussian) -> None:
        """Start from ``prior``."""

    @abstractmethod
    def _predict(self, u: FloatArray) -> StepInfo | None:
        """Propagate through the dynamics under input ``u`` of shape (m,)."""

    @abstractmethod
    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        """Condition on a finite ``y`` of shape (p,) under ``measurement``."""

    @abstractmethod
    def _estimate(self) -> Gaussian:
        """Return the current belief."""

    def _step(self, u: FloatArray, y: FloatArray, measurement: Measurement) -> StepInfo:
        """``_predict(u)`` then ``_update(y, measurement)``; their merged diagnostics."""
        return self._merged(self._predict(u), self._update(y, measurement))

    def _merged(self, before: StepInfo | None, info: StepInfo) -> StepInfo:
        """The diagnostics of a step from those of its predict (None: nothing) and update."""
        if before is None:
            before = _EMPTY
        if before is _EMPTY and info.updated == self.uses_measurements:
            return info  # nothing to merge from the predict
        return step_info(
            updated=self.uses_measurements,
            innovation=info.innovation,
            innovation_cov=info.innovation_cov,
            nis=info.nis,
            ess=info.ess if info.ess == info.ess else before.ess,  # NaN: keep predict's ESS
            resampled=info.resampled or before.resampled,
            repairs=info.repairs + before.repairs,
        )

    # ----------------------------------------------------------------- public
    def reset(self, prior: Gaussian, *, rng: np.random.Generator | None = None) -> None:
        """Start (again) from ``prior``; also rewinds (or replaces) the random stream.

        Parameters
        ----------
        prior : Gaussian
            Belief about ``x[0]``; dimension ``dynamics.dim``.
        rng : numpy.random.Generator, optional
            New random stream; it becomes the one later resets rewind to.
        """
        if not isinstance(prior, Gaussian):
            raise EstimatorError(f"{self.name}: prior must be a Gaussian")
        if prior.dim != self._n:
            raise EstimatorError(f"{self.name}: prior has dimension {prior.dim}, need {self._n}")
        if rng is not None:
            if not isinstance(rng, np.random.Generator):
                raise EstimatorError(f"{self.name}: rng must be a numpy.random.Generator")
            self._rng0 = copy.deepcopy(rng)
        self.rng = copy.deepcopy(self._rng0)
        self._reset(prior)
        self._ready = True
        self._last = _EMPTY

    def _require_ready(self) -> None:
        if not self._ready:
            raise EstimatorError(f"{self.name}: call reset(prior) first")

    def predict(self, u: ArrayLike) -> None:
        """Propagate the estimate one step under input ``u`` (scalar or shape (m,))."""
        if not self._ready:
            self._require_ready()
        info = self._predict(self._input(u))
        self._last = _EMPTY if info is None else info

    def _input(self, u: ArrayLike) -> FloatArray:
        """``u`` as an owned float64 array of shape (m,), checked finite."""
        if type(u) is float or type(u) is np.float64:  # the usual scalar input
            if not math.isfinite(u):
                raise EstimatorError(f"{self.name}: u contains NaN or inf")
            ua = np.empty(1)
            ua[0] = u
            return ua
        ua = np.array(u, dtype=np.float64, ndmin=1)
        if ua.ndim != 1:
            raise EstimatorError(f"{self.name}: u must be a scalar or 1-D, got shape {ua.shape}")
        if not (math.isfinite(ua[0]) if ua.shape == (1,) else np.isfinite(ua).all()):
            raise EstimatorError(f"{self.name}: u contains NaN or inf")
        return ua

    def update(self, y: ArrayLike) -> None:
        """Condition on measurement ``y`` (shape (p,) or scalar for p = 1).

        NaN components are missing: an all-NaN ``y`` leaves the estimate unchanged;
        a partly missing ``y`` is used through its observed components only.
        """
        if not self._ready:
            self._require_ready()
        ya, meas = self._observed(y)
        before = self._last
        if ya is None:
            if before.updated:
                self._last = dataclasses.replace(before, updated=False)
            return
        self._last = self._merged(before, self._update(ya, meas))

    def _observed(self, y: ArrayLike) -> tuple[FloatArray | None, Measurement]:
        """``(y, measurement)`` restricted to the observed components (``None``: all missing)."""
        if self._p == 1 and (type(y) is float or type(y) is np.float64):  # the usual scalar
            if y != y:
                return None, self.measurement
            if math.isinf(y):
                raise EstimatorError(f"{self.name}: y contains inf")
            ya = np.empty(1)
            ya[0] = y
            return ya, self.measurement
        ya = np.array(y, dtype=np.float64, ndmin=1)
        if ya.shape != self._yshape:
            raise EstimatorError(f"{self.name}: y must have shape ({self._p},), got {ya.shape}")
        meas: Measurement = self.measurement
        if self._p == 1:  # scalar fast path: missing, finite or inf
            v = float(ya[0])
            if v != v:
                return None, meas
            if math.isinf(v):
                raise EstimatorError(f"{self.name}: y contains inf")
            return ya, meas
        missing = np.isnan(ya)
        if not np.isfinite(ya[~missing]).all():
            raise EstimatorError(f"{self.name}: y contains inf")
        if missing.all():
            return None, meas
        if missing.any():
            idx = np.flatnonzero(~missing)
            return ya[idx], _ObservedSubset(self.measurement, idx)  # type: ignore[return-value]
        return ya, meas

    @property
    def estimate(self) -> Gaussian:
        """Current belief about the state."""
        self._require_ready()
        return self._estimate()

    @property
    def last_step(self) -> StepInfo:
        """Diagnostics of the last predict/update pair."""
        return self._last

    @final
    def step(self, u: ArrayLike, y: ArrayLike) -> Gaussian:
        """``predict(u)`` then ``update(y)``; returns the new :attr:`estimate`.

        ``step(u[k], y[k+1])`` turns the estimate of ``x[k]`` into that of ``x[k+1]``.
        Both arguments are checked before anything changes, so a bad ``y`` raises
        without a half-done step.
        """
        if not self._ready:
            self._require_ready()
        ua = self._input(u)
        ya, meas = self._observed(y)
        if ya is None:
            info = self._predict(ua)
            self._last = _EMPTY if info is None else info
        else:
            self._last = self._step(ua, ya, meas)
        return self._estimate()

    def run(self, u_seq: ArrayLike, y_seq: ArrayLike) -> Trajectory:
        """Run ``K`` steps from the current belief (call :meth:`reset` first).

        Parameters
        ----------
        u_seq : array_like, shape (K,) or (K, m)
            ``u_seq[k]`` is the input during ``k -> k+1``.
        y_seq : array_like, shape (K,) or (K, p)
            ``y_seq[k]`` is the measurement of ``x[k+1]`` (NaN = missing).

        Returns
        -------
        Trajectory
            ``K + 1`` entries: entry 0 is the belief before the run, entry ``k + 1``
            the estimate after ``step(u_seq[k], y_seq[k])``.
        """
        self._require_ready()
        u = np.asarray(u_seq, dtype=np.float64)
        y = np.asarray(y_seq, dtype=np.float64)
        if u.ndim not in (1, 2) or y.ndim not in (1, 2) or u.shape[0] != y.shape[0]:
            raise EstimatorError(
                f"{self.name}: u_seq and y_seq must be (K,) or (K, d) of one length, "
                f"got {u.shape} and {y.shape}"
            )
        K = u.shape[0]
        means = np.empty((K + 1, self._n))
        covs = np.empty((K + 1, self._n, self._n))
        nis = np.full(K + 1, np.nan)
        ess = np.full(K + 1, np.nan)
        repairs = np.zeros(K + 1, dtype=np.int64)
        g = self.estimate
        means[0], covs[0] = g.mean, g.cov
        for k in range(K):
            g = self.step(u[k], y[k])
            info = self._last
            means[k + 1], covs[k + 1] = g.mean, g.cov
            nis[k + 1], ess[k + 1], repairs[k + 1] = info.nis, info.ess, info.repairs
        return Trajectory(means, covs, tuple(self.dynamics.state_names), nis, ess, repairs)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config!r})"
