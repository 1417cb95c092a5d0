"""Compiled (numba) per-state kernels of :class:`nss.dynamics.NSSDynamics`.

One state's ``f`` and ``[F | G]`` cost a few thousand multiply-adds, far less than
the overhead of the twenty-odd numpy calls the same equations take; these loops
run them in one compiled call. Batches of many states stay on BLAS products
(:meth:`NSSDynamics._batch`), which beat per-state loops from a few dozen states on.

The folded weights of one model are packed into one flat float64 array with a
layout table (``(offset, rows, cols)`` per matrix), so a call passes a handful of
arguments (numba's dispatch cost grows with their number). The equations are those
of the numpy path, term for term; results agree with it to rounding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["f_one", "fj_one", "pack"]

FloatArray = NDArray[np.float64]

# Scalar slots of the ``params`` vector.
_EPS, _BP, _R0, _R1, _HAS_R, _DOSE_IN, _DT_MIN, _N_HIDDEN = range(8)
N_PARAMS = 8

#: Reassociation and FMA contraction let the loops vectorise; no finite-math flags
#: (a non-finite dose must propagate, not be assumed away).
_FAST = {"reassoc", "contract"}


def pack(mats: Sequence[FloatArray]) -> tuple[FloatArray, NDArray[np.int64]]:
    """Pack 2-D float64 matrices into ``(flat, layout)`` with rows ``(offset, rows, cols)``."""
    layout = np.zeros((len(mats), 3), dtype=np.int64)
    off = 0
    for i, M in enumerate(mats):
        layout[i] = (off, M.shape[0], M.shape[1])
        off += M.size
    flat = np.empty(off)
    for i, M in enumerate(mats):
        o, r, c = layout[i]
        flat[o : o + r * c] = np.ascontiguousarray(M, dtype=np.float64).ravel()
    return flat, layout


@numba.njit(cache=True, inline="always")
def _tanh(v: float) -> float:
    """``tanh(v)`` from ``expm1`` (faster than libm's tanh here; within 2 ulp of it)."""
    e = math.expm1(-2.0 * abs(v))
    t = -e / (2.0 + e)
    return t if v >= 0.0 else -t


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _mat(w: FloatArray, layout: NDArray[np.int64], i: int) -> FloatArray:
    o, r, c = layout[i, 0], layout[i, 1], layout[i, 2]
    return w[o : o + r * c].reshape((r, c))


@numba.njit(cache=True, inline="always", fastmath=_FAST)
def _tanh_layer(inp: FloatArray, W: FloatArray, out: FloatArray) -> None:
    """``out = tanh(inp @ W[:-1] + W[-1])`` (bias as the last row)."""
    k, m = W.shape[0] - 1, W.shape[1]
    for j in range(m):
        out[j] = W[k, j]
    for i in range(k):
        a = inp[i]
        for j in range(m):
            out[j] += a * W[i, j]
    for j in range(m):
        out[j] = _tanh(out[j])


@numba.njit(cache=True, fastmath=_FAST)
def _forward(
    x: FloatArray,
    u: float,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    hbuf: FloatArray,
    xn: FloatArray,
) -> tuple[float, float]:
    """Forward pass into ``xn``; hidden activations into ``hbuf``; returns ``(inc, a)``.

    Matrix order in ``layout``: ``A1``, ``Wa[0..L-2]``, ``Wlast``, ``Wout``,
    ``Wback[0..L-2]``, ``A1Jh``, ``Jdir``.
    """
    n = x.shape[0]
    L = int(params[_N_HIDDEN])
    A1 = _mat(w, layout, 0)
    h1 = A1.shape[1]
    # y = [1, T, log(CEM + eps) or 0, z..., u]
    y = np.empty(n + 2)
    y[0] = 1.0
    for i in range(n):
        y[1 + i] = x[i]
    y[2] = math.log(x[1] + params[_EPS]) if params[_DOSE_IN] != 0.0 else 0.0
    y[n + 1] = u
    h = hbuf[:h1]
    for j in range(h1):
        h[j] = 0.0
    for i in range(n + 2):
        a = y[i]
        for j in range(h1):
            h[j] += a * A1[i, j]
    for j in range(h1):
        h[j] = _tanh(h[j])
    off = h1
    for k in range(L - 1):
        W = _mat(w, layout, 1 + k)
        m = W.shape[1]
        _tanh_layer(h, W, hbuf[off : off + m])
        h = hbuf[off : off + m]
        off += m
    Wl = _mat(w, layout, L)
    wl = h.shape[0]
    for j in range(n):
        xn[j] = Wl[wl, j]
    for i in range(wl):
        a = h[i]
        for j in range(n):
            xn[j] += a * Wl[i, j]
    for i in range(n + 1):
        a = y[1 + i]
        for j in range(n):
            xn[j] += a * Wl[wl + 1 + i, j]
    lr = xn[1]
    a_half = 0.0
    if params[_HAS_R] != 0.0:
        Tm = 0.5 * (x[0] + xn[0])
        logR = params[_R1] if Tm >= params[_BP] else params[_R0]
        lr += (params[_BP] - Tm) * logR
        a_half = -0.5 * logR
    inc = params[_DT_MIN] * math.exp(lr)
    xn[1] = x[1] + inc
    return inc, a_half


@numba.njit(cache=True, fastmath=_FAST)
def f_one(
    x: FloatArray,
    u: float,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    hsize: int,
) -> FloatArray:
    """Next state ``(n,)`` of one state ``x (n,)`` under input ``u`` [C]."""
    xn = np.empty(x.shape[0])
    _forward(x, u, w, layout, params, np.empty(hsize), xn)
    return xn


@numba.njit(cache=True, fastmath=_FAST)
def fj_one(
    x: FloatArray,
    u: float,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    hsize: int,
) -> tuple[FloatArray, FloatArray]:
    """``x_next (n,)`` and ``[F | G] (n, n + 1)`` of one state, reverse-mode chain rule."""
    n = x.shape[0]
    L = int(params[_N_HIDDEN])
    hbuf = np.empty(hsize)
    xn = np.empty(n)
    inc, a_half = _forward(x, u, w, layout, params, hbuf, xn)
    # Offsets of each hidden layer's activations in hbuf.
    offs = np.empty(L + 1, dtype=np.int64)
    offs[0] = 0
    for k in range(L):
        offs[k + 1] = offs[k] + layout[k, 2]  # widths of A1 and Wa[k - 1]
    Wout = _mat(w, layout, L + 1)
    wl = Wout.shape[1]
    D = np.empty((n, wl))
    hl = hbuf[offs[L - 1] : offs[L]]
    for r in range(n):
        for j in range(wl):
            D[r, j] = Wout[r, j] * (1.0 - hl[j] * hl[j])
    for k in range(L - 2, -1, -1):
        Wb = _mat(w, layout, L + 2 + (L - 2 - k))  # (out, in) of layer k -> k + 1
        m = Wb.shape[1]
        E = np.dot(D, Wb)
        hk = hbuf[offs[k] : offs[k + 1]]
        for r in range(n):
            for i in range(m):
                E[r, i] *= 1.0 - hk[i] * hk[i]
        D = E
    A1Jh = _mat(w, layout, 2 * L + 1)  # (h1, n + 1)
    Jdir = _mat(w, layout, 2 * L + 2)  # (n, n + 1)
    J = np.empty((n, n + 1))
    for r in range(n):
        for c in range(n + 1):
            J[r, c] = Jdir[r, c]
        for j in range(A1Jh.shape[0]):
            a = D[r, j]
            for c in range(n + 1):
                J[r, c] += a * A1Jh[j, c]
    if params[_DOSE_IN] != 0.0:
        sc = 1.0 / (x[1] + params[_EPS])
        for r in range(n):
            J[r, 1] *= sc
    # Dose row: inc * (d lr - logR/2 (e_T + d T_next)) + e_CEM.
    for c in range(n + 1):
        J[1, c] = inc * (J[1, c] + a_half * J[0, c])
    J[1, 0] += a_half * inc
    J[1, 1] += 1.0
    return xn, J


#: Rows (states * n) per BLAS product in :func:`jacobian_block`: ``rows * 64 * 32``
#: stays below 2**18, from which OpenBLAS goes multi-threaded (up to 50x slower on
#: a busy machine, measured).
_JAC_CHUNK_ROWS = 125


@numba.njit(cache=True, fastmath=_FAST)
def jacobian_block(
    hs: tuple[FloatArray, ...],
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    X: FloatArray,
    inc: FloatArray,
    a_half: FloatArray,
    J: FloatArray,
) -> None:
    """``[F | G]`` of a block of states into ``J (B, n, n + 1)``, from the forward pass.

    ``hs`` holds each hidden layer's activations ``(B, width)``; ``inc`` the dose
    steps and ``a_half`` the ``-log R / 2`` of each state (zeros without a structured
    dose). Reverse mode: the rows of the ``n`` outputs are pulled back through the
    layers as ``(states * n, width)`` BLAS products, the ``1 - tanh^2`` factors
    applied in the same pass over each product's rows.
    """
    B, n = X.shape
    L = len(hs)
    Wout = _mat(w, layout, L + 1)
    A1Jh = _mat(w, layout, 2 * L + 1)
    Jdir = _mat(w, layout, 2 * L + 2)
    wl = Wout.shape[1]
    step = max(1, _JAC_CHUNK_ROWS // n)
    for b0 in range(0, B, step):
        nb = min(step, B - b0)
        D = np.empty((nb * n, wl))
        hl = hs[L - 1]
        for b in range(nb):
            for j in range(wl):
                sj = 1.0 - hl[b0 + b, j] * hl[b0 + b, j]
                for r in range(n):
                    D[b * n + r, j] = Wout[r, j] * sj
        for k in range(L - 2, -1, -1):
            E = np.dot(D, _mat(w, layout, L + 2 + (L - 2 - k)))
            hk = hs[k]
            m = E.shape[1]
            for b in range(nb):
                for i in range(m):
                    si = 1.0 - hk[b0 + b, i] * hk[b0 + b, i]
                    for r in range(n):
                        E[b * n + r, i] *= si
            D = E
        Jc = np.dot(D, A1Jh)
        for b in range(nb):
            g = b0 + b
            for r in range(n):
                for c in range(n + 1):
                    J[g, r, c] = Jc[b * n + r, c] + Jdir[r, c]
            if params[_DOSE_IN] != 0.0:
                sc = 1.0 / (X[g, 1] + params[_EPS])
                for r in range(n):
                    J[g, r, 1] *= sc
            # Dose row: inc * (d lr - logR/2 (e_T + d T_next)) + e_CEM.
            for c in range(n + 1):
                J[g, 1, c] = inc[g] * (J[g, 1, c] + a_half[g] * J[g, 0, c])
            J[g, 1, 0] += a_half[g] * inc[g]
            J[g, 1, 1] += 1.0
