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

__all__ = ["advance", "normalise_moments", "uniform_weights"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_JIT = {"cache": True, "error_model": "numpy"}
_LOG2 = math.log(2.0)
_LOG_2PI = math.log(2.0 * math.pi)
_SQRT3 = math.sqrt(3.0)
#: The running product of the likelihood's normalising terms is logged before it
#: leaves this range (each term is at least floor^2 and far below 1e50).
_TINY, _HUGE = 1e-250, 1e250


@numba.njit(**_JIT)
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
    S = k_end - k0 + 1
    keep = T_out.shape[-1] > 0
    has_u = uniform.shape[0] > 0
    has_g = gaussian.shape[0] > 0
    h_scale = _SQRT3 * sigma
    zero_ok = _SQRT3 * sigma * floor
    f2 = floor * floor
    # Each reading's log density has a term -log(c^2 + f^2) / 2: the product of the
    # (c^2 + f^2) is kept and its log taken only where a sum is wanted (or the
    # product leaves [_TINY, _HUGE]), one log per chunk instead of one per step.
    log_u = -(math.log(h_scale) + _LOG2)  # the uniform law's other term
    log_g = -0.5 * (math.log(sigma * sigma) + _LOG_2PI)  # the Gaussian law's
    n_obs = np.cumsum(obs[k0 : k_end + 1])
    for a in range(n1):
        for r in range(n2):
            lnR = ln_R[a, r]
            for d in range(n3):
                off = delta[a, r, d]
                T_prev = 0.0
                if k0 > 0:
                    T_prev = T37[a, k0 - 1] + off * (1.0 - unit[a, k0 - 1])
                c0 = cem[a, r, d]
                dose = 0.0  # accumulated from zero, then the carry added (numpy's order)
                log_h = 0.0  # the sum of log(c^2 + f^2) flushed so far
                prod = 1.0  # and the product of the terms since
                ulo = -np.inf
                uhi = np.inf
                gA = gB = gQ = 0.0
                for s in range(S):
                    k = k0 + s
                    T = T37[a, k] + off * (1.0 - unit[a, k])
                    if k > 0:
                        x = (T_prev + T) * -0.5 + breakpoint_C
                        x *= lnR if x <= 0.0 else ln_R_low
                        dose += math.exp(x) * dt_min
                    T_prev = T
                    c = dose + c0
                    if obs[k]:
                        yk = y[k]
                        h2 = c * c + f2
                        prod *= h2
                        if not _TINY < prod < _HUGE:
                            log_h += math.log(prod)
                            prod = 1.0
                        if has_u:
                            if c == 0.0:
                                if not abs(yk) <= zero_ok:  # consistent with no shift
                                    ulo = np.inf
                                    uhi = -np.inf
                            else:
                                inv = 1.0 / c
                                ratio = yk * inv - 1.0
                                half = math.sqrt(h2) * h_scale * inv
                                ulo = max(ulo, ratio - half)
                                uhi = min(uhi, ratio + half)
                        if has_g:
                            w = 1.0 / (h2 * sigma * sigma)
                            res = yk - c
                            wc = w * c
                            gA += wc * c
                            gB += wc * res
                            gQ += w * res * res
                    if keep:
                        T_out[a, r, d, s] = T
                        cem_out[a, r, d, s] = c
                        half_log = -0.5 * (log_h + math.log(prod))
                        if has_u:
                            ub = half_log + n_obs[s] * log_u
                            uniform_out[0, a, r, d, s] = ub + uniform[0, a, r, d]
                            uniform_out[1, a, r, d, s] = max(ulo, uniform[1, a, r, d])
                            uniform_out[2, a, r, d, s] = min(uhi, uniform[2, a, r, d])
                        if has_g:
                            gb = half_log + n_obs[s] * log_g
                            gaussian_out[0, a, r, d, s] = gb + gaussian[0, a, r, d]
                            gaussian_out[1, a, r, d, s] = gA + gaussian[1, a, r, d]
                            gaussian_out[2, a, r, d, s] = gB + gaussian[2, a, r, d]
                            gaussian_out[3, a, r, d, s] = gQ + gaussian[3, a, r, d]
                cem[a, r, d] = dose + c0
                half_log = -0.5 * (log_h + math.log(prod))
                n_all = n_obs[S - 1] if S > 0 else 0
                if has_u:
                    uniform[0, a, r, d] += half_log + n_all * log_u
                    uniform[1, a, r, d] = max(ulo, uniform[1, a, r, d])
                    uniform[2, a, r, d] = min(uhi, uniform[2, a, r, d])
                if has_g:
                    gaussian[0, a, r, d] += half_log + n_all * log_g
                    gaussian[1, a, r, d] += gA
                    gaussian[2, a, r, d] += gB
                    gaussian[3, a, r, d] += gQ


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


@numba.njit(**_JIT)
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
        with no finite weight has all-zero weights).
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
                    w = math.exp(p[a, r, d, s] - top[s])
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
