"""Compiled (numba) loops of the continuous Bayes posterior's grids (:mod:`studies.bayes`).

A grid of the continuous posterior holds a few thousand nodes ``(d_alpha, d_R,
delta)``, and a 300-step run takes 7-10 million node-steps through them (each new
grid first catches up on the earlier readings). In numpy every node-step went
through some sixty whole-array operations and their temporaries; here each is one
pass:

- :func:`advance`: the target temperature, the trapezoid CEM43 and the
  likelihood's cumulative sufficient statistics of either law, node by node along
  the steps, carried from one call to the next;
- :func:`uniform_weights`: under the uniform law, the log weights with the
  consistent shifts averaged over each node's cell (the walls of the consistent
  set, see :func:`uniform_weights`), and the shift's conditional moments;
- :func:`gaussian_weights`: under the Gaussian law, the log weights with the
  shift integrated out (a truncated normal integral), and its conditional moments;
- :func:`normalise_moments`: the weights normalised per step (log-sum-exp), and
  the posterior's moments and marginals from them.

The arithmetic is that of the numpy formulas they replace (sums accumulate from
zero and then add what was carried), but for the likelihood's normalising terms,
whose logs are taken of their products, so results agree to rounding
(``tests/studies/test_bayes_kernels.py``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "advance",
    "exp_values",
    "gaussian_weights",
    "log_values",
    "normalise_moments",
    "uniform_weights",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_JIT = {"cache": True, "error_model": "numpy"}
_FAST = {**_JIT, "fastmath": {"contract"}}
_LOG2 = math.log(2.0)
_LOG_2PI = math.log(2.0 * math.pi)
_SQRT3 = math.sqrt(3.0)
#: The running product of the likelihood's normalising terms is logged before it
#: leaves this range (each term is at least floor^2, and below 1e150 for doses below
#: 1e75 min).
_TINY, _HUGE = 1e-150, 1e150
_LOG2E = 1.4426950408889634
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10


@numba.njit(inline="always", **_FAST)
def _exp(x: float) -> float:
    """``exp(x)`` without branches or calls, so that loops over it vectorise.

    Range reduction ``x = k ln 2 + r`` (``|r| <= ln 2 / 2``), the Taylor series of
    ``e^r`` to ``r^13`` (truncation below 1e-17 relative), ``2^k`` from the bits of
    ``|k|``; ``x`` is clipped to [-708, 709] (the normal range). Measured within 1
    ulp of ``math.exp`` (``tests/studies/test_bayes_kernels.py``).
    """
    x = min(max(x, -708.0), 709.0)
    k = np.floor(x * _LOG2E + 0.5)
    r = (x - k * _LN2_HI) - k * _LN2_LO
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
    a = np.int64(abs(k))
    s = 2.0 if a & 1 else 1.0
    s *= 4.0 if a & 2 else 1.0
    s *= 16.0 if a & 4 else 1.0
    s *= 256.0 if a & 8 else 1.0
    s *= 65536.0 if a & 16 else 1.0
    s *= 4294967296.0 if a & 32 else 1.0
    s *= 1.8446744073709552e19 if a & 64 else 1.0
    s *= 3.402823669209385e38 if a & 128 else 1.0
    s *= 1.157920892373162e77 if a & 256 else 1.0
    s *= 1.3407807929942597e154 if a & 512 else 1.0
    return p * s if k >= 0.0 else p / s


#: fdlibm's log: the coefficients of ``log(1 + f) = 2 s + s R(s^2)``, ``s = f / (2 + f)``.
_LG = (
    6.666666666666735130e-01,
    3.999999999940941908e-01,
    2.857142874366239149e-01,
    2.222219843214978396e-01,
    1.818357216161805012e-01,
    1.531383769920937332e-01,
    1.479819860511658591e-01,
)
_MANTISSA = 0x000FFFFFFFFFFFFF
_ONE_BITS = 0x3FF0000000000000
_SQRT2 = math.sqrt(2.0)
_MIN_NORMAL = 2.2250738585072014e-308


@numba.njit(**_FAST)
def log_values(x: FloatArray, out: FloatArray, mantissa: FloatArray) -> None:
    """``log`` of every value of ``x (N,)`` into ``out``, in loops that vectorise.

    fdlibm's algorithm (``e_log.c``): ``x = 2^k m`` with ``m`` in ``[sqrt(1/2),
    sqrt(2))`` read from the bits of ``x``, ``log m`` by its rational form; within 1
    ulp of ``math.log`` (``tests/studies/test_bayes_kernels.py``). Values that are
    not positive normal numbers (0, subnormal, negative, inf, NaN) take ``math.log``.
    ``mantissa (N,)`` is scratch.
    """
    n = x.shape[0]
    bits = x.view(np.int64)
    m_bits = mantissa.view(np.int64)
    for j in range(n):
        b = bits[j]
        out[j] = np.float64((b >> 52) - 1023)  # the exponent, for now
        m_bits[j] = (b & _MANTISSA) | _ONE_BITS
    lg1, lg2, lg3, lg4, lg5, lg6, lg7 = _LG
    for j in range(n):
        m = mantissa[j]
        k = out[j]
        big = m > _SQRT2
        m = 0.5 * m if big else m
        k = k + 1.0 if big else k
        f = m - 1.0
        s = f / (2.0 + f)
        z = s * s
        w = z * z
        t1 = w * (lg2 + w * (lg4 + w * lg6))
        t2 = z * (lg1 + w * (lg3 + w * (lg5 + w * lg7)))
        hfsq = 0.5 * f * f
        out[j] = k * _LN2_HI - ((hfsq - (s * (hfsq + t2 + t1) + k * _LN2_LO)) - f)
    for j in range(n):
        if not _MIN_NORMAL <= x[j] < np.inf:
            out[j] = math.log(x[j])


@numba.njit(**_FAST)
def exp_values(x: FloatArray, out: FloatArray) -> None:
    """:func:`_exp` of every value of ``x (N,)`` into ``out`` (for its tests)."""
    for i in range(x.shape[0]):
        out[i] = _exp(x[i])


@numba.njit(**_FAST)
def advance(
    T37: FloatArray,
    unit: FloatArray,
    delta: FloatArray,
    ln_R: FloatArray,
    ln_R_low: float,
    breakpoint_C: float,
    dt_min: float,
    k0: int,
    k_end: int,
    y: FloatArray,
    obs: BoolArray,
    sigma: float,
    floor: float,
    cem: FloatArray,
    uniform: FloatArray,
    gaussian: FloatArray,
    T_out: FloatArray,
    cem_out: FloatArray,
    uniform_out: FloatArray,
    gaussian_out: FloatArray,
) -> None:
    """Take the readings of steps ``k0 .. k_end`` at every node, in place.

    Parameters
    ----------
    T37, unit
        Nominal-body temperature and unit-step response of each ``d_alpha``
        value (C), (n1, K + 1).
    delta
        Every node's body offset (C), (n1, n2, n3).
    ln_R
        ``log R_high`` of each ``(d_alpha, d_R)`` pair, (n1, n2).
    ln_R_low, breakpoint_C, dt_min
        CEM43's ``log R_low``, its breakpoint (C) and the step (min).
    k0, k_end
        The first step not yet taken (0 for a new grid) and the last to take.
    y, obs
        Readings (0 where missing) and which were taken, (K + 1,).
    sigma, floor
        The likelihood's relative noise sd and dose floor (min).
    cem
        Every node's dose at step ``k0 - 1`` (n1, n2, n3), updated to ``k_end``.
    uniform, gaussian
        The carried statistics of the uniform law ``(base, lo, hi)`` and of the
        Gaussian law ``(base, A, B, Q)`` at step ``k0 - 1``, (3 or 4, n1, n2, n3),
        updated to ``k_end``; a law not carried has a leading axis of 0.
    T_out, cem_out, uniform_out, gaussian_out
        The temperature, dose and statistics at every step taken,
        (..., n1, n2, n3, k_end - k0 + 1); a last axis of 0 keeps none.
    """
    n1, n2, n3 = delta.shape
    J = n2 * n3  # the (d_R, delta) nodes of one d_alpha value: the vectorised axis
    S = k_end - k0 + 1
    S_out = T_out.shape[-1]
    keep = S_out > 0
    n_u, n_g = uniform.shape[0], gaussian.shape[0]
    h_scale = _SQRT3 * sigma
    zero_ok = _SQRT3 * sigma * floor
    var_scale = sigma * sigma
    f2 = floor * floor
    # Each reading's log density has a term -log(c^2 + f^2) / 2: the product of the
    # (c^2 + f^2) is kept and its log taken only where a sum is wanted (or the
    # product leaves [_TINY, _HUGE]).
    log_u = -(math.log(h_scale) + _LOG2)  # the uniform law's other term
    log_g = -0.5 * (math.log(var_scale) + _LOG_2PI)  # the Gaussian law's
    off_all = delta.reshape(n1, J)
    c0_all = cem.reshape(n1, J)
    uni = uniform.reshape(n_u, n1, J)
    gau = gaussian.reshape(n_g, n1, J)
    T_o = T_out.reshape(n1, J, S_out)
    c_o = cem_out.reshape(n1, J, S_out)
    u_o = uniform_out.reshape(n_u, n1, J, S_out)
    g_o = gaussian_out.reshape(n_g, n1, J, S_out)
    lnR, T_prev, dose = np.empty(J), np.empty(J), np.empty(J)
    prod, log_h = np.empty(J), np.empty(J)
    ulo, uhi = np.empty(J), np.empty(J)
    gA, gB, gQ = np.empty(J), np.empty(J), np.empty(J)
    logs, scratch = np.empty(J), np.empty(J)
    for a in range(n1):
        off, c0 = off_all[a], c0_all[a]
        for j in range(J):
            lnR[j] = ln_R[a, j // n3]
        if k0 > 0:
            T_a, u_a = T37[a, k0 - 1], 1.0 - unit[a, k0 - 1]
            for j in range(J):
                T_prev[j] = T_a + off[j] * u_a
        dose[:] = 0.0  # accumulated from zero, then the carry added (numpy's order)
        prod[:] = 1.0
        log_h[:] = 0.0
        ulo[:] = -np.inf
        uhi[:] = np.inf
        gA[:] = 0.0
        gB[:] = 0.0
        gQ[:] = 0.0
        n_seen = 0
        for s in range(S):
            k = k0 + s
            T_a, u_a = T37[a, k], 1.0 - unit[a, k]
            if k > 0:
                for j in range(J):
                    T = T_a + off[j] * u_a
                    x = (T_prev[j] + T) * -0.5 + breakpoint_C
                    x *= lnR[j] if x <= 0.0 else ln_R_low
                    dose[j] += _exp(x) * dt_min
                    T_prev[j] = T
            else:
                for j in range(J):
                    T_prev[j] = T_a + off[j] * u_a
            if obs[k]:
                n_seen += 1
                yk = y[k]
                for j in range(J):
                    c = dose[j] + c0[j]
                    prod[j] *= c * c + f2
                if n_u > 0 and k == 0:  # a dose that may be 0
                    for j in range(J):
                        c = dose[j] + c0[j]
                        if c == 0.0:
                            if not abs(yk) <= zero_ok:  # consistent with no shift
                                ulo[j] = np.inf
                                uhi[j] = -np.inf
                        else:
                            ratio = yk / c - 1.0
                            half = math.sqrt(c * c + f2) * h_scale / c
                            ulo[j] = max(ulo[j], ratio - half)
                            uhi[j] = min(uhi[j], ratio + half)
                elif n_u > 0:  # after step 0 every dose is positive
                    for j in range(J):
                        c = dose[j] + c0[j]
                        inv = 1.0 / c
                        ratio = yk * inv - 1.0
                        half = math.sqrt(c * c + f2) * h_scale * inv
                        ulo[j] = max(ulo[j], ratio - half)
                        uhi[j] = min(uhi[j], ratio + half)
                if n_g > 0:
                    for j in range(J):
                        c = dose[j] + c0[j]
                        w = 1.0 / ((c * c + f2) * var_scale)
                        res = yk - c
                        wc = w * c
                        gA[j] += wc * c
                        gB[j] += wc * res
                        gQ[j] += w * res * res
                if keep:  # every product's log, for the statistics kept at this step
                    log_values(prod, logs, scratch)
                    for j in range(J):
                        log_h[j] += logs[j]
                        prod[j] = 1.0
                else:
                    for j in range(J):
                        if not _TINY < prod[j] < _HUGE:
                            log_h[j] += math.log(prod[j])
                            prod[j] = 1.0
            if keep:  # every product was logged at this step
                for j in range(J):
                    T_o[a, j, s] = T_prev[j]
                    c_o[a, j, s] = dose[j] + c0[j]
                    half_log = -0.5 * log_h[j]
                    if n_u > 0:
                        u_o[0, a, j, s] = half_log + n_seen * log_u + uni[0, a, j]
                        u_o[1, a, j, s] = max(ulo[j], uni[1, a, j])
                        u_o[2, a, j, s] = min(uhi[j], uni[2, a, j])
                    if n_g > 0:
                        g_o[0, a, j, s] = half_log + n_seen * log_g + gau[0, a, j]
                        g_o[1, a, j, s] = gA[j] + gau[1, a, j]
                        g_o[2, a, j, s] = gB[j] + gau[2, a, j]
                        g_o[3, a, j, s] = gQ[j] + gau[3, a, j]
        for j in range(J):
            c0[j] += dose[j]
            half_log = -0.5 * (log_h[j] + math.log(prod[j]))
            if n_u > 0:
                uni[0, a, j] += half_log + n_seen * log_u
                uni[1, a, j] = max(ulo[j], uni[1, a, j])
                uni[2, a, j] = min(uhi[j], uni[2, a, j])
            if n_g > 0:
                gau[0, a, j] += half_log + n_seen * log_g
                gau[1, a, j] += gA[j]
                gau[2, a, j] += gB[j]
                gau[3, a, j] += gQ[j]


@numba.njit(inline="always", **_JIT)
def _minmod_sq(back: float, ahead: float) -> float:
    """The square of the smaller one-sided change, 0 at a crest."""
    if back * ahead <= 0.0:
        return 0.0
    change = back if abs(back) < abs(ahead) else ahead
    return change * change


@numba.njit(**_JIT)
def uniform_weights(
    stats: FloatArray,
    log_prior: FloatArray,
    s_lo: float,
    s_hi: float,
    far: float,
    log_w: FloatArray,
    s_mean: FloatArray,
    s_var: FloatArray,
) -> None:
    """Uniform law: every node's log weight and the shift's conditional moments, per step.

    The length of consistent shifts ``l(theta) = min hi - max lo`` (within the
    shift's range) varies smoothly across a cell, but the weight
    ``exp(base) l_+`` has a kink where ``l`` crosses 0, the wall of the set of
    parameters consistent with every reading, and the midpoint rule resolves a
    wall poorly (with the shift known, ``s_lo == s_hi``, the weight is
    ``exp(base)`` times the indicator of the margin ``min(hi - s, s - lo) >= 0``,
    a jump). Taking ``l`` (the margin) linear across the cell, its change along
    each axis the smaller of the one-sided differences to the neighbouring nodes
    (none at a crest: a kink inside the set is not smoothed), and the cell's
    spread along its gradient as uniform of equal variance (width ``w``), the
    cell's average of ``l_+`` is ``l`` for ``l >= w / 2``, 0 for ``l <= -w / 2``
    and ``(l + w / 2)^2 / (2 w)`` between (of the indicator,
    ``clip(l / w + 1 / 2, 0, 1)``). ``exp(base)`` stays at the node's value.

    Parameters
    ----------
    stats
        ``(base, lo, hi)`` at each node and step, (3, n1, n2, n3, S).
    log_prior
        Every node's log prior weight, (n1, n2, n3).
    s_lo, s_hi
        The shift's range.
    far
        A margin this wide is as good as any wider (no infinities).
    log_w, s_mean, s_var
        Outputs, (n1, n2, n3, S): the log weight (``-inf`` where no shift is
        consistent), the shift's conditional mean and variance.
    """
    _, n1, n2, n3, S = stats.shape
    known = s_lo == s_hi
    length = np.empty((n1, n2, n3, S))
    for a in range(n1):
        for r in range(n2):
            for d in range(n3):
                for s in range(S):
                    lo = stats[1, a, r, d, s]
                    hi = stats[2, a, r, d, s]
                    lo_in = max(lo, s_lo)
                    hi_in = min(hi, s_hi)
                    span = hi_in - lo_in
                    ok = span >= 0.0 if known else span > 0.0
                    s_mean[a, r, d, s] = 0.5 * (lo_in + hi_in)
                    s_var[a, r, d, s] = span * span / 12.0 if ok else 0.0
                    m = min(hi - s_lo, s_lo - lo) if known else span
                    length[a, r, d, s] = min(max(m, -far), far)
    for a in range(n1):
        for r in range(n2):
            for d in range(n3):
                for s in range(S):
                    m = length[a, r, d, s]
                    var = 0.0
                    if n1 > 1:
                        back = m - length[a - 1, r, d, s] if a > 0 else length[1, r, d, s] - m
                        ahead = length[a + 1, r, d, s] - m if a < n1 - 1 else back
                        var += _minmod_sq(back, ahead)
                    if n2 > 1:
                        back = m - length[a, r - 1, d, s] if r > 0 else length[a, 1, d, s] - m
                        ahead = length[a, r + 1, d, s] - m if r < n2 - 1 else back
                        var += _minmod_sq(back, ahead)
                    if n3 > 1:
                        back = m - length[a, r, d - 1, s] if d > 0 else length[a, r, 1, s] - m
                        ahead = length[a, r, d + 1, s] - m if d < n3 - 1 else back
                        var += _minmod_sq(back, ahead)
                    w = math.sqrt(var)
                    if w > 0.0:
                        t = m / w
                        if known:
                            ramp = min(max(t + 0.5, 0.0), 1.0)
                        elif t >= 0.5:
                            ramp = m
                        elif t <= -0.5:
                            ramp = 0.0
                        else:
                            ramp = 0.5 * w * (t + 0.5) ** 2
                    elif known:
                        ramp = 1.0 if m >= 0.0 else 0.0
                    else:
                        ramp = m if m >= 0.0 else 0.0
                    lw = -np.inf
                    if ramp > 0.0:
                        lw = stats[0, a, r, d, s] + math.log(ramp) + log_prior[a, r, d]
                    log_w[a, r, d, s] = lw


_SQRT1_2 = math.sqrt(0.5)
#: A shift range this many of the likelihood's sds beyond its peak on both sides holds
#: all of it (to rounding).
_FAR_Z = 10.0
_LOG_SQRT_2PI = 0.5 * _LOG_2PI


@numba.njit(inline="always", **_JIT)
def _log_ndtr(x: float) -> float:
    """``log Phi(x)``, accurate in both tails (as ``scipy.special.log_ndtr``).

    ``log(erfc(-x / sqrt 2) / 2)`` down to ``x = -20``, below it the asymptotic
    series ``-x^2 / 2 - log(-x) - log sqrt(2 pi) + log(1 + sum_k (-1)^k (2k-1)!! /
    x^(2k))`` (its terms fall below 1e-17 of the sum by the tenth); above ``x = 0``
    ``log1p(-erfc(x / sqrt 2) / 2)``.
    """
    if x > 0.0:
        return math.log1p(-0.5 * math.erfc(x * _SQRT1_2))
    if x > -20.0:
        return math.log(0.5 * math.erfc(-x * _SQRT1_2))
    inv2 = 1.0 / (x * x)
    term = 1.0
    total = 1.0
    for k in range(1, 12):
        term *= -(2.0 * k - 1.0) * inv2
        total += term
    return -0.5 * x * x - math.log(-x) - _LOG_SQRT_2PI + math.log(total)


@numba.njit(inline="always", **_JIT)
def _beyond_end(t: float) -> tuple[float, float]:
    """A normal truncated ``t`` sds before its mean: its mean's and variance's distances.

    For ``x ~ N(0, 1)`` restricted to ``x <= -t`` (``t`` large), ``E[-t - x] = eps``
    and ``Var x = eps (c - eps)`` with ``eps = 1 / (t + c)``, ``c = 2 / (t + 3 / (t +
    ...))``: the Mills ratio's continued fraction, free of the cancellation of the
    closed form (``phi(t) / Phi(-t) - t`` is ``t`` times smaller than either term).
    """
    c = 0.0
    for k in range(40, 1, -1):
        c = k / (t + c)
    eps = 1.0 / (t + c)
    return eps, eps * (c - eps)


@numba.njit(**_JIT)
def gaussian_weights(
    stats: FloatArray,
    log_prior: FloatArray,
    s_lo: float,
    s_hi: float,
    log_w: FloatArray,
    s_mean: FloatArray,
    s_var: FloatArray,
) -> None:
    """Gaussian law: every node's log weight, the shift integrated out, per step.

    ``log L(s) = base - (Q - 2 B s + A s^2) / 2`` is Gaussian in ``s``: its integral
    over ``[s_lo, s_hi]`` is a truncated normal's, and the shift's conditional
    moments are that truncated normal's (``A = 0``, no reading of a dose yet, leaves
    the shift uniform over its range; ``s_lo == s_hi`` evaluates ``L`` at the one
    shift). A likelihood peaking far beyond an end of the range (a node whose doses
    are far from the readings') takes the one-sided tail's moments
    (:func:`_beyond_end`).

    Parameters
    ----------
    stats
        ``(base, A, B, Q)`` at each node and step, (4, n1, n2, n3, S).
    log_prior
        Every node's log prior weight, (n1, n2, n3).
    s_lo, s_hi
        The shift's range.
    log_w, s_mean, s_var
        Outputs, (n1, n2, n3, S): the log weight, the shift's conditional mean and
        variance.
    """
    _, n1, n2, n3, S = stats.shape
    known = s_lo == s_hi
    log_span = math.log(s_hi - s_lo) if not known else 0.0
    flat_var = (s_hi - s_lo) ** 2 / 12.0
    for a in range(n1):
        for r in range(n2):
            for d in range(n3):
                lp = log_prior[a, r, d]
                for s in range(S):
                    A = stats[1, a, r, d, s]
                    B = stats[2, a, r, d, s]
                    c0 = stats[0, a, r, d, s] - 0.5 * stats[3, a, r, d, s]
                    if known:
                        log_w[a, r, d, s] = c0 + s_lo * (B - 0.5 * s_lo * A) + lp
                        s_mean[a, r, d, s] = s_lo
                        s_var[a, r, d, s] = 0.0
                        continue
                    if not A > 0.0:
                        log_w[a, r, d, s] = c0 + log_span + lp
                        s_mean[a, r, d, s] = 0.5 * (s_lo + s_hi)
                        s_var[a, r, d, s] = flat_var
                        continue
                    m = B / A  # the likelihood's peak in s; A is its precision
                    root = math.sqrt(A)
                    alpha = (s_lo - m) * root
                    beta = (s_hi - m) * root
                    if alpha < -_FAR_Z and beta > _FAR_Z:
                        # the range holds the whole likelihood: Z = 1 and phi = 0 to
                        # rounding (Phi(-10) = 8e-24, phi(10) = 8e-23)
                        log_w[a, r, d, s] = c0 + 0.5 * B * m + _LOG_SQRT_2PI - math.log(root) + lp
                        s_mean[a, r, d, s] = m
                        s_var[a, r, d, s] = 1.0 / A
                        continue
                    if alpha > 0.0:  # upper tail: Phi(b) - Phi(a) = Phi(-a) - Phi(-b)
                        lo, hi = -beta, -alpha
                    else:
                        lo, hi = alpha, beta
                    l_hi = _log_ndtr(hi)
                    log_z = l_hi + math.log1p(-math.exp(_log_ndtr(lo) - l_hi))
                    log_w[a, r, d, s] = (
                        c0 + 0.5 * B * m + _LOG_SQRT_2PI - math.log(root) + log_z + lp
                    )
                    # Beyond one end by over _FAR_Z sds with the other end's density
                    # e^-40 of it: the one-sided tail, without the cancellation.
                    if beta < -_FAR_Z and alpha * alpha - beta * beta > 80.0:
                        eps, var = _beyond_end(-beta)
                        s_mean[a, r, d, s] = s_hi - eps / root
                        s_var[a, r, d, s] = var / A
                        continue
                    if alpha > _FAR_Z and beta * beta - alpha * alpha > 80.0:
                        eps, var = _beyond_end(alpha)
                        s_mean[a, r, d, s] = s_lo + eps / root
                        s_var[a, r, d, s] = var / A
                        continue
                    phi_a = math.exp(-0.5 * alpha * alpha - _LOG_SQRT_2PI - log_z)
                    phi_b = math.exp(-0.5 * beta * beta - _LOG_SQRT_2PI - log_z)
                    mean = m + (phi_a - phi_b) / root
                    s_mean[a, r, d, s] = min(max(mean, s_lo), s_hi)
                    var = (1.0 + alpha * phi_a - beta * phi_b - (phi_a - phi_b) ** 2) / A
                    s_var[a, r, d, s] = max(var, 0.0)


@numba.njit(**_FAST)
def normalise_moments(
    p: FloatArray,
    T: FloatArray,
    cem: FloatArray,
    s_m: FloatArray,
    s_v: FloatArray,
    moments: FloatArray,
    marginals: FloatArray,
    pairs: FloatArray,
) -> None:
    """Normalise the weights per step and take the posterior's moments, in place.

    Parameters
    ----------
    p
        Log weights at every node and step, (n1, n2, n3, S); on return the
        normalised weights (each step scaled by its largest weight first; a step
        with no finite weight has all-zero weights). A weight below ``e^-708`` of
        its step's largest is taken as ``e^-708`` of it (:func:`_exp`), one of
        ``-inf`` as 0.
    T, cem, s_m, s_v
        Each node's temperature, dose, and the shift's conditional mean and
        variance, (n1, n2, n3, S).
    moments
        Output (7, S): the means and variances of ``T``, the dose and the shift,
        and the total weight before normalising (0: the step is empty).
    marginals
        Output (3, max n, S): each axis' marginal weights (the first ``n_j`` rows).
    pairs
        Output (3, max n, max n, S): the pairs' marginals, axes (0, 1), (0, 2) and (1, 2).
    """
    n1, n2, n3, S = p.shape
    top = np.full(S, -np.inf)
    for a in range(n1):
        for r in range(n2):
            for d in range(n3):
                for s in range(S):
                    top[s] = max(top[s], p[a, r, d, s])
    for s in range(S):
        if not np.isfinite(top[s]):
            top[s] = 0.0
    total = np.zeros(S)
    for a in range(n1):
        for r in range(n2):
            for d in range(n3):
                for s in range(S):
                    lw = p[a, r, d, s]
                    w = _exp(lw - top[s]) if lw > -np.inf else 0.0  # 0 stays 0
                    p[a, r, d, s] = w
                    total[s] += w
    norm = np.empty(S)
    for s in range(S):
        norm[s] = total[s] if total[s] != 0.0 else 1.0
    moments[:] = 0.0
    marginals[:] = 0.0
    pairs[:] = 0.0
    for a in range(n1):
        for r in range(n2):
            for d in range(n3):
                for s in range(S):
                    w = p[a, r, d, s] / norm[s]
                    p[a, r, d, s] = w
                    moments[0, s] += w * T[a, r, d, s]
                    moments[2, s] += w * cem[a, r, d, s]
                    moments[4, s] += w * s_m[a, r, d, s]
                    marginals[0, a, s] += w
                    marginals[1, r, s] += w
                    marginals[2, d, s] += w
                    pairs[0, a, r, s] += w
                    pairs[1, a, d, s] += w
                    pairs[2, r, d, s] += w
    for a in range(n1):
        for r in range(n2):
            for d in range(n3):
                for s in range(S):
                    w = p[a, r, d, s]
                    dT = T[a, r, d, s] - moments[0, s]
                    dc = cem[a, r, d, s] - moments[2, s]
                    ds = s_m[a, r, d, s] - moments[4, s]
                    moments[1, s] += w * dT * dT
                    moments[3, s] += w * dc * dc
                    moments[5, s] += w * (ds * ds + s_v[a, r, d, s])
    for s in range(S):
        moments[6, s] = total[s]
