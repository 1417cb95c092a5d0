"""Compiled (numba) Kalman kernels: the per-step path of the Gaussian filters.

A predict or a scalar update of a small belief costs a few hundred flops, far less
than the dozen numpy calls (and their temporaries) that :mod:`estimators.kalman`
spends on it. These kernels do the same arithmetic in one call each, with the same
formulas: ``F P F^T + Q`` symmetrised, and the Joseph-form update. Each also tries
a Cholesky factorisation of its result and reports whether it succeeded, so the
caller runs :func:`estimators.kalman.psd_repair` (an eigen-solve) only when the
matrix is not positive definite.

Also here: a whole EKF step in one call (:func:`predict_condition_scalar`), the same
kernels over batches of beliefs, serial and on numba's threads (for
:class:`estimators.BatchEKF`; :func:`parallel_safe` says when the threaded ones may be
used), and the particle filter's diagonal process-noise draws (:func:`diagonal_noise`).
"""

from __future__ import annotations

import functools

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "PARALLEL_MIN_BATCH",
    "condition_scalar",
    "condition_scalar_batch",
    "condition_scalar_batch_parallel",
    "diagonal_noise",
    "joseph_batch",
    "parallel_safe",
    "predict_condition_scalar",
    "predict_cov",
    "predict_cov_batch",
    "predict_cov_batch_parallel",
    "predict_variance_along",
]

FloatArray = NDArray[np.float64]

#: Batches from this many beliefs on may run on several threads (:func:`parallel_safe`).
PARALLEL_MIN_BATCH = 256

#: Beliefs per task of the parallel batch kernels (scratch is allocated per task).
_TASK = 64


@numba.njit(cache=True, inline="always", error_model="numpy")
def _is_pd(A: FloatArray, L: FloatArray) -> bool:
    """Whether the symmetric ``A`` has a Cholesky factor (is positive definite).

    ``L (n, n)`` is scratch; only its lower triangle is written and read.
    """
    n = A.shape[0]
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    return True


@numba.njit(cache=True, inline="always", error_model="numpy")
def _add_sandwich_sym(M: FloatArray, P: FloatArray, out: FloatArray, MP: FloatArray) -> None:
    """``out += M P M^T``, then ``out = (out + out^T) / 2`` (``MP (n, n)``: scratch)."""
    n = P.shape[0]
    MP[:, :] = 0.0
    for i in range(n):
        for k in range(n):
            a = M[i, k]
            for j in range(n):
                MP[i, j] += a * P[k, j]
    for i in range(n):
        for j in range(n):
            s = out[i, j]
            for k in range(n):
                s += MP[i, k] * M[j, k]
            out[i, j] = s
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (out[i, j] + out[j, i])
            out[i, j] = s
            out[j, i] = s


@numba.njit(cache=True, inline="always", error_model="numpy")
def _predict_cov_into(
    F: FloatArray, P: FloatArray, Q: FloatArray, out: FloatArray, FP: FloatArray
) -> bool:
    """``out = sym(F P F^T + Q)``; returns whether it is positive definite (``FP``: scratch)."""
    out[:, :] = Q
    _add_sandwich_sym(F, P, out, FP)
    return _is_pd(out, FP)


@numba.njit(cache=True, inline="always", error_model="numpy")
def _joseph_into(
    P: FloatArray,
    K: FloatArray,
    H: FloatArray,
    R: FloatArray,
    out: FloatArray,
    A: FloatArray,
    AP: FloatArray,
    KR: FloatArray,
) -> None:
    """``out = sym((I - K H) P (I - K H)^T + K R K^T)``: the Joseph update, the only one.

    ``P (n, n)``, ``K (n, p)``, ``H (p, n)``, ``R (p, p)``; ``A``, ``AP (n, n)`` and
    ``KR (n, p)`` are scratch. The explicit ``(I - K H) P (I - K H)^T`` keeps the
    Joseph form's PSD guarantee under round-off (the expanded ``P - K H P - ...``
    does not).
    """
    n, p = K.shape
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(p):
                s += K[i, k] * H[k, j]
            A[i, j] = (1.0 if i == j else 0.0) - s
    for i in range(n):
        for j in range(p):
            s = 0.0
            for k in range(p):
                s += K[i, k] * R[k, j]
            KR[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(p):
                s += KR[i, k] * K[j, k]
            out[i, j] = s
    _add_sandwich_sym(A, P, out, AP)


@numba.njit(cache=True, inline="always")
def _scalar_scratch(n: int) -> tuple[FloatArray, ...]:
    """Scratch of :func:`_condition_scalar_into`: ``K (n, 1)``, ``H (1, n)``, ``R (1, 1)``,
    ``KR (n, 1)``, ``A``, ``AP (n, n)``."""
    return (
        np.empty((n, 1)),
        np.empty((1, n)),
        np.empty((1, 1)),
        np.empty((n, 1)),
        np.empty((n, n)),
        np.empty((n, n)),
    )


@numba.njit(cache=True, inline="always", error_model="numpy")
def _condition_scalar_into(
    x: FloatArray,
    P: FloatArray,
    e: float,
    h: FloatArray,
    r: float,
    x_new: FloatArray,
    P_new: FloatArray,
    scratch: tuple[FloatArray, ...],
) -> tuple[float, bool]:
    """The scalar update into ``x_new``, ``P_new`` (``scratch``: from :func:`_scalar_scratch`).

    Returns ``(S, pd)``."""
    K, H, R, KR, A, AP = scratch
    n = x.shape[0]
    for j in range(n):
        H[0, j] = h[j]
    R[0, 0] = r
    for j in range(n):  # K <- (h P)^T
        K[j, 0] = 0.0
    for k in range(n):
        a = h[k]
        for j in range(n):
            K[j, 0] += a * P[k, j]
    s = r
    for j in range(n):
        s += K[j, 0] * h[j]
    if not s > 0.0:
        return s, False
    for i in range(n):
        K[i, 0] = K[i, 0] / s
    for i in range(n):
        x_new[i] = x[i] + K[i, 0] * e
    _joseph_into(P, K, H, R, P_new, A, AP, KR)
    return s, _is_pd(P_new, AP)


@numba.njit(cache=True, error_model="numpy")
def predict_cov(F: FloatArray, P: FloatArray, Q: FloatArray) -> tuple[FloatArray, bool]:
    """``(F P F^T + Q)`` symmetrised, and whether it is positive definite.

    Parameters
    ----------
    F, P, Q : ndarray, shape (n, n)

    Returns
    -------
    P_new : ndarray, shape (n, n)
    pd : bool
    """
    out = np.empty(P.shape)
    pd = _predict_cov_into(F, P, Q, out, np.empty(P.shape))
    return out, pd


@numba.njit(cache=True, error_model="numpy")
def predict_variance_along(P0: FloatArray, F: FloatArray, Q: FloatArray, i: int) -> FloatArray:
    """The variance of state ``i`` after each of ``K`` predicts from ``P0 (n, n)``.

    ``P_{k+1} = sym(F_k P_k F_k^T + Q_k)`` with ``F, Q (K, n, n)`` (a path's
    linearisation, :func:`estimators.interfaces.linearized_rollout`): how a planner
    sees the belief spread along a plan. Returns ``(K,)``.
    """
    K, n = F.shape[0], F.shape[1]
    P = P0.copy()
    nxt = np.empty((n, n))
    FP = np.empty((n, n))
    out = np.empty(K)
    for k in range(K):
        nxt[:, :] = Q[k]
        _add_sandwich_sym(F[k], P, nxt, FP)
        P, nxt = nxt, P
        out[k] = P[i, i]
    return out


@numba.njit(cache=True, error_model="numpy")
def predict_cov_batch(
    F: FloatArray, P: FloatArray, Q: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """:func:`predict_cov` for ``(B, n, n)`` stacks; ``pd`` has shape (B,)."""
    out = np.empty(P.shape)
    pd = np.empty(P.shape[0], dtype=np.bool_)
    FP = np.empty(P.shape[1:])
    for b in range(P.shape[0]):
        pd[b] = _predict_cov_into(F[b], P[b], Q[b], out[b], FP)
    return out, pd


@numba.njit(cache=True, error_model="numpy")
def condition_scalar(
    x: FloatArray, P: FloatArray, e: float, h: FloatArray, r: float
) -> tuple[FloatArray, FloatArray, float, bool]:
    """Condition ``N(x, P)`` on one scalar measurement with innovation ``e``.

    ``S = h P h^T + r``, ``K = P h^T / S``, ``x' = x + K e`` and the Joseph form
    ``(I - K h) P (I - K h)^T + r K K^T``, symmetrised.

    Parameters
    ----------
    x : ndarray, shape (n,)
    P : ndarray, shape (n, n)
    e : float
        Innovation ``y - h(x)``.
    h : ndarray, shape (n,)
        Measurement Jacobian (the one row of ``H``).
    r : float
        Measurement variance.

    Returns
    -------
    x_new, P_new, S, pd
        Posterior mean and covariance, the innovation variance (when it is not
        positive nothing else is meaningful and the caller raises), and whether
        ``P_new`` is positive definite.
    """
    n = x.shape[0]
    x_new = np.empty(n)
    P_new = np.empty(P.shape)
    s, pd = _condition_scalar_into(x, P, e, h, r, x_new, P_new, _scalar_scratch(n))
    return x_new, P_new, s, pd


@numba.njit(cache=True, error_model="numpy")
def condition_scalar_batch(
    x: FloatArray, P: FloatArray, e: FloatArray, h: FloatArray, r: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """:func:`condition_scalar` for ``B`` beliefs: ``x (B, n)``, ``P (B, n, n)``,
    ``e (B,)``, ``h (B, n)``, ``r (B,)``; ``S`` and ``pd`` have shape (B,)."""
    B = x.shape[0]
    x_new = np.empty(x.shape)
    P_new = np.empty(P.shape)
    S = np.empty(B)
    pd = np.empty(B, dtype=np.bool_)
    scratch = _scalar_scratch(x.shape[1])
    for b in range(B):
        S[b], pd[b] = _condition_scalar_into(
            x[b], P[b], e[b], h[b], r[b], x_new[b], P_new[b], scratch
        )
    return x_new, P_new, S, pd


@numba.njit(cache=True, error_model="numpy")
def joseph_batch(P: FloatArray, K: FloatArray, H: FloatArray, R: FloatArray) -> FloatArray:
    """The Joseph update ``sym((I - K H) P (I - K H)^T + K R K^T)`` of ``B`` beliefs.

    ``P (B, n, n)``, ``K (B, n, p)``, ``H (B, p, n)``, ``R (B, p, p)``; returns
    ``(B, n, n)``. The same kernel as every update here (one belief: ``B = 1``).
    """
    B, n, p = K.shape
    out = np.empty(P.shape)
    A, AP, KR = np.empty((n, n)), np.empty((n, n)), np.empty((n, p))
    for b in range(B):
        _joseph_into(P[b], K[b], H[b], R[b], out[b], A, AP, KR)
    return out


@numba.njit(cache=True, error_model="numpy")
def predict_condition_scalar(
    x_pred: FloatArray,
    P: FloatArray,
    F: FloatArray,
    Q: FloatArray,
    e: float,
    h: FloatArray,
    r: float,
) -> tuple[FloatArray, FloatArray, float, int]:
    """A whole EKF step in one call: :func:`predict_cov`, then :func:`condition_scalar`.

    The same arithmetic as the two calls, in the same order (bit for bit).

    Parameters
    ----------
    x_pred : ndarray, shape (n,)
        The predicted mean ``f(x, u)``.
    P, F, Q : ndarray, shape (n, n)
        The current covariance, ``df/dx`` and the process noise.
    e, h, r
        As for :func:`condition_scalar`, at ``x_pred``.

    Returns
    -------
    x_new, P_new, S, status
        ``status`` 0: done, ``P_new`` positive definite; 1: done, ``P_new`` not
        positive definite; 2: the predicted covariance is not positive definite,
        nothing else was computed (the caller repairs it and updates separately);
        3: ``S`` is not positive.
    """
    n = x_pred.shape[0]
    P_pred = np.empty(P.shape)
    scratch = _scalar_scratch(n)
    if not _predict_cov_into(F, P, Q, P_pred, scratch[4]):
        return x_pred, P_pred, np.nan, 2
    x_new = np.empty(n)
    P_new = np.empty(P.shape)
    s, pd = _condition_scalar_into(x_pred, P_pred, e, h, r, x_new, P_new, scratch)
    if not s > 0.0:
        return x_new, P_new, s, 3
    return x_new, P_new, s, 0 if pd else 1


@numba.njit(cache=True, parallel=True, error_model="numpy")
def predict_cov_batch_parallel(
    F: FloatArray, P: FloatArray, Q: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """:func:`predict_cov_batch` spread over numba's threads (the same results, bit for bit)."""
    B = P.shape[0]
    out = np.empty(P.shape)
    pd = np.empty(B, dtype=np.bool_)
    for t in numba.prange((B + _TASK - 1) // _TASK):
        FP = np.empty(P.shape[1:])
        for b in range(t * _TASK, min(B, (t + 1) * _TASK)):
            pd[b] = _predict_cov_into(F[b], P[b], Q[b], out[b], FP)
    return out, pd


@numba.njit(cache=True, parallel=True, error_model="numpy")
def condition_scalar_batch_parallel(
    x: FloatArray, P: FloatArray, e: FloatArray, h: FloatArray, r: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """:func:`condition_scalar_batch` spread over numba's threads (bit for bit the same)."""
    B, n = x.shape
    x_new = np.empty(x.shape)
    P_new = np.empty(P.shape)
    S = np.empty(B)
    pd = np.empty(B, dtype=np.bool_)
    for t in numba.prange((B + _TASK - 1) // _TASK):
        scratch = _scalar_scratch(n)
        for b in range(t * _TASK, min(B, (t + 1) * _TASK)):
            S[b], pd[b] = _condition_scalar_into(
                x[b], P[b], e[b], h[b], r[b], x_new[b], P_new[b], scratch
            )
    return x_new, P_new, S, pd


@numba.njit(cache=True, parallel=True)
def _start_threads(a: FloatArray) -> float:
    s = 0.0
    for i in numba.prange(a.shape[0]):
        s += a[i]
    return s


@functools.cache
def parallel_safe() -> bool:
    """Whether numba's threading layer may be entered from several Python threads at once.

    The parallel kernels are used only then: the fallback layer (``workqueue``, used
    where neither OpenMP nor TBB is available) aborts the process on concurrent
    use, while the ``omp`` and ``tbb`` layers are thread-safe. The layer is known
    once a parallel kernel has run, so the first call runs a trivial one.
    """
    _start_threads(np.zeros(2))
    return str(numba.threading_layer()) != "workqueue"


@numba.njit(cache=True, error_model="numpy")
def diagonal_noise(M: FloatArray, z: FloatArray) -> tuple[FloatArray, bool]:
    """``z_i * sqrt(diag(M_i))`` for ``M (N, n, n)``, ``z (N, n)``, in one pass over ``M``.

    Returns ``(draws, True)`` when every ``M_i`` is diagonal with a positive
    diagonal (then ``sqrt(diag)`` is the Cholesky factor, and the draws are those of
    the Cholesky route, bit for bit); otherwise ``(partial, False)`` and the caller
    factorises.
    """
    N, n = z.shape
    out = np.empty((N, n))
    for i in range(N):
        for r in range(n):
            for c in range(n):
                if c != r and M[i, r, c] != 0.0:
                    return out, False
            d = M[i, r, r]
            if not d > 0.0:
                return out, False
            out[i, r] = z[i, r] * np.sqrt(d)
    return out, True
