"""The model protocols every estimator runs over.

Axis order is fixed: ``(batch..., feature)``; a time axis, where there is one, comes
just before the feature axis (``(batch..., time, feature)``). ``n`` is the state
dimension, ``m`` the input dimension and ``p`` the measurement dimension.

Inputs ``u`` are passed to models either as arrays of shape ``(..., m)`` or, when
``m == 1``, as a scalar. Estimators always pass a 1-D array of shape ``(m,)`` (a
scalar becomes ``(1,)``), so a model must broadcast the leading axes of ``u``
against those of ``x``: ``f(x[(N, n)], u[(m,)])`` is a batch of ``N`` states under
one input.

Optional extensions, used by the Gaussian filters when present and required by
nothing (a model that can compute several quantities in one pass saves the filter
one call per quantity; the results must equal those of the plain methods):

- ``Dynamics.f_and_jacobian(x, u) -> (f, F, G)`` (see :func:`f_and_jacobian`);
- ``Dynamics.linearize(x, u) -> (f, F, Q)``: the next state, ``df/dx`` and the
  process noise, everything an EKF predict needs (see :func:`linearize_dynamics`);
- ``Measurement.linearize(x) -> (h, H, R)``: the predicted measurement, ``dh/dx``
  and the noise covariance, everything an EKF update needs (see
  :func:`linearize_measurement`);
- ``Dynamics.linearized_rollout(x0, u) -> (X, F, G, Q)``: the mean's path under
  a sequence of inputs with ``F``, ``G`` and ``Q`` at every step, what a planner
  over the model needs (see :func:`linearized_rollout`, which returns them as a
  :class:`LinearizedRollout`);
- ``Dynamics.rollout(x0, u) -> X``: that path's states alone under one input
  ``u (K,)``, without the linearisation (a planner's trial plans; see :func:`rollout`).

The extensions return float64 ndarrays (they are on the per-step path, so the
filters do not convert them); :func:`estimators.testing.check_models` checks them
against the plain methods.

``runtime_checkable`` only checks that the attributes exist; the conformance suite
(:mod:`estimators.testing`) checks the shapes on real calls.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, TypeAlias, runtime_checkable

import numpy as np
import numpy.typing as npt

__all__ = [
    "ArrayLike",
    "Dynamics",
    "FloatArray",
    "LinearizedRollout",
    "Measurement",
    "f_and_jacobian",
    "f_and_jacobians",
    "linearize_dynamics",
    "linearize_measurement",
    "linearized_rollout",
    "rollout",
    "rollout_by_steps",
]

FloatArray: TypeAlias = npt.NDArray[np.float64]
"""A float64 numpy array; shapes are given in docstrings."""

ArrayLike: TypeAlias = npt.ArrayLike


@runtime_checkable
class Dynamics(Protocol):
    """Discrete-time stochastic dynamics ``x[k+1] = f(x[k], u[k]) + w``, ``w ~ N(0, Q)``.

    Attributes
    ----------
    state_names : tuple of str
        One name per state, units in the names (e.g. ``("T_C", "CEM_min")``).
    dt_s : float
        Time step in seconds.
    dim : int
        State dimension ``n``.
    """

    state_names: tuple[str, ...]
    dt_s: float

    @property
    def dim(self) -> int:
        """State dimension ``n``."""
        ...

    def f(self, x: FloatArray, u: Any) -> FloatArray:
        """Next state: ``x (..., n)``, ``u (..., m)`` or scalar -> ``(..., n)``."""
        ...

    def jacobian(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray]:
        """Jacobians of ``f``: ``F = df/dx (..., n, n)``, ``G = df/du (..., n, m)``."""
        ...

    def process_noise(self, x: FloatArray, u: Any) -> FloatArray:
        """Process-noise covariance ``Q (..., n, n)`` at ``(x, u)``."""
        ...


@runtime_checkable
class Measurement(Protocol):
    """Measurement model ``y = h(x) + v``, ``v ~ N(0, R(x))``.

    Attributes
    ----------
    output_names : tuple of str
        One name per measured quantity, units in the names (``("CEM_min",)``).
    """

    output_names: tuple[str, ...]

    def h(self, x: FloatArray) -> FloatArray:
        """Predicted measurement: ``x (..., n)`` -> ``(..., p)``."""
        ...

    def jacobian(self, x: FloatArray) -> FloatArray:
        """Jacobian ``H = dh/dx``: ``x (..., n)`` -> ``(..., p, n)``."""
        ...

    def noise(self, x: FloatArray) -> FloatArray:
        """Measurement-noise covariance ``R(x)``: ``x (..., n)`` -> ``(..., p, p)``."""
        ...


def f_and_jacobian(dynamics: Dynamics, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray]:
    """``(f(x, u), df/dx)``, in one model pass when the dynamics offer ``f_and_jacobian``."""
    both = getattr(dynamics, "f_and_jacobian", None)
    if both is not None:
        fx, F, _ = both(x, u)
        return np.asarray(fx, dtype=np.float64), np.asarray(F, dtype=np.float64)
    F, _ = dynamics.jacobian(x, u)
    return np.asarray(dynamics.f(x, u), dtype=np.float64), np.asarray(F, dtype=np.float64)


def f_and_jacobians(dynamics: Dynamics, x: FloatArray, u: Any) -> tuple[Any, Any, Any]:
    """``(f(x, u), df/dx, df/du)``, in one model pass when the dynamics offer
    ``f_and_jacobian`` (the arrays as the model returns them)."""
    both = getattr(dynamics, "f_and_jacobian", None)
    if both is not None:
        return both(x, u)  # type: ignore[no-any-return]
    F, G = dynamics.jacobian(x, u)
    return dynamics.f(x, u), F, G


def linearize_dynamics(
    dynamics: Dynamics, x: FloatArray, u: Any
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(f(x, u), df/dx, Q(x, u))``, in one model call when the dynamics offer ``linearize``."""
    lin = getattr(dynamics, "linearize", None)
    if lin is not None:
        return lin(x, u)  # type: ignore[no-any-return]
    fx, F = f_and_jacobian(dynamics, x, u)
    return fx, F, np.asarray(dynamics.process_noise(x, u), dtype=np.float64)


def process_noise_diagonal(dynamics: Dynamics, x: FloatArray, u: Any) -> FloatArray | None:
    """The diagonal ``(..., n)`` of ``Q(x, u)`` when the dynamics offer
    ``process_noise_diagonal`` and their ``Q`` is diagonal (it returns None otherwise);
    None for dynamics without it. A particle filter draws its process noise from it
    without building ``N`` matrices."""
    diag = getattr(dynamics, "process_noise_diagonal", None)
    if diag is None:
        return None
    out = diag(x, u)
    return None if out is None else np.asarray(out, dtype=np.float64)


def linearize_measurement(
    measurement: Measurement, x: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(h(x), dh/dx, R(x))``, in one call when the measurement offers ``linearize``."""
    lin = getattr(measurement, "linearize", None)
    if lin is not None:
        return lin(x)  # type: ignore[no-any-return]
    return (
        np.asarray(measurement.h(x), dtype=np.float64),
        np.asarray(measurement.jacobian(x), dtype=np.float64),
        np.asarray(measurement.noise(x), dtype=np.float64),
    )


class LinearizedRollout(NamedTuple):
    """The mean's path under a sequence of ``K`` inputs and the model linearised along it.

    Attributes
    ----------
    X : (K + 1, n)
        The start, then the state after each step.
    F, G, Q : (K, n, n), (K, n, m), (K, n, n)
        ``df/dx``, ``df/du`` and the process noise at ``(X[k], u[k])``.
    """

    X: FloatArray
    F: FloatArray
    G: FloatArray
    Q: FloatArray


def linearized_rollout(dynamics: Dynamics, x0: FloatArray, u: Any) -> LinearizedRollout:
    """The path from ``x0 (n,)`` under ``u (K,)`` or ``(K, m)``, linearised at every step.

    In one compiled call when the dynamics offer ``linearized_rollout(x0, u) ->
    (X, F, G, Q)`` (the learned models and their wrappers do), else step by step
    (:func:`rollout_by_steps`).
    """
    own = getattr(dynamics, "linearized_rollout", None)
    if own is not None:
        return LinearizedRollout(*own(x0, u))
    return rollout_by_steps(dynamics, x0, u)


def rollout_by_steps(dynamics: Dynamics, x0: FloatArray, u: Any) -> LinearizedRollout:
    """:func:`linearized_rollout` from the model's one-step methods, one step at a time
    (each input given to the model as an array ``(m,)``, as the estimators do)."""
    x = np.array(x0, dtype=np.float64)
    U = np.asarray(u, dtype=np.float64)
    if U.ndim == 1:
        U = U[:, None]
    K, m = U.shape
    n = x.size
    X = np.empty((K + 1, n))
    X[0] = x
    F = np.empty((K, n, n))
    G = np.empty((K, n, m))
    Q = np.empty((K, n, n))
    for k in range(K):
        fx, F[k], G[k] = f_and_jacobians(dynamics, X[k], U[k])
        Q[k] = dynamics.process_noise(X[k], U[k])
        X[k + 1] = fx
    return LinearizedRollout(X, F, G, Q)


def rollout(dynamics: Dynamics, x0: FloatArray, u: Any) -> FloatArray:
    """The states ``X (K + 1, n)`` from ``x0 (n,)`` under ``u (K,)`` or ``(K, m)``: the
    start, then the state after each step (the ``X`` of :func:`linearized_rollout`).

    In one compiled call when the dynamics offer ``rollout(x0, u) -> X`` (the learned
    models and their wrappers do; one input, given to it as ``(K,)``), else step by
    step with ``f``.
    """
    U = np.asarray(u, dtype=np.float64)
    own = getattr(dynamics, "rollout", None)
    if own is not None and (U.ndim == 1 or (U.ndim == 2 and U.shape[1] == 1)):
        return np.asarray(own(x0, U.reshape(-1)), dtype=np.float64)
    x = np.array(x0, dtype=np.float64)
    if U.ndim == 1:
        U = U[:, None]
    X = np.empty((U.shape[0] + 1, x.size))
    X[0] = x
    for k in range(U.shape[0]):
        X[k + 1] = dynamics.f(X[k], U[k])
    return X
