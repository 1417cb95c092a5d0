"""What a planner derives from a model linearised along a plan (compiled kernels).

Given the per-step Jacobians ``F_k = df/dx`` and ``G_k = df/du`` along a path
(:func:`estimators.interfaces.linearized_rollout`):

- :func:`block_sensitivities`: the sensitivity of every state after every step to
  each block of a move-blocked input (``S_{k+1} = F_k S_k + G_k e_{b(k)}``);
- :func:`variance_along`: the variance of one state after every step, the belief's
  covariance propagated along the path (``P_{k+1} = F_k P_k F_k^T + Q_k``).

Both are the recursions a Python loop over ``@`` would run, compiled: over a plan
of 120 steps they take tens of microseconds instead of about a millisecond.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["block_sensitivities", "variance_along"]

FloatArray = NDArray[np.float64]


@numba.njit(cache=True)
def block_sensitivities(
    F: FloatArray, G: FloatArray, block_of: NDArray[np.int64], blocks: int
) -> FloatArray:
    """``S (K, n, blocks)``: d(state after step k) / d(input of each block).

    Parameters
    ----------
    F : (K, n, n)
        ``df/dx`` at each step.
    G : (K, n, 1)
        ``df/du`` at each step (one input).
    block_of : (K,)
        The block whose input step ``k`` applies, or -1 (an input no block sets).
    blocks
        Number of blocks.
    """
    K, n = F.shape[0], F.shape[1]
    S = np.zeros((K, n, blocks))
    prev = np.zeros((n, blocks))
    for k in range(K):
        for r in range(n):
            for b in range(blocks):
                acc = 0.0
                for c in range(n):
                    acc += F[k, r, c] * prev[c, b]
                S[k, r, b] = acc
        b = block_of[k]
        if b >= 0:
            for r in range(n):
                S[k, r, b] += G[k, r, 0]
        prev = S[k]
    return S


@numba.njit(cache=True)
def variance_along(P0: FloatArray, F: FloatArray, Q: FloatArray, i: int) -> FloatArray:
    """``(K,)``: the variance of state ``i`` after each step, from ``P0 (n, n)``
    propagated with ``F (K, n, n)`` and ``Q (K, n, n)`` (the EKF's predict)."""
    K, n = F.shape[0], F.shape[1]
    P = P0.copy()
    FP = np.empty((n, n))
    out = np.empty(K)
    for k in range(K):
        Fk = F[k]
        for r in range(n):
            for c in range(n):
                acc = 0.0
                for j in range(n):
                    acc += Fk[r, j] * P[j, c]
                FP[r, c] = acc
        for r in range(n):
            for c in range(r, n):
                acc = 0.0
                for j in range(n):
                    acc += FP[r, j] * Fk[c, j]
                acc += 0.5 * (Q[k, r, c] + Q[k, c, r])
                P[r, c] = acc
                P[c, r] = acc
        out[k] = P[i, i]
    return out
