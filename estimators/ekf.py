"""Extended Kalman filter (the paper's estimator), with an optional iterated update.

Predict: ``x' = f(x, u)``, ``P' = F P F^T + Q(x, u)`` with ``F = df/dx`` at the
current mean. Update: linearise ``h`` at the predicted mean (or, with
``iterations > 1``, Gauss-Newton iterate the linearisation point as in the iterated
EKF), Cholesky-solved gain, Joseph-form covariance. ``R(x)`` is evaluated at the
linearisation point, which matters for relative (state-dependent) sensor noise.

Optional compensation of an exponential increment (off by default):
``lognormal_increments`` names states whose step is ``x_i' = x_i + exp(l(x, u))`` with
``l`` close to linear in the state over the belief (a rate learned in log
coordinates: CEM43's dose, whose rate is ``R^(43 - T)``). The first-order predict
takes ``exp(l)`` as linear in ``x``; the filter adds to ``Q_ii`` the variance of what
that leaves out, the remainder ``r = inc (e^X - 1 - X)`` with ``inc = exp(l(x_hat))``
and ``X = J (x - x_hat) ~ N(0, s^2)``, ``s^2 = J P J^T``, ``J = dl/dx`` read off the
state's row of ``F`` (``F_i = e_i + inc J``)::

    Var r = inc^2 (e^(s^2) (e^(s^2) - 1) - 2 s^2 e^(s^2 / 2) + s^2)   (~ inc^2 s^4 / 2)

The remainder's mean, ``inc (e^(s^2 / 2) - 1)``, and its correlation with the state
are left out: predicting with the lognormal mean (the exact moments of a Gaussian
belief) made the filter worse where the belief is far from Gaussian (the sensor's
gain against the dose, in the ``joint`` conditions), as measured in the README.

Optional mean constraints (off by default) implement what the physics implies
without the estimator knowing the physics: ``nonnegative_states`` (state names)
clips those components of the mean at zero, ``nondecreasing_states`` keeps them at
or above the previous step's estimate. The projection moves the mean only (estimate projection);
the covariance is left as computed.

References
----------
Bell & Cathey (1993), "The iterated Kalman filter update as a Gauss-Newton method".
Gelb (1974), *Applied Optimal Estimation*, sec. 6.1 (second-order filters).
Simon (2010), "Kalman filtering with state constraints: a survey".
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from estimators.base import Estimator, StepInfo, step_info
from estimators.compiled import predict_condition_scalar
from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.gaussian import Gaussian
from estimators.interfaces import (
    ArrayLike,
    Dynamics,
    FloatArray,
    Measurement,
    linearize_dynamics,
    linearize_measurement,
)
from estimators.kalman import (
    INDEFINITE_S,
    Conditioned,
    condition_on,
    kernel_operands,
    predict_repaired,
    psd_repair,
    repaired,
    update_repaired,
)
from estimators.layout import StateLayout

__all__ = [
    "MAX_LOG_INCREMENT_VARIANCE",
    "EKFConfig",
    "ExtendedKalmanFilter",
    "lognormal_remainder_variance",
    "make",
]

_SHAPE_11 = (1, 1)

#: The largest variance of the log increment that :func:`lognormal_remainder_variance`
#: takes, ``s^2 = 9`` (a rate uncertain by a factor e^3 = 20 at one sd): the remainder's
#: variance grows as ``e^(2 s^2)``, which past this is an overflow rather than a belief
#: about the dose (over 3 runs of each `joint` condition it stayed below 1.2).
MAX_LOG_INCREMENT_VARIANCE = 9.0


StateRef = str | int
"""A state named as in the dynamics' ``state_names`` (an integer index is deprecated)."""


def _state_refs(value: object, field: str) -> tuple[StateRef, ...]:
    """``value`` as a tuple of state names (and deprecated non-negative indices)."""
    if isinstance(value, str):
        value = (value,)  # one name, not its letters
    try:
        items = tuple(value)  # type: ignore[call-overload]
    except TypeError:
        raise EstimatorConfigError(f"{field} must be a tuple of state names") from None
    out: list[StateRef] = []
    for item in items:
        if isinstance(item, str) and item.strip():
            out.append(item.strip())
        elif isinstance(item, int | np.integer) and not isinstance(item, bool):
            if item < 0:
                raise EstimatorConfigError(f"{field} must hold state names, got {item}")
            out.append(int(item))
        else:
            raise EstimatorConfigError(f"{field} must hold state names, got {item!r}")
    return tuple(out)


def _state_indices(refs: tuple[StateRef, ...], field: str, layout: StateLayout) -> np.ndarray:
    """The indices of ``refs`` in ``layout``; integers (also as text) are deprecated."""
    out = []
    for ref in refs:
        if isinstance(ref, str):
            try:
                out.append(layout.index(ref))
                continue
            except EstimatorConfigError as exc:
                try:  # a deprecated index as text ("1" from a command line)
                    i = int(ref)
                except ValueError:
                    raise EstimatorConfigError(f"ekf: {field}: {exc}") from None
        else:
            i = ref
        if not 0 <= i < layout.dim:
            raise EstimatorConfigError(
                f"ekf: {field}: state index {i} out of range for {layout.dim} states "
                f"({', '.join(layout.names)}); name the states instead"
            )
        warnings.warn(
            f"ekf: {field} by index ({i}) is deprecated; name the state ({layout.names[i]!r})",
            DeprecationWarning,
            stacklevel=3,
        )
        out.append(i)
    return np.array(out, dtype=np.intp)


@dataclass(frozen=True, slots=True, kw_only=True)
class EKFConfig:
    """Configuration of :class:`ExtendedKalmanFilter`.

    Parameters
    ----------
    iterations : int
        Gauss-Newton iterations of the update (1: the standard EKF).
    nonnegative_states : tuple of str
        Names of the states whose mean is clipped at zero (e.g. ``("CEM_min",)``, an
        accumulated dose), resolved against the dynamics' ``state_names`` when the
        filter is built. Integer state indices are still read, deprecated.
    nondecreasing_states : tuple of str
        Names of the states whose mean may not fall below the previous step's
        estimate (integer indices deprecated, as above).
    lognormal_increments : tuple of str
        Names of the states whose increment per step is the exponential of a
        function near-linear in the state (``x_i' = x_i + exp(l)``, e.g.
        ``("CEM_min",)``): the predict adds the variance its linearisation of the
        exponential leaves out (module docstring).
    """

    iterations: int = 1
    nonnegative_states: tuple[StateRef, ...] = ()
    nondecreasing_states: tuple[StateRef, ...] = ()
    lognormal_increments: tuple[StateRef, ...] = ()

    def __post_init__(self) -> None:
        if int(self.iterations) < 1:
            raise EstimatorConfigError(f"iterations must be >= 1, got {self.iterations}")
        object.__setattr__(self, "iterations", int(self.iterations))
        for name in ("nonnegative_states", "nondecreasing_states", "lognormal_increments"):
            object.__setattr__(self, name, _state_refs(getattr(self, name), name))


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
        layout = StateLayout.of(dynamics)
        self._nonneg = _state_indices(cfg.nonnegative_states, "nonnegative_states", layout)
        self._nondec = _state_indices(cfg.nondecreasing_states, "nondecreasing_states", layout)
        self._constrained = bool(self._nonneg.size or self._nondec.size)
        self._lognormal = _state_indices(
            cfg.lognormal_increments, "lognormal_increments", layout
        ).tolist()
        self._iterations = cfg.iterations
        self._H_shape = (1, self._n)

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
        return self._predict_with(*self._linearized(u))

    def _linearized(self, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F`` and ``Q`` at the current mean, ``Q`` with the remainder's variance
        of each ``lognormal_increments`` state added (module docstring)."""
        fx, F, Q = linearize_dynamics(self.dynamics, self._x, u)
        if not self._lognormal:
            return fx, F, Q
        Q = np.array(Q, dtype=np.float64)  # the model's may be shared or read-only
        for i in self._lognormal:
            Q[i, i] += _remainder_variance_one(float(fx[i] - self._x[i]), F[i], i, self._P)
        return fx, F, Q

    def _predict_with(self, fx: FloatArray, F: FloatArray, Q: FloatArray) -> StepInfo | None:
        """The predict from the dynamics linearised at the current mean."""
        if self._nondec.size:
            self._floor = self._x[self._nondec].copy()
        # x: a new array (the constraints write into it)
        self._x, self._P, repairs = predict_repaired(fx, self._P, F, Q)
        if self._constrained:
            self._constrain()
        return StepInfo(repairs=repairs) if repairs else None

    def _update(self, y: FloatArray, measurement: Measurement) -> StepInfo:
        return self._update_with(y, measurement, *linearize_measurement(measurement, self._x))

    def _update_with(
        self,
        y: FloatArray,
        measurement: Measurement,
        y_pred: FloatArray,
        H: FloatArray,
        R: FloatArray,
    ) -> StepInfo:
        """The update from the measurement linearised at the current mean."""
        x0, P0 = self._x, self._P
        if self._iterations == 1:
            res, repairs = self._shared_update(x0, P0, y, y_pred, H, R)
            first = res
        else:
            res = first = condition_on(x0, P0, y, y_pred, H, R)
            for _ in range(self._iterations - 1):
                xi = res.x
                h_i, H, R = linearize_measurement(measurement, xi)
                res = condition_on(x0, P0, y, h_i + H @ (x0 - xi), H, R)
            P_new, repairs = psd_repair(res.P, symmetric=True)
            res = res._replace(P=P_new)
        self._P = res.P
        self._x = res.x  # a new array from the kernel (the constraints write into it)
        if self._constrained:
            self._constrain()
        # innovation statistics refer to the prior linearisation (the standard NIS)
        return step_info(
            updated=True,
            innovation=first.innovation,
            innovation_cov=first.S,
            nis=float(first.nis),
            repairs=repairs,
        )

    def _shared_update(
        self,
        x: FloatArray,
        P: FloatArray,
        y: FloatArray,
        y_pred: FloatArray,
        H: FloatArray,
        R: FloatArray,
    ) -> tuple[Conditioned, int]:
        """:func:`~estimators.kalman.update_repaired` (the update BatchEKF runs too)."""
        try:
            return update_repaired(x, P, y, y_pred, H, R)
        except EstimatorError as exc:
            raise EstimatorError(f"{self.name}: {exc}") from None

    def _scalar_update(self, H: FloatArray, R: FloatArray) -> bool:
        """Whether the update is the compiled one: one scalar measurement, no iterations."""
        return self._iterations == 1 and H.shape == self._H_shape and R.shape == _SHAPE_11

    def _accept_scalar(
        self, x: FloatArray, P: FloatArray, pd: bool, e0: float, s: float
    ) -> StepInfo:
        """Take a compiled scalar update's posterior (``pd``: ``P`` positive definite)."""
        if not s > 0.0:
            raise EstimatorError(f"{self.name}: {INDEFINITE_S}")
        self._P, repairs = repaired(P, pd)
        self._x = x
        if self._constrained:
            self._constrain()
        return step_info(
            updated=True,
            innovation=np.array([e0]),
            innovation_cov=np.array([[s]]),
            nis=e0 * e0 / s,
            repairs=repairs,
        )

    def _step(self, u: FloatArray, y: FloatArray, measurement: Measurement) -> StepInfo:
        """Predict and update, in one compiled call for the standard scalar-measurement EKF.

        The same arithmetic as ``_predict`` then ``_update`` (bit for bit); the model
        evaluations are shared with the two-call path it falls back to.
        """
        fx, F, Q = self._linearized(u)
        if self._constrained:  # the update linearises at the constrained prediction
            return self._merged(self._predict_with(fx, F, Q), self._update(y, measurement))
        lin = linearize_measurement(measurement, fx)
        y_pred, H, R = lin
        P = self._P
        if self._scalar_update(H, R) and kernel_operands(F, P, Q):
            e0 = float(y[0]) - float(y_pred[0])
            x, P_new, s, status = predict_condition_scalar(fx, P, F, Q, e0, H[0], float(R[0, 0]))
            if status != 2:  # 2: the prediction needs a repair; the two-call path does it
                return self._accept_scalar(x, P_new, status == 0, e0, s)
        before = self._predict_with(fx, F, Q)
        return self._merged(before, self._update_with(y, measurement, *lin))

    def _estimate(self) -> Gaussian:
        # the filter never writes into its arrays after this (each step makes new ones)
        return Gaussian.handed_over(self._x, self._P)


def lognormal_remainder_variance(
    inc: ArrayLike, F_i: ArrayLike, i: int, P: ArrayLike
) -> FloatArray:
    """The variance of ``inc (e^X - 1 - X)``, ``X ~ N(0, s^2)``: what linearising an
    increment ``inc = exp(l)`` at the mean leaves out (0 where ``inc <= 0``).

    ``F_i`` is the state's row of ``F`` (``e_i + inc dl/dx``), ``P`` the belief's
    covariance; ``s^2 = J P J^T`` with ``J = (F_i - e_i) / inc``. One belief
    (``inc`` a scalar, ``F_i (n,)``, ``P (n, n)``) or a batch (``(B,)``, ``(B, n)``,
    ``(B, n, n)``); the result has ``inc``'s shape. ``s^2`` is capped at
    :data:`MAX_LOG_INCREMENT_VARIANCE`.
    """
    if isinstance(inc, float | np.floating):  # one belief (the EKF's step)
        return np.float64(_remainder_variance_one(float(inc), F_i, i, P))
    inc = np.asarray(inc, dtype=np.float64)
    d = np.array(F_i, dtype=np.float64)
    d[..., i] -= 1.0
    grows = inc > 0.0
    scale = np.where(grows, inc, 1.0)
    s2 = np.einsum("...i,...ij,...j->...", d, np.asarray(P), d) / scale**2
    s2 = np.clip(s2, 0.0, MAX_LOG_INCREMENT_VARIANCE)
    # e^(s2) (e^(s2) - 1) - 2 s2 e^(s2/2) + s2 as (m - s2) + m^2 - 2 s2 h, m = e^(s2) - 1,
    # h = e^(s2/2) - 1: each term O(s2^2), so no digits cancel when s2 is small.
    m = np.expm1(s2)
    h = np.expm1(0.5 * s2)
    var = scale**2 * np.maximum((m - s2) + m * m - 2.0 * s2 * h, 0.0)
    return np.where(grows, var, 0.0)


def _remainder_variance_one(inc: float, F_i: Any, i: int, P: Any) -> float:
    """:func:`lognormal_remainder_variance` of one belief, in floats."""
    if not inc > 0.0:
        return 0.0
    d = np.array(F_i, dtype=np.float64)
    d[i] -= 1.0
    s2 = min(max(float(d @ (P @ d)), 0.0) / (inc * inc), MAX_LOG_INCREMENT_VARIANCE)
    m, h = math.expm1(s2), math.expm1(0.5 * s2)
    return inc * inc * max((m - s2) + m * m - 2.0 * s2 * h, 0.0)


def make(
    dynamics: Dynamics,
    measurement: Measurement,
    config: EKFConfig | None = None,
    rng: np.random.Generator | None = None,
) -> ExtendedKalmanFilter:
    """Factory used by the registry (the constructor)."""
    return ExtendedKalmanFilter(dynamics, measurement, config, rng)
