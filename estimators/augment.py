"""A ``Dynamics`` with constant parameter states appended: joint state-parameter estimation.

An uncertain constant that only the measurement sees (a sensor's gain, say)
becomes a state that ``f`` leaves unchanged, with a small random walk in ``Q``
so that a filter never becomes certain of it for good. Every estimator then
estimates it jointly with the rest, with no estimator-specific code: the states
are named in the ``parameters`` group of the layout, after the base model's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimators.errors import EstimatorConfigError
from estimators.interfaces import (
    FloatArray,
    f_and_jacobians,
    linearize_dynamics,
    linearized_rollout,
    process_noise_diagonal,
    rollout,
)
from estimators.layout import StateLayout

__all__ = ["ConstantStates"]


class ConstantStates:
    """``base`` with the constant states ``names`` appended.

    ``x = [x_base, theta]``: ``f(x, u) = [f_base(x_base, u), theta]`` and
    ``Q = blockdiag(Q_base, walk_std^2 I)``.

    Parameters
    ----------
    base
        The model; its states come first, unchanged.
    names
        Names of the appended states (in the ``parameters`` group).
    walk_std
        Standard deviation of each appended state's random walk per step (>= 0).
    """

    def __init__(self, base: Any, names: tuple[str, ...], walk_std: float = 0.0) -> None:
        if not names:
            raise EstimatorConfigError("ConstantStates needs at least one state name")
        walk = float(walk_std)
        if not np.isfinite(walk) or walk < 0:
            raise EstimatorConfigError(f"walk_std must be finite and >= 0, got {walk_std!r}")
        self.layout = StateLayout.of(base).with_parameters(names)
        self.state_groups = dict(self.layout.groups)
        self.state_names = self.layout.names
        self.dt_s = getattr(base, "dt_s", None)
        self.walk_std = walk
        self._base = base
        self._n = int(base.dim)
        self._m = len(names)
        # The appended states' blocks of F and Q (set by slicing: no index arrays per call)
        self._identity = np.eye(self._m)
        self._walk = walk**2 * np.eye(self._m)

    @property
    def base(self) -> Any:
        """The model the states are appended to."""
        return self._base

    @property
    def dim(self) -> int:
        """State dimension: the base's plus the appended states."""
        return self._n + self._m

    def f(self, x: FloatArray, u: Any) -> FloatArray:
        """Next state: the base model's, the appended states unchanged (batches too)."""
        x = np.asarray(x, dtype=float)
        return np.concatenate([self._base.f(x[..., : self._n], u), x[..., self._n :]], axis=-1)

    def jacobian(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray]:
        """``F`` with an identity block for the appended states, and ``G`` with zero rows."""
        x = np.asarray(x, dtype=float)
        F_b, G_b = self._base.jacobian(x[..., : self._n], u)
        return self._block(F_b), self._pad_rows(G_b)

    def f_and_jacobian(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F`` and ``G`` in one pass of the base model, when it has one."""
        x = np.asarray(x, dtype=float)
        fx, F_b, G_b = f_and_jacobians(self._base, x[..., : self._n], u)
        return self._with_constants(fx, x), self._block(F_b), self._pad_rows(G_b)

    def linearize(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F`` and ``Q`` in one pass (see ``Dynamics.linearize``)."""
        x = np.asarray(x, dtype=float)
        fx, F, Q = linearize_dynamics(self._base, x[..., : self._n], u)
        return self._with_constants(fx, x), self._block(F), self._noise_block(np.asarray(Q))

    def linearized_rollout(
        self, x0: FloatArray, u: Any
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The base's path (its own compiled one, when it has it) with the constants
        appended (see :func:`estimators.interfaces.linearized_rollout`)."""
        x0 = np.asarray(x0, dtype=float)
        X_b, F_b, G_b, Q_b = linearized_rollout(self._base, x0[: self._n], u)
        X = np.empty((X_b.shape[0], self.dim))
        X[:, : self._n] = X_b
        X[:, self._n :] = x0[self._n :]
        return X, self._block(F_b), self._pad_rows(G_b), self._noise_block(np.asarray(Q_b))

    def rollout(self, x0: FloatArray, u: Any) -> FloatArray:
        """The base's path (see :func:`estimators.interfaces.rollout`) with the constants
        appended."""
        x0 = np.asarray(x0, dtype=float)
        X_b = rollout(self._base, x0[: self._n], u)
        X = np.empty((X_b.shape[0], self.dim))
        X[:, : self._n] = X_b
        X[:, self._n :] = x0[self._n :]
        return X

    def process_noise(self, x: FloatArray, u: Any) -> FloatArray:
        """``blockdiag(Q_base, walk_std^2 I)`` (batches too)."""
        x = np.asarray(x, dtype=float)
        return self._noise_block(np.asarray(self._base.process_noise(x[..., : self._n], u)))

    def process_noise_diagonal(self, x: FloatArray, u: Any) -> FloatArray | None:
        """The diagonal of :meth:`process_noise` when the base's ``Q`` is diagonal, else
        None (see :func:`estimators.interfaces.process_noise_diagonal`)."""
        x = np.asarray(x, dtype=float)
        diag_b = process_noise_diagonal(self._base, x[..., : self._n], u)
        if diag_b is None:
            return None
        out = np.empty(x.shape)
        out[..., : self._n] = diag_b
        out[..., self._n :] = np.diagonal(self._walk)
        return out

    def _with_constants(self, fx_b: FloatArray, x: FloatArray) -> FloatArray:
        """The base's next state with the appended states of ``x`` after it, unchanged."""
        out = np.empty(x.shape)
        out[..., : self._n] = fx_b
        out[..., self._n :] = x[..., self._n :]
        return out

    def _block(self, F_b: FloatArray) -> FloatArray:
        F_b = np.asarray(F_b, dtype=float)
        F = np.zeros((*F_b.shape[:-2], self.dim, self.dim))
        F[..., : self._n, : self._n] = F_b
        F[..., self._n :, self._n :] = self._identity
        return F

    def _pad_rows(self, G_b: FloatArray) -> FloatArray:
        G_b = np.asarray(G_b, dtype=float)
        G = np.zeros((*G_b.shape[:-2], self.dim, G_b.shape[-1]))
        G[..., : self._n, :] = G_b
        return G

    def _noise_block(self, Q_b: FloatArray) -> FloatArray:
        Q = np.zeros((*Q_b.shape[:-2], self.dim, self.dim))
        Q[..., : self._n, : self._n] = Q_b
        Q[..., self._n :, self._n :] = self._walk
        return Q
