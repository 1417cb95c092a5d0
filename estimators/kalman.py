"""Kalman kernels shared by the Gaussian filters.

Every function works on a single belief (``x (n,)``, ``P (n, n)``) or on a batch of
independent beliefs (``x (B, n)``, ``P (B, n, n)``); all matrix products act on the
last two axes. All are pure but :func:`repaired`, which repairs a kernel's fresh
output in place. :func:`predict_repaired` and :func:`update_repaired` are the EKF's
predict and update, for :class:`estimators.ExtendedKalmanFilter` (one belief) and
:class:`estimators.BatchEKF` (a batch) alike. Symbols follow the usual notation,
mapped to words here:

``x`` state mean, ``P`` state covariance, ``F`` state Jacobian of the dynamics,
``Q`` process-noise covariance, ``H`` measurement Jacobian, ``R`` measurement-noise
covariance, ``S = H P H^T + R`` innovation covariance, ``K`` Kalman gain.

No matrix is ever inverted: gains come from Cholesky solves, and the posterior
covariance uses the Joseph form, which stays symmetric PSD for any gain (one
implementation, :func:`estimators.compiled.joseph_batch`'s kernel).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpotrf as _dpotrf

from estimators.compiled import (
    PARALLEL_MIN_BATCH,
    condition_scalar,
    condition_scalar_batch,
    condition_scalar_batch_parallel,
    joseph_batch,
    parallel_safe,
    predict_cov,
    predict_cov_batch,
    predict_cov_batch_parallel,
)
from estimators.errors import EstimatorError
from estimators.interfaces import FloatArray
from estimators.numeric import F64, PSD_RTOL, TINY

__all__ = [
    "INDEFINITE_S",
    "Conditioned",
    "chol_solve",
    "condition_on",
    "identity",
    "joseph_update",
    "kernel_operands",
    "nis",
    "parallel_batch",
    "predict_moments",
    "predict_repaired",
    "psd_repair",
    "repaired",
    "symmetrize",
    "update_repaired",
]


#: The error of an update whose innovation covariance ``S`` is not positive definite.
INDEFINITE_S = "innovation covariance is not positive definite"


def _T(A: FloatArray) -> FloatArray:
    return A.T if A.ndim == 2 else np.swapaxes(A, -1, -2)


def symmetrize(P: FloatArray) -> FloatArray:
    """Return ``(P + P^T) / 2`` (over the last two axes)."""
    S = P + _T(P)
    if S.dtype == np.float64:
        S *= 0.5  # in place: the same rounding as 0.5 * S, one temporary fewer
        return S
    return 0.5 * S


def chol_solve(S: FloatArray, B: FloatArray) -> FloatArray:
    """Solve ``S X = B`` for symmetric positive-definite ``S`` by Cholesky.

    Parameters
    ----------
    S : ndarray, shape (..., p, p)
    B : ndarray, shape (..., p, k)

    Returns
    -------
    ndarray, shape (..., p, k)

    Raises
    ------
    EstimatorError
        If ``S`` is not positive definite.
    """
    if S.shape[-1] == 1:
        # Cholesky of a 1x1 matrix is its square root; the solve is a division.
        if S.ndim == 2:
            s0 = float(S[0, 0])
            if not s0 > 0.0:
                raise EstimatorError(INDEFINITE_S)
            return B / s0
        s = S[..., :1, :1]
        if not np.all(s > 0.0):
            raise EstimatorError(INDEFINITE_S)
        return B / s
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise EstimatorError(INDEFINITE_S) from None
    Z = np.linalg.solve(L, B)  # forward substitution, L Z = B
    return np.linalg.solve(_T(L), Z)  # back substitution, L^T X = Z


def nis(innovation: FloatArray, S: FloatArray) -> FloatArray | float:
    """Normalised innovation squared ``e^T S^-1 e`` (shape ``(...)``)."""
    e = innovation[..., :, None]
    out = (_T(e) @ chol_solve(S, e))[..., 0, 0]
    return float(out) if np.ndim(out) == 0 else out


def predict_moments(
    f_x: FloatArray, P: FloatArray, F: FloatArray, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Linearised moment prediction: ``x' = f(x)``, ``P' = F P F^T + Q`` (symmetrised).

    Parameters
    ----------
    f_x : ndarray, shape (..., n)
        The dynamics evaluated at the current mean.
    P, F, Q : ndarray, shape (..., n, n)
    """
    # ndarray.dot on one belief: the same BLAS product as @, with less call overhead
    P_new = F.dot(P).dot(F.T) + Q if P.ndim == 2 else F @ P @ _T(F) + Q
    return np.array(f_x, dtype=np.float64), symmetrize(P_new)


def kernel_operands(F: FloatArray, P: FloatArray, Q: FloatArray) -> bool:
    """Whether ``F`` and ``Q`` suit the compiled predict kernels with a filter's ``P``.

    ``P`` is the filter's own float64 covariance, ``(n, n)`` or a batch ``(B, n, n)``;
    ``F`` and ``Q`` from the model must be float64 of its shape (the kernels do not
    check bounds).
    """
    return (
        (P.ndim == 2 or P.ndim == 3)
        and F.dtype == F64
        and Q.dtype == F64
        and F.shape == P.shape == Q.shape
    )


def parallel_batch(batch: int) -> bool:
    """Whether a batch of this many beliefs runs on numba's threads (same results either way)."""
    return batch >= PARALLEL_MIN_BATCH and numba.get_num_threads() > 1 and parallel_safe()


def repaired(P: FloatArray, pd: bool | NDArray[np.bool_]) -> tuple[FloatArray, int]:
    """``P`` (symmetric) after :func:`psd_repair` where a kernel found it not positive definite.

    ``pd`` is the kernel's flag: a bool for one belief, shape (B,) for a batch
    ``P (B, n, n)`` (repaired in place, only the matrices that need it).
    """
    if P.ndim == 2:
        return (P, 0) if pd else psd_repair(P, symmetric=True)
    if pd.all():  # type: ignore[union-attr]
        return P, 0
    bad = np.flatnonzero(~pd)
    P[bad], count = psd_repair(P[bad], symmetric=True)
    return P, count


def predict_repaired(
    f_x: FloatArray, P: FloatArray, F: FloatArray, Q: FloatArray
) -> tuple[FloatArray, FloatArray, int]:
    """:func:`predict_moments` followed by :func:`psd_repair`: the EKF's predict.

    One belief (``P (n, n)``) or a batch (``P (B, n, n)``; :class:`estimators.BatchEKF`).
    With float64 matrices of ``P``'s shape it runs as one compiled call
    (:func:`estimators.compiled.predict_cov`, or its batch form) and the
    eigen-solve of the repair only where the result is not positive definite.

    Returns
    -------
    x_new : ndarray, shape (n,) or (B, n)
        A new float64 array (the caller may write to it).
    P_new : ndarray, shape (n, n) or (B, n, n)
    repairs : int
    """
    if kernel_operands(F, P, Q):
        if P.ndim == 2:
            P_new, pd = predict_cov(F, P, Q)
        elif parallel_batch(P.shape[0]):
            P_new, pd = predict_cov_batch_parallel(F, P, Q)
        else:
            P_new, pd = predict_cov_batch(F, P, Q)
        return (np.array(f_x, dtype=np.float64), *repaired(P_new, pd))
    x_new, P_new = predict_moments(f_x, P, F, Q)
    P_new, repairs = psd_repair(P_new, symmetric=True)  # predict_moments symmetrised
    return x_new, P_new, repairs


class Conditioned(NamedTuple):
    """Result of :func:`condition_on`."""

    x: FloatArray
    """Posterior mean, shape (..., n)."""
    P: FloatArray
    """Posterior covariance (Joseph form, symmetrised), shape (..., n, n)."""
    innovation: FloatArray
    """``y - h(x_prior)``, shape (..., p)."""
    S: FloatArray
    """Innovation covariance, shape (..., p, p)."""
    nis: FloatArray | float
    """Normalised innovation squared, shape (...)."""


def condition_on(
    x: FloatArray,
    P: FloatArray,
    y: FloatArray,
    y_pred: FloatArray,
    H: FloatArray,
    R: FloatArray,
) -> Conditioned:
    """Condition ``N(x, P)`` on ``y = h(x) + v``, linearised at the prior mean.

    ``S = H P H^T + R``, ``K = P H^T S^-1`` (Cholesky solve of ``S K^T = H P``),
    ``x+ = x + K (y - y_pred)``, ``P+ = (I - K H) P (I - K H)^T + K R K^T``.

    Parameters
    ----------
    x : ndarray, shape (..., n)
    P : ndarray, shape (..., n, n)
    y, y_pred : ndarray, shape (..., p)
        Measurement and its prediction ``h(x)``.
    H : ndarray, shape (..., p, n)
    R : ndarray, shape (..., p, p)
    """
    HP = H @ P
    S = symmetrize(HP @ _T(H) + R)
    Kt = chol_solve(S, HP)  # (..., p, n) = K^T
    K = _T(Kt)
    e = y - y_pred
    x_new = x + (K @ e[..., :, None])[..., 0]
    P_new = joseph_update(P, K, H, R)
    nis_val = (e[..., None, :] @ chol_solve(S, e[..., :, None]))[..., 0, 0]
    return Conditioned(x_new, P_new, e, S, float(nis_val) if np.ndim(nis_val) == 0 else nis_val)


def joseph_update(P: FloatArray, K: FloatArray, H: FloatArray, R: FloatArray) -> FloatArray:
    """Joseph-form posterior covariance ``(I - K H) P (I - K H)^T + K R K^T``, symmetrised.

    A sum of PSD terms, so it stays PSD for any gain ``K (..., n, p)`` (the short
    form ``(I - K H) P`` does not under round-off or a suboptimal gain). Leading
    axes broadcast. Computed by :func:`estimators.compiled.joseph_batch`, the
    kernel of every Kalman update in this package.
    """
    n, p = P.shape[-1], K.shape[-1]
    batch = np.broadcast_shapes(P.shape[:-2], K.shape[:-2], H.shape[:-2], R.shape[:-2])

    def stack(M: FloatArray, shape: tuple[int, int]) -> FloatArray:
        M = np.broadcast_to(M, (*batch, *shape)).reshape(-1, *shape)
        return np.ascontiguousarray(M, dtype=np.float64)

    out = joseph_batch(stack(P, (n, n)), stack(K, (n, p)), stack(H, (p, n)), stack(R, (p, p)))
    return out.reshape(*batch, n, n)


def update_repaired(
    x: FloatArray,
    P: FloatArray,
    y: FloatArray,
    y_pred: FloatArray,
    H: FloatArray,
    R: FloatArray,
) -> tuple[Conditioned, int]:
    """:func:`condition_on` followed by :func:`psd_repair`: the EKF's update.

    One belief or a batch (:class:`estimators.BatchEKF`), as :func:`condition_on`.
    A scalar measurement runs as one compiled call per belief
    (:func:`estimators.compiled.condition_scalar`, or its batch form), with the
    repair only where the result is not positive definite.

    Returns
    -------
    Conditioned, repairs

    Raises
    ------
    EstimatorError
        If the innovation covariance is not positive definite.
    """
    n = P.shape[-1]
    if P.ndim == 2 and H.shape == (1, n) and R.shape == (1, 1):
        e0 = float(y[0]) - float(y_pred[0])
        x_new, P_new, s, pd = condition_scalar(x, P, e0, H[0], float(R[0, 0]))
        if not s > 0.0:
            raise EstimatorError(INDEFINITE_S)
        P_new, count = repaired(P_new, pd)
        return Conditioned(x_new, P_new, np.array([e0]), np.array([[s]]), e0 * e0 / s), count
    B = P.shape[0]
    if P.ndim == 3 and H.shape == (B, 1, n) and R.shape == (B, 1, 1):
        e = (y - y_pred)[:, 0]
        kernel = condition_scalar_batch_parallel if parallel_batch(B) else condition_scalar_batch
        x_new, P_new, S, pd = kernel(x, P, e, H[:, 0, :], R[:, 0, 0])
        if not np.all(S > 0.0):
            raise EstimatorError(INDEFINITE_S)
        P_new, count = repaired(P_new, pd)
        return Conditioned(x_new, P_new, e[:, None], S[:, None, None], e * e / S), count
    res = condition_on(x, P, y, y_pred, H, R)
    P_new, count = psd_repair(res.P, symmetric=True)  # condition_on symmetrised
    return res._replace(P=P_new), count


_EYES: dict[int, FloatArray] = {}


def identity(n: int) -> FloatArray:
    """The ``(n, n)`` identity, cached and read-only (for per-step Jacobians)."""
    eye = _EYES.get(n)
    if eye is None:
        eye = _EYES[n] = np.eye(n)
        eye.setflags(write=False)
    return eye


def psd_repair(
    P: FloatArray, *, rtol: float = PSD_RTOL, symmetric: bool = False
) -> tuple[FloatArray, int]:
    """Make ``P`` symmetric PSD, counting the matrices that needed more than symmetrising.

    A matrix is repaired when its smallest eigenvalue is below ``-rtol * trace``:
    negative eigenvalues are then clipped to zero (``V max(L, 0) V^T``). Round-off
    that leaves ``P`` PSD to that tolerance is not counted.

    Parameters
    ----------
    P : ndarray, shape (..., n, n)
    rtol : float
        Tolerance of the smallest eigenvalue, relative to the trace.
    symmetric : bool
        The caller guarantees ``P`` is exactly symmetric (skips symmetrising).

    Returns
    -------
    P : ndarray, shape (..., n, n)
        Symmetrised and, where needed, repaired covariance.
    repairs : int
        Number of matrices that were repaired.
    """
    if not symmetric:
        P = symmetrize(P)
    n = P.shape[-1]
    if n > 2 and P.ndim == 2:
        # positive definite (the usual case): one LAPACK Cholesky, no eigen-solve
        if _dpotrf(P, lower=1, clean=0, overwrite_a=0)[1] == 0:
            return P, 0
        lam = np.linalg.eigvalsh(P)
        if lam[0] >= -rtol * max(float(np.sum(lam)), TINY):
            return P, 0
        return symmetrize(_clip_eigen(P)), 1
    tr = np.trace(P, axis1=-2, axis2=-1)
    tol = rtol * np.maximum(np.abs(tr), TINY)
    if n == 1:
        bad = P[..., 0, 0] < -tol
    elif n == 2:
        a, b, d = P[..., 0, 0], P[..., 0, 1], P[..., 1, 1]
        # smallest eigenvalue of [[a, b], [b, d]]
        lam_min = 0.5 * (a + d) - np.sqrt(0.25 * (a - d) ** 2 + b * b)
        bad = lam_min < -tol
    else:
        try:  # all positive definite (the usual case): one batched Cholesky
            np.linalg.cholesky(P)
            return P, 0
        except np.linalg.LinAlgError:
            bad = np.linalg.eigvalsh(P)[..., 0] < -tol
    count = int(np.count_nonzero(bad))
    if count == 0:
        return P, 0
    fixed = symmetrize(_clip_eigen(P))
    if P.ndim == 2:
        return fixed, count
    return np.where(bad[..., None, None], fixed, P), count


def _clip_eigen(P: FloatArray) -> FloatArray:
    lam, V = np.linalg.eigh(P)
    return (V * np.maximum(lam, 0.0)[..., None, :]) @ _T(V)
