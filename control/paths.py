"""The sensitivities of a plan to its blocks of input (a compiled kernel).

Given the per-step Jacobians ``F_k = df/dx`` and ``G_k = df/du`` along a path
(:func:`estimators.interfaces.linearized_rollout`), :func:`block_sensitivities` gives
the sensitivity of every state after every step to each block of a move-blocked
input, ``S_{k+1} = F_k S_k + G_k e_{b(k)}``: the recursion a Python loop over ``@``
would run, compiled (over a plan of 120 steps, microseconds instead of about a
millisecond). The belief's spread along the same path is
:func:`estimators.compiled.predict_variance_along`.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["block_sensitivities"]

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
