"""Compiled (numba) kernels of :class:`nss.dynamics.NSSDynamics`.

Two forms of the same equations (those of :class:`nss.model.NSSNet`, folded as
described in :mod:`nss.dynamics`):

- one state (:func:`f_one`, :func:`fj_one`): plain loops over the weights, in one
  call; a few thousand multiply-adds cost less than the dispatch of the twenty-odd
  numpy calls they used to take, and these loops beat BLAS at one state (measured:
  ``f`` about 2.5 us against 5 us through the chunked form);
- batches (:func:`batch_serial`, :func:`batch_parallel`): chunks of :data:`CHUNK`
  states, each a few BLAS products with the bias, ``tanh`` and ``1 - tanh^2`` applied
  in one pass over each product; the chunks are spread over numba's threads.

Parameter states are entries of ``x`` like the others, folded into the matrices
(see :mod:`nss.dynamics`); two things are their own (``params`` slots, see
:func:`pack_params`): ``d_R`` in the dose rate (``_I_DR``) and ``d_alpha`` scaling
the temperature and latent increments (``_I_TS``). The reverse pass runs over the
``n_core`` states before them (``_N_CORE``): their own rows are the identity.

One state and the same state inside a batch agree to rounding (about 1e-13
relative, tested), not bit for bit: the sums run in different orders.

The folded weights of one model (:class:`FoldedWeights`, by name) are packed by
:func:`pack` into one flat float64 array with a layout table, ``layout[kind, k] =
(offset, rows, cols)`` of the ``k``-th matrix of a named kind (``_A1``, ``_WA``, ...),
so a call passes a handful of arguments (numba's dispatch cost grows with their
number) and no other module knows where a matrix lies. The scalars travel the same
way, packed by name by :func:`pack_params`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CHUNK",
    "FoldedWeights",
    "batch_parallel",
    "batch_serial",
    "f_one",
    "fj_one",
    "forward_into",
    "pack",
    "pack_params",
    "process_noise_batch",
    "rollout_packed",
    "rollout_states",
]

FloatArray = NDArray[np.float64]

# Scalar slots of the ``params`` vector (filled by pack_params).
(
    _EPS,
    _BP,
    _R0,
    _R1,
    _HAS_R,
    _DOSE_IN,
    _DT_MIN,
    _N_HIDDEN,
    _Q_REL,
    _Q_ABS2,
    _I_DR,
    _I_TS,
    _N_CORE,
) = range(13)
N_PARAMS = 13

# Kinds of matrix in the layout table (``layout[kind, k]``); the kinds with one
# matrix per hidden-to-hidden layer (``_WA``, ``_WA_W``, ``_WA_B``, ``_WH``) hold
# ``L - 1`` of them, ``k`` the layer ``k -> k + 1``; the others one, ``k = 0``.
_A1, _WA, _WLAST, _WOUT, _WH, _A1JH, _JDIR, _WA_W, _WA_B, _WLAST_H, _WLAST_Y, _Q0 = range(12)
_N_KINDS = 12


class FoldedWeights(NamedTuple):
    """The folded matrices of one model (see :mod:`nss.dynamics`), float64.

    With ``n`` states, ``L`` hidden layers of widths ``h1 .. hL`` and the MLP input
    ``y = [1, T, log(CEM + eps) or CEM, z..., u]`` (``n + 2``):
    """

    #: ``(n + 2, h1)``: the first layer (normalisation folded in) on ``y``.
    A1: FloatArray
    #: ``L - 1`` hidden-to-hidden layers ``(in + 1, out)``, the bias as the last row.
    Wa: Sequence[FloatArray]
    #: ``(hL + n + 2, n)``: the output layer on ``[h_L, y]`` -> state order (dose row
    #: unfinished: the log rate).
    Wlast: FloatArray
    #: ``(n, hL)``: the output layer's weights on ``h_L``, for the reverse pass.
    Wout: FloatArray
    #: ``L - 1`` hidden-to-hidden weights ``(out, in)``, for the reverse pass.
    Wh: Sequence[FloatArray]
    #: ``(h1, n + 1)``: the first layer on ``[x, u]``, for the reverse pass.
    A1Jh: FloatArray
    #: ``(n, n + 1)``: the direct (bypass and identity) part of ``d out / d [x, u]``.
    Jdir: FloatArray
    #: ``(n, n)``: the process noise without its dose entry.
    Q0: FloatArray


def pack(weights: FoldedWeights) -> tuple[FloatArray, NDArray[np.int64]]:
    """``(flat, layout)``: the matrices in one array and the table of where each lies.

    ``layout[kind, k] = (offset, rows, cols)``. The batched kernels also get the
    hidden layers' weights and biases apart, and the output layer's rows on ``h_L``
    and on ``y`` apart (contiguous operands of their products).
    """
    wt = weights
    wl = wt.Wout.shape[1]
    if len(wt.Wa) != len(wt.Wh):
        raise ValueError(f"{len(wt.Wa)} hidden layers with bias but {len(wt.Wh)} without")
    # Packing order (offsets in ``flat``); the table, not this order, is what kernels read.
    entries: list[tuple[int, int, FloatArray]] = [(_A1, 0, wt.A1)]
    entries += [(_WA, k, W) for k, W in enumerate(wt.Wa)]
    entries += [(_WLAST, 0, wt.Wlast), (_WOUT, 0, wt.Wout)]
    entries += [(_WH, k, wt.Wh[k]) for k in range(len(wt.Wh) - 1, -1, -1)]
    entries += [(_A1JH, 0, wt.A1Jh), (_JDIR, 0, wt.Jdir)]
    entries += [(_WA_W, k, W[:-1]) for k, W in enumerate(wt.Wa)]
    entries += [(_WA_B, k, W[-1:]) for k, W in enumerate(wt.Wa)]
    entries += [(_WLAST_H, 0, wt.Wlast[:wl]), (_WLAST_Y, 0, wt.Wlast[wl:]), (_Q0, 0, wt.Q0)]
    layout = np.zeros((_N_KINDS, max(1, len(wt.Wa)), 3), dtype=np.int64)
    off = 0
    for kind, k, M in entries:
        if M.ndim != 2:
            raise ValueError(f"matrix {kind}/{k} is not 2-D: {M.shape}")
        layout[kind, k] = (off, M.shape[0], M.shape[1])
        off += M.size
    flat = np.empty(off)
    for kind, k, M in entries:
        o, r, c = layout[kind, k]
        flat[o : o + r * c] = np.ascontiguousarray(M, dtype=np.float64).ravel()
    return flat, layout


def pack_params(
    *,
    cem_eps_min: float,
    dose_breakpoint_C: float,
    log_R: tuple[float, float] | None,
    dose_input: bool,
    dt_min: float,
    n_hidden: int,
    q_rel: float,
    q_abs2: float,
    n_core: int,
    i_dR: int | None = None,
    i_ts: int | None = None,
) -> FloatArray:
    """The scalars of one model, by name, in the ``params`` vector the kernels read.

    ``log_R``: ``log R`` below and above the breakpoint (structured dose), or None.
    ``q_rel``, ``q_abs2``: the dose noise's relative std and absolute variance.
    ``n_core``: the states before the parameter states (the MLP's outputs).
    ``i_dR``: index of the state ``d_R`` (``log R`` above the breakpoint gains
    ``log(1 + d_R)``), or None for a model without it.
    ``i_ts``: index of the state ``d_alpha`` when it scales time (the increments of
    the states ``0`` and ``2 .. n_core - 1``, temperature and latent, are
    ``(1 + d_alpha)`` times the output layer's, which then holds no identity on
    them), or None.
    """
    if i_dR is not None and log_R is None:
        raise ValueError("the state d_R needs the structured dose rate (log_R)")
    params = np.zeros(N_PARAMS)
    params[_EPS] = cem_eps_min
    params[_BP] = dose_breakpoint_C
    params[_R0], params[_R1] = (0.0, 0.0) if log_R is None else log_R
    params[_HAS_R] = float(log_R is not None)
    params[_DOSE_IN] = float(dose_input)
    params[_DT_MIN] = dt_min
    params[_N_HIDDEN] = n_hidden
    params[_Q_REL] = q_rel
    params[_Q_ABS2] = q_abs2
    params[_I_DR] = -1.0 if i_dR is None else float(i_dR)
    params[_I_TS] = -1.0 if i_ts is None else float(i_ts)
    params[_N_CORE] = n_core
    return params


#: Reassociation and FMA contraction let the loops vectorise; no finite-math flags
#: (a non-finite dose must propagate, not be assumed away).
_FAST = {"reassoc", "contract"}
#: numpy's error model: no ZeroDivisionError checks, which keep loops from vectorising.
_JIT = {"cache": True, "fastmath": _FAST, "error_model": "numpy"}


# tanh for |x| < 0.625: x + x^3 P(x^2) / Q(x^2) (Cephes' tanh.c coefficients).
_TP0, _TP1, _TP2 = -9.64399179425052238628e-1, -9.92877231001918586564e1, -1.61468768441708447952e3
_TQ0, _TQ1, _TQ2 = 1.12811678491632931402e2, 2.23548839060100448583e3, 4.84406305325125486048e3
_LOG2E = 1.4426950408889634
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10


@numba.njit(cache=True, inline="always", fastmath={"contract"}, error_model="numpy")
def _tanh(x: float) -> float:
    """``tanh(x)`` without branches or calls, so that loops over it vectorise.

    Below ``|x| = 0.625`` Cephes' rational form; above, ``1 - 2 / (exp(2|x|) + 1)``
    with ``exp`` by range reduction (``2^k e^r``, ``|r| <= ln 2 / 2``, Taylor series
    to ``r^13``, ``2^k`` by its bits); ``|x| >= 19.0625`` rounds to 1. Both branches
    are evaluated and one is selected. Measured: within 4e-16 relative of
    ``np.tanh`` (2 ulp) over [-25, 25].
    """
    a = abs(x)
    z = a * a
    small = a + a * z * ((_TP0 * z + _TP1) * z + _TP2) / (((z + _TQ0) * z + _TQ1) * z + _TQ2)
    y = 2.0 * min(a, 19.0625)
    k = np.floor(y * _LOG2E + 0.5)
    r = (y - k * _LN2_HI) - k * _LN2_LO
    p = 1.0 / 6227020800.0
    p = p * r + 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    ki = np.int64(k)  # 0 <= k <= 55
    s = 2.0 if ki & 1 else 1.0
    s *= 4.0 if ki & 2 else 1.0
    s *= 16.0 if ki & 4 else 1.0
    s *= 256.0 if ki & 8 else 1.0
    s *= 65536.0 if ki & 16 else 1.0
    s *= 4294967296.0 if ki & 32 else 1.0
    big = 1.0 - 2.0 / (p * s + 1.0)
    t = small if a < 0.625 else big
    return t if x >= 0.0 else -t


@numba.njit(inline="always", **_JIT)
def _mat(w: FloatArray, layout: NDArray[np.int64], kind: int, k: int = 0) -> FloatArray:
    """The ``k``-th matrix of ``kind`` (see :func:`pack`), a view of ``w``."""
    o, r, c = layout[kind, k, 0], layout[kind, k, 1], layout[kind, k, 2]
    return w[o : o + r * c].reshape((r, c))


@numba.njit(inline="always", **_JIT)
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


@numba.njit(inline="always", **_JIT)
def _log_R(x: FloatArray, Tm: float, params: FloatArray) -> tuple[float, float]:
    """``log R`` at the step-mean temperature ``Tm`` and its derivative in ``d_R``.

    At or above the breakpoint ``log R_high + log(1 + d_R)`` (derivative
    ``1 / (1 + d_R)``) when ``d_R`` is a state, else the learned constant
    (derivative 0).
    """
    if Tm >= params[_BP]:
        i_r = int(params[_I_DR])
        if i_r >= 0:
            return params[_R1] + math.log1p(x[i_r]), 1.0 / (1.0 + x[i_r])
        return params[_R1], 0.0
    return params[_R0], 0.0


@numba.njit(**_JIT)
def _forward(
    x: FloatArray,
    u: float,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    hbuf: FloatArray,
    xn: FloatArray,
) -> tuple[float, float, float]:
    """Forward pass into ``xn``; hidden activations into ``hbuf``.

    With a time-scaling state (``_I_TS``) the output layer's temperature and latent
    rows are their increments at the nominal time scale, kept in ``hbuf`` after the
    activations (``hbuf`` has room for ``n`` more) for the Jacobian.

    Returns ``(inc, a, g)``: the dose increment, ``a = -log R / 2`` (the log rate's
    derivative in ``T`` and in ``T_next``, through ``Tm``) and ``g = d log rate / d d_R``
    (0 without the state ``d_R`` or below the breakpoint).
    """
    n = x.shape[0]
    L = int(params[_N_HIDDEN])
    A1 = _mat(w, layout, _A1)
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
        W = _mat(w, layout, _WA, k)
        m = W.shape[1]
        _tanh_layer(h, W, hbuf[off : off + m])
        h = hbuf[off : off + m]
        off += m
    Wl = _mat(w, layout, _WLAST)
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
    i_a = int(params[_I_TS])
    if i_a >= 0:  # time runs 1 + d_alpha times as fast: the T and z increments scale
        sa = 1.0 + x[i_a]
        nc = int(params[_N_CORE])
        lin = hbuf[off : off + n]
        for j in range(nc):
            lin[j] = xn[j]
        xn[0] = x[0] + sa * xn[0]
        for j in range(2, nc):
            xn[j] = x[j] + sa * xn[j]
    lr = xn[1]
    a_half = 0.0
    g_R = 0.0
    if params[_HAS_R] != 0.0:
        Tm = 0.5 * (x[0] + xn[0])
        logR, dlogR = _log_R(x, Tm, params)
        lr += (params[_BP] - Tm) * logR
        a_half = -0.5 * logR
        g_R = (params[_BP] - Tm) * dlogR
    inc = params[_DT_MIN] * math.exp(lr)
    xn[1] = x[1] + inc
    return inc, a_half, g_R


@numba.njit(**_JIT)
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
    _forward(x, u, w, layout, params, np.empty(hsize + x.shape[0]), xn)
    return xn


@numba.njit(**_JIT)
def fj_one(
    x: FloatArray,
    u: float,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    hsize: int,
) -> FloatArray:
    """Everything an EKF predict needs at one state, packed in one ``(2n + 2, n)`` array.

    Rows: ``0`` the next state; ``1 .. n`` ``F = df/dx``; ``n + 1`` ``G^T = (df/du)^T``;
    ``n + 2 .. 2n + 1`` the process noise ``Q``. One returned array, because numba
    boxes each returned array at a cost comparable to this kernel's arithmetic.
    The Jacobian is the reverse-mode chain rule from the MLP's outputs, the first
    ``nc`` rows (the parameter states' rows are the identity of ``Jdir``).
    """
    n = x.shape[0]
    nc = int(params[_N_CORE])
    L = int(params[_N_HIDDEN])
    hbuf = np.empty(hsize + n)
    out = np.empty((2 * n + 2, n))
    xn = out[0]
    inc, a_half, g_R = _forward(x, u, w, layout, params, hbuf, xn)
    # Offsets of each hidden layer's activations in hbuf.
    offs = np.empty(L + 1, dtype=np.int64)
    offs[0] = 0
    offs[1] = layout[_A1, 0, 2]
    for k in range(1, L):
        offs[k + 1] = offs[k] + layout[_WA, k - 1, 2]
    Wout = _mat(w, layout, _WOUT)
    wl = Wout.shape[1]
    D = np.empty((nc, wl))
    hl = hbuf[offs[L - 1] : offs[L]]
    for r in range(nc):
        for j in range(wl):
            D[r, j] = Wout[r, j] * (1.0 - hl[j] * hl[j])
    for k in range(L - 2, -1, -1):
        Wb = _mat(w, layout, _WH, k)  # (out, in) of layer k -> k + 1
        m = Wb.shape[1]
        E = np.dot(D, Wb)
        hk = hbuf[offs[k] : offs[k + 1]]
        for r in range(nc):
            for i in range(m):
                E[r, i] *= 1.0 - hk[i] * hk[i]
        D = E
    A1Jh = _mat(w, layout, _A1JH)  # (h1, n + 1)
    Jdir = _mat(w, layout, _JDIR)  # (n, n + 1)
    # J[r, c] = d f_r / d [x, u]_c, written as F (rows 1..n) and G^T (row n + 1)
    Jc = np.dot(D, A1Jh)
    J = np.empty((n, n + 1))
    for r in range(nc):
        for c in range(n + 1):
            J[r, c] = Jc[r, c] + Jdir[r, c]
    for r in range(nc, n):
        for c in range(n + 1):
            J[r, c] = Jdir[r, c]
    if params[_DOSE_IN] != 0.0:
        sc = 1.0 / (x[1] + params[_EPS])
        for r in range(n):
            J[r, 1] *= sc
    i_a = int(params[_I_TS])
    if i_a >= 0:  # T and z rows: e_r + (1 + d_alpha) d inc + inc e_dalpha
        sa = 1.0 + x[i_a]
        lin = hbuf[hsize : hsize + n]
        for r in range(nc):
            if r != 1:
                for c in range(n + 1):
                    J[r, c] *= sa
                J[r, r] += 1.0
                J[r, i_a] += lin[r]
    # Dose row: inc * (d lr - logR/2 (e_T + d T_next) + g_R e_dR) + e_CEM.
    for c in range(n + 1):
        J[1, c] = inc * (J[1, c] + a_half * J[0, c])
    J[1, 0] += a_half * inc
    J[1, 1] += 1.0
    i_r = int(params[_I_DR])
    if i_r >= 0:
        J[1, i_r] += inc * g_R
    for r in range(n):
        for c in range(n):
            out[1 + r, c] = J[r, c]
        out[n + 1, r] = J[r, n]
    # Q: the constant matrix with the dose entry set from the step's dose increment
    # (the formula of NSSDynamics.process_noise; equal to it to rounding).
    Q0 = _mat(w, layout, _Q0)
    for r in range(n):
        for c in range(n):
            out[n + 2 + r, c] = Q0[r, c]
    d = xn[1] - x[1]
    q = params[_Q_REL] * d
    out[n + 3, 1] = q * q + params[_Q_ABS2]
    return out


@numba.njit(**_JIT)
def rollout_packed(
    x0: FloatArray,
    U: FloatArray,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    hsize: int,
) -> FloatArray:
    """:func:`fj_one` along the path from ``x0 (n,)`` under ``U (K,)``: ``(K, 2n + 2, n)``.

    Step ``k``'s rows are those of ``fj_one`` at the state after ``k`` steps (its row 0,
    the next state, is where step ``k + 1`` starts): what a planner asks of the model
    for a whole plan, in one call instead of ``K``.
    """
    K, n = U.shape[0], x0.shape[0]
    out = np.empty((K, 2 * n + 2, n))
    x = x0.copy()
    for k in range(K):
        out[k] = fj_one(x, U[k], w, layout, params, hsize)
        x = out[k, 0].copy()
    return out


@numba.njit(**_JIT)
def forward_into(
    x: FloatArray,
    u: float,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    hbuf: FloatArray,
    xn: FloatArray,
) -> None:
    """:func:`f_one` into ``xn (n,)``, with a scratch ``hbuf (hsize + n,)`` (a path
    kernel's step, without allocating)."""
    _forward(x, u, w, layout, params, hbuf, xn)


@numba.njit(**_JIT)
def rollout_states(
    x0: FloatArray,
    U: FloatArray,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    hsize: int,
) -> FloatArray:
    """:func:`f_one` along the path from ``x0 (n,)`` under ``U (K,)``: ``X (K + 1, n)``,
    the start and the state after each step (the values of :func:`rollout_packed`
    without its Jacobians, about a fifth of its cost)."""
    K, n = U.shape[0], x0.shape[0]
    X = np.empty((K + 1, n))
    X[0] = x0
    hbuf = np.empty(hsize + n)
    for k in range(K):
        forward_into(X[k], U[k], w, layout, params, hbuf, X[k + 1])
    return X


#: States per chunk of the batched kernels. The Jacobian's products have
#: ``CHUNK * nc`` rows (``nc <= n`` the states before the parameter states);
#: ``rows * 64 * 32`` stays below 2**18, from which OpenBLAS goes multi-threaded
#: inside each call (up to 50x slower on a busy machine, measured).
CHUNK = 25


@numba.njit(**_JIT)
def _chunk(
    X: FloatArray,
    U: FloatArray,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    XN: FloatArray,
    J: FloatArray,
    jac: bool,
    i0: int,
    m: int,
) -> None:
    """States ``i0 .. i0 + m`` of a batch: ``XN`` rows and, with ``jac``, ``J`` rows.

    Forward: ``(m, width)`` BLAS products with the bias and ``tanh`` in one pass
    over each. Jacobian: reverse mode, the ``n`` output rows of every state pulled
    back through the layers as ``(m * n, width)`` BLAS products, the ``1 - tanh^2``
    factors applied in one pass over each product.
    """
    n = X.shape[1]
    L = int(params[_N_HIDDEN])
    Y = np.empty((m, n + 2))  # [1, T, log(CEM + eps) or 0, z..., u]
    for b in range(m):
        Y[b, 0] = 1.0
        for i in range(n):
            Y[b, 1 + i] = X[i0 + b, i]
        Y[b, 2] = math.log(X[i0 + b, 1] + params[_EPS]) if params[_DOSE_IN] != 0.0 else 0.0
        Y[b, n + 1] = U[i0 + b]
    H = np.dot(Y, _mat(w, layout, _A1))
    r0, c0 = H.shape
    for b in range(r0):
        for j in range(c0):
            H[b, j] = _tanh(H[b, j])
    acts = [H]
    for k in range(L - 1):
        H2 = np.dot(H, _mat(w, layout, _WA_W, k))
        bias = _mat(w, layout, _WA_B, k)
        r2, c2 = H2.shape
        for b in range(r2):
            for j in range(c2):
                H2[b, j] = _tanh(H2[b, j] + bias[0, j])
        acts.append(H2)
        H = H2
    O = np.dot(H, _mat(w, layout, _WLAST_H)) + np.dot(Y, _mat(w, layout, _WLAST_Y))
    has_R = params[_HAS_R] != 0.0
    i_a = int(params[_I_TS])
    nc = int(params[_N_CORE])
    inc = np.empty(m)
    a_half = np.zeros(m)
    g_R = np.zeros(m)
    for b in range(m):
        g = i0 + b
        for j in range(n):
            XN[g, j] = O[b, j]
        if i_a >= 0:  # time runs 1 + d_alpha times as fast: the T and z increments scale
            sa = 1.0 + X[g, i_a]
            XN[g, 0] = X[g, 0] + sa * O[b, 0]
            for j in range(2, nc):
                XN[g, j] = X[g, j] + sa * O[b, j]
        lr = O[b, 1]
        if has_R:
            Tm = 0.5 * (X[g, 0] + XN[g, 0])
            logR, dlogR = _log_R(X[g], Tm, params)
            lr += (params[_BP] - Tm) * logR
            a_half[b] = -0.5 * logR
            g_R[b] = (params[_BP] - Tm) * dlogR
        inc[b] = params[_DT_MIN] * math.exp(lr)
        XN[g, 1] = X[g, 1] + inc[b]
    if not jac:
        return
    Wout = _mat(w, layout, _WOUT)
    wl = Wout.shape[1]
    # The MLP's outputs only: the first nc rows of each state (the parameter states'
    # rows are the identity of Jdir).
    D = np.empty((m * nc, wl))
    hl = acts[L - 1]
    for b in range(m):
        for j in range(wl):
            sj = 1.0 - hl[b, j] * hl[b, j]
            for r in range(nc):
                D[b * nc + r, j] = Wout[r, j] * sj
    for k in range(L - 2, -1, -1):
        E = np.dot(D, _mat(w, layout, _WH, k))
        hk = acts[k]
        mk = E.shape[1]
        for b in range(m):
            for i in range(mk):
                si = 1.0 - hk[b, i] * hk[b, i]
                for r in range(nc):
                    E[b * nc + r, i] *= si
        D = E
    Jc = np.dot(D, _mat(w, layout, _A1JH))
    Jdir = _mat(w, layout, _JDIR)
    i_r = int(params[_I_DR])
    for b in range(m):
        g = i0 + b
        for r in range(nc):
            for c in range(n + 1):
                J[g, r, c] = Jc[b * nc + r, c] + Jdir[r, c]
        for r in range(nc, n):
            for c in range(n + 1):
                J[g, r, c] = Jdir[r, c]
        if params[_DOSE_IN] != 0.0:
            sc = 1.0 / (X[g, 1] + params[_EPS])
            for r in range(n):
                J[g, r, 1] *= sc
        if i_a >= 0:  # T and z rows: e_r + (1 + d_alpha) d inc + inc e_dalpha
            sa = 1.0 + X[g, i_a]
            for r in range(nc):
                if r != 1:
                    for c in range(n + 1):
                        J[g, r, c] *= sa
                    J[g, r, r] += 1.0
                    J[g, r, i_a] += O[b, r]
        # Dose row: inc * (d lr - logR/2 (e_T + d T_next) + g_R e_dR) + e_CEM.
        for c in range(n + 1):
            J[g, 1, c] = inc[b] * (J[g, 1, c] + a_half[b] * J[g, 0, c])
        J[g, 1, 0] += a_half[b] * inc[b]
        J[g, 1, 1] += 1.0
        if i_r >= 0:
            J[g, 1, i_r] += inc[b] * g_R[b]


@numba.njit(**_JIT)
def batch_serial(
    X: FloatArray,
    U: FloatArray,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    XN: FloatArray,
    J: FloatArray,
    jac: bool,
) -> None:
    """``XN (N, n)`` and, with ``jac``, ``J (N, n, n + 1)`` of a batch, chunk after chunk."""
    N = X.shape[0]
    for i0 in range(0, N, CHUNK):
        _chunk(X, U, w, layout, params, XN, J, jac, i0, min(CHUNK, N - i0))


@numba.njit(cache=True, parallel=True)
def batch_parallel(
    X: FloatArray,
    U: FloatArray,
    w: FloatArray,
    layout: NDArray[np.int64],
    params: FloatArray,
    XN: FloatArray,
    J: FloatArray,
    jac: bool,
) -> None:
    """:func:`batch_serial` with the chunks spread over numba's threads.

    The chunks are the same whatever the thread count, so are the results, bit for bit.
    """
    N = X.shape[0]
    n_chunks = (N + CHUNK - 1) // CHUNK
    for c in numba.prange(n_chunks):
        i0 = c * CHUNK
        _chunk(X, U, w, layout, params, XN, J, jac, i0, min(CHUNK, N - i0))


@numba.njit(cache=True, error_model="numpy")
def process_noise_batch(d: FloatArray, Q0: FloatArray, q_rel: float, q_abs2: float) -> FloatArray:
    """``Q (N, n, n)``: ``Q0`` with the dose entry ``(q_rel d_i)^2 + q_abs2`` per state.

    ``d (N,)`` are the predicted dose increments. The arithmetic of
    :meth:`nss.noise.ProcessNoise.matrix` (no fused multiply-add), in one pass.
    """
    N, n = d.shape[0], Q0.shape[0]
    Q = np.empty((N, n, n))
    for i in range(N):
        for r in range(n):
            for c in range(n):
                Q[i, r, c] = Q0[r, c]
        q = q_rel * d[i]
        Q[i, 1, 1] = q * q + q_abs2
    return Q
