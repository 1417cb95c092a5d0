"""Linear-Gaussian reference models (for tests, examples and users).

``LinearDynamics``: ``x[k+1] = A x[k] + B u[k] + c + w``, ``w ~ N(0, Q)``.
``LinearMeasurement``: ``y = H x + v``, ``v ~ N(0, R)``.

On these models every Gaussian filter must reproduce the exact Kalman filter, which
is what :mod:`estimators.testing` checks.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from estimators.errors import EstimatorConfigError
from estimators.interfaces import ArrayLike, FloatArray

__all__ = ["LinearDynamics", "LinearMeasurement", "as_input"]


def _matrix(a: ArrayLike, name: str, shape: tuple[int, ...] | None = None) -> FloatArray:
    arr = np.array(a, dtype=np.float64, copy=True)
    if arr.ndim != 2 or (shape is not None and arr.shape != shape):
        raise EstimatorConfigError(f"{name} must be a matrix of shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise EstimatorConfigError(f"{name} contains NaN or inf")
    arr.setflags(write=False)
    return arr


def as_input(u: Any, m: int) -> FloatArray:
    """Bring an input to shape ``(..., m)``; for ``m == 1`` also accept ``(...,)``.

    A trailing axis of length ``m`` is kept as the input axis; otherwise, when
    ``m == 1``, every element is one scalar input.
    """
    ua = np.asarray(u, dtype=np.float64)
    if m == 1 and (ua.ndim == 0 or ua.shape[-1] != 1):
        return ua[..., None]
    if ua.ndim == 0 or ua.shape[-1] != m:
        raise EstimatorConfigError(f"input must have trailing dimension {m}, got {ua.shape}")
    return ua


class LinearDynamics:
    """Linear dynamics ``x[k+1] = A x[k] + B u[k] + c`` with noise covariance ``Q``.

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    Q : array_like, shape (n, n)
        Symmetric PSD process-noise covariance.
    c : array_like, shape (n,), optional
        Constant offset (zero by default).
    dt_s : float
        Time step in seconds.
    state_names : sequence of str, optional
        Default ``("x0", "x1", ...)``.

    Examples
    --------
    >>> dyn = LinearDynamics([[0.9]], [[0.1]], [[0.01]])
    >>> dyn.f(np.array([1.0]), 2.0)
    array([1.1])
    """

    def __init__(
        self,
        A: ArrayLike,
        B: ArrayLike,
        Q: ArrayLike,
        c: ArrayLike | None = None,
        *,
        dt_s: float = 1.0,
        state_names: Sequence[str] | None = None,
    ) -> None:
        self.A = _matrix(A, "A")
        n = self.A.shape[0]
        if self.A.shape != (n, n):
            raise EstimatorConfigError(f"A must be square, got {self.A.shape}")
        self.B = _matrix(B, "B")
        if self.B.shape[0] != n:
            raise EstimatorConfigError(f"B must have {n} rows, got {self.B.shape}")
        self.Q = _matrix(Q, "Q", (n, n))
        c_arr = np.zeros(n) if c is None else np.array(c, dtype=np.float64).reshape(n)
        c_arr.setflags(write=False)
        self.c = c_arr
        self.dt_s = float(dt_s)
        names = tuple(state_names) if state_names is not None else tuple(f"x{i}" for i in range(n))
        if len(names) != n:
            raise EstimatorConfigError(f"need {n} state names, got {len(names)}")
        self.state_names = names

    @property
    def dim(self) -> int:
        """State dimension ``n``."""
        return int(self.A.shape[0])

    @property
    def input_dim(self) -> int:
        """Input dimension ``m``."""
        return int(self.B.shape[1])

    def f(self, x: FloatArray, u: Any) -> FloatArray:
        """``A x + B u + c`` over leading batch axes."""
        ua = as_input(u, self.input_dim)
        return np.asarray(x) @ self.A.T + ua @ self.B.T + self.c

    def jacobian(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray]:
        """``(A, B)`` broadcast to the batch shape of ``x`` and ``u``."""
        ua = as_input(u, self.input_dim)
        if ua.ndim == 1 and np.ndim(x) == 1:
            return self.A, self.B  # read-only arrays
        batch = np.broadcast_shapes(np.shape(x)[:-1], ua.shape[:-1])
        n, m = self.B.shape
        return np.broadcast_to(self.A, (*batch, n, n)), np.broadcast_to(self.B, (*batch, n, m))

    def process_noise(self, x: FloatArray, u: Any) -> FloatArray:
        """``Q`` broadcast to the batch shape of ``x``."""
        if np.ndim(x) == 1:
            return self.Q
        n = self.dim
        return np.broadcast_to(self.Q, (*np.shape(x)[:-1], n, n))


class LinearMeasurement:
    """Linear measurement ``y = H x`` with noise covariance ``R``.

    Parameters
    ----------
    H : array_like, shape (p, n)
    R : array_like, shape (p, p)
        Symmetric positive-definite measurement-noise covariance.
    output_names : sequence of str, optional
        Default ``("y0", "y1", ...)``.
    """

    def __init__(
        self, H: ArrayLike, R: ArrayLike, *, output_names: Sequence[str] | None = None
    ) -> None:
        self.H = _matrix(H, "H")
        p = self.H.shape[0]
        self.R = _matrix(R, "R", (p, p))
        names = (
            tuple(output_names) if output_names is not None else tuple(f"y{i}" for i in range(p))
        )
        if len(names) != p:
            raise EstimatorConfigError(f"need {p} output names, got {len(names)}")
        self.output_names = names

    def h(self, x: FloatArray) -> FloatArray:
        """``H x`` over leading batch axes."""
        return np.asarray(x) @ self.H.T

    def jacobian(self, x: FloatArray) -> FloatArray:
        """``H`` broadcast to the batch shape of ``x``."""
        if np.ndim(x) == 1:
            return self.H
        return np.broadcast_to(self.H, (*np.shape(x)[:-1], *self.H.shape))

    def noise(self, x: FloatArray) -> FloatArray:
        """``R`` broadcast to the batch shape of ``x``."""
        if np.ndim(x) == 1:
            return self.R
        return np.broadcast_to(self.R, (*np.shape(x)[:-1], *self.R.shape))
