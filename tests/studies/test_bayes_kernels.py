"""The continuous posterior's compiled loops against the numpy formulas they replace.

Each reference below is the whole-array numpy arithmetic the grids ran before the
loops were compiled (the dose of :func:`studies.bayes.family_doses`, the laws'
statistics of the discrete prior, the cell walls and the moments); the kernels
must give the same numbers to rounding, across chunks of steps carried from one
call to the next, with dropouts, a dose of zero and both laws. The Gaussian law's
shift integral, which replaced numpy's closed form (inaccurate far in the tails), is
checked against the integral at 50 digits.
"""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest
from scipy.special import log_ndtr

from studies import bayes_kernels
from studies.bayes import _FAR, _gaussian_stats, _shift_integral, _Stats, _uniform_stats

N1, N2, N3, K = 4, 3, 5, 60
BREAKPOINT_C, LN_R_LOW, DT_MIN = 43.0, math.log(0.25), 1.0 / 60.0
SIGMA, FLOOR = 0.2 / math.sqrt(3.0), 0.005


def _family(rng: np.random.Generator):
    """Random nominal responses heating through the breakpoint, offsets and dose constants."""
    t = np.arange(K + 1)
    T37 = 37.0 + 9.0 * (1.0 - np.exp(-t / 20.0))[None, :] * rng.uniform(0.8, 1.2, (N1, 1))
    unit = np.clip(1.0 - np.exp(-t / rng.uniform(15.0, 30.0, (N1, 1))), 0.0, 1.0)
    unit[:, 0] = 0.0
    delta = rng.normal(0.0, 0.5, (N1, N2, N3))
    ln_R = math.log(0.5) + np.log1p(rng.uniform(-0.3, 0.3, (N1, N2)))
    return T37, unit, delta, ln_R


def _reference(T37, unit, delta, ln_R, y, obs):
    """Temperatures, doses and both laws' statistics of every node, in numpy."""
    T = T37[:, None, None, :] + delta[..., None] * (1.0 - unit[:, None, None, :])
    x = T[..., :-1] + T[..., 1:]
    x *= -0.5
    x += BREAKPOINT_C
    x *= np.where(x <= 0.0, ln_R[:, :, None, None], LN_R_LOW)
    np.exp(x, out=x)
    x *= DT_MIN
    cem = np.zeros(T.shape)
    np.cumsum(x, axis=-1, out=cem[..., 1:])
    uni = _uniform_stats(cem, y, obs, SIGMA, FLOOR)
    gau = _gaussian_stats(cem, y, obs, SIGMA, FLOOR)
    return T, cem, np.stack((uni.base, uni.lo, uni.hi)), np.stack((gau.base, gau.A, gau.B, gau.Q))


def _run_kernel(T37, unit, delta, ln_R, y, obs, chunks, laws):
    """The kernel over consecutive chunks ``[(k0, k_end, keep)]``, kept outputs joined."""
    shape = delta.shape
    cem = np.zeros(shape)
    carry = {
        "uniform": np.zeros((3 if "uniform" in laws else 0, *shape)),
        "gaussian": np.zeros((4 if "gaussian" in laws else 0, *shape)),
    }
    if "uniform" in laws:
        carry["uniform"][1], carry["uniform"][2] = -np.inf, np.inf
    kept: dict[str, list[np.ndarray]] = {"T": [], "cem": [], "uniform": [], "gaussian": []}
    for k0, k_end, keep in chunks:
        S = k_end - k0 + 1 if keep else 0
        T_out, cem_out = np.empty((*shape, S)), np.empty((*shape, S))
        out = {law: np.empty((c.shape[0], *shape, S)) for law, c in carry.items()}
        bayes_kernels.advance(
            T37, unit, delta, ln_R, LN_R_LOW, BREAKPOINT_C, DT_MIN, k0, k_end, y, obs,
            SIGMA, FLOOR, cem, carry["uniform"], carry["gaussian"],
            T_out, cem_out, out["uniform"], out["gaussian"],
        )  # fmt: skip
        if keep:
            kept["T"].append(T_out)
            kept["cem"].append(cem_out)
            for law in out:
                kept[law].append(out[law])
    return {name: np.concatenate(parts, axis=-1) for name, parts in kept.items()}, cem, carry


@pytest.mark.parametrize("y0", [0.0005, 0.3])
@pytest.mark.parametrize("laws", [("uniform",), ("gaussian",), ("uniform", "gaussian")])
def test_advance_is_the_numpy_dose_and_statistics_across_chunks(laws, y0, rng):
    T37, unit, delta, ln_R = _family(rng)
    T, cem, uni, gau = _reference(T37, unit, delta, ln_R, np.zeros(K + 1), np.ones(K + 1, bool))
    # readings of one node's dose with a +-20 % error, dropouts, and a reading at
    # step 0 (dose 0) within the dose floor's noise of 0 (every shift explains it) or
    # beyond it (none does)
    y = cem[1, 2, 3] * (1.0 + rng.uniform(-0.2, 0.2, K + 1))
    y[0] = y0
    obs = rng.uniform(size=K + 1) > 0.2
    obs[0] = True
    y[~obs] = 0.0
    T, cem, uni, gau = _reference(T37, unit, delta, ln_R, y, obs)
    # a catch-up chunk kept nothing: the carried state must still be exact after it
    chunks = [(0, 9, True), (10, 29, False), (30, 30, True), (31, K, True)]
    got, cem_last, carry = _run_kernel(T37, unit, delta, ln_R, y, obs, chunks, laws)
    kept = np.r_[0:10, 30 : K + 1]
    np.testing.assert_allclose(got["T"], T[..., kept], rtol=1e-15, atol=0.0)  # FMA: an ulp
    np.testing.assert_allclose(got["cem"], cem[..., kept], rtol=1e-13, atol=0.0)
    np.testing.assert_allclose(cem_last, cem[..., -1], rtol=1e-13, atol=0.0)
    refs = {"uniform": uni, "gaussian": gau}
    for law in laws:
        want = refs[law]
        # the log densities' sums: the kernel takes logs of products, so rounding
        # differs at 1e-15 of their size
        np.testing.assert_allclose(got[law][0], want[0][..., kept], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[law][1:], want[1:][..., kept], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(carry[law][0], want[0][..., -1], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(carry[law][1:], want[1:][..., -1], rtol=1e-12, atol=1e-15)
    if "uniform" in laws:
        consistent = got["uniform"][1] <= got["uniform"][2]
        if y0 > 0.001:  # the reading at dose 0 is consistent with no shift
            assert not consistent.any()
        else:  # some nodes are consistent with every reading, some are not
            assert consistent[..., -1].any() and not consistent[..., -1].all()
    for law in {"uniform", "gaussian"} - set(laws):
        assert got[law].shape[0] == 0


def _reference_weights(stats, log_prior, s_lo, s_hi):
    """The cell walls and the shift's moments of the uniform law, in numpy."""
    base, lo, hi = stats
    lo_in, hi_in = np.maximum(lo, s_lo), np.minimum(hi, s_hi)
    span = hi_in - lo_in
    known = s_lo == s_hi
    ok = span >= 0.0 if known else span > 0.0
    s_mean, s_var = 0.5 * (lo_in + hi_in), np.where(ok, span * span / 12.0, 0.0)
    length = np.minimum(hi - s_lo, s_lo - lo) if known else span
    length = np.clip(length, -_FAR, _FAR)
    var = np.zeros(length.shape)
    for j in range(3):
        if length.shape[j] < 2:
            continue
        step = np.diff(length, axis=j)
        before = [(1, 0) if i == j else (0, 0) for i in range(4)]
        after = [(0, 1) if i == j else (0, 0) for i in range(4)]
        back, ahead = np.pad(step, before, mode="edge"), np.pad(step, after, mode="edge")
        change = np.where(np.abs(back) < np.abs(ahead), back, ahead)
        change[back * ahead <= 0.0] = 0.0
        var += change * change
    w = np.sqrt(var)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(w > 0, length / w, np.where(length >= 0, np.inf, -np.inf))
        if known:
            ramp = np.clip(t + 0.5, 0.0, 1.0)
        else:
            ramp = np.where(t >= 0.5, length, np.where(t <= -0.5, 0.0, 0.5 * w * (t + 0.5) ** 2))
        log_w = np.where(ramp > 0, base + np.log(np.where(ramp > 0, ramp, 1.0)), -np.inf)
    return log_w + log_prior[..., None], s_mean, s_var


@pytest.mark.parametrize("shift", [(-0.6, 0.6), (0.1, 0.1)])
@pytest.mark.parametrize("shape", [(6, 5, 4, 7), (1, 5, 1, 3), (6, 1, 2, 4)])
def test_uniform_weights_are_the_numpy_cell_walls(shift, shape, rng):
    centre = rng.normal(0.1, 0.15, shape)
    width = rng.uniform(-0.05, 0.3, shape)  # negative: no consistent shift at the node
    stats = np.stack((rng.normal(-50.0, 5.0, shape), centre - width, centre + width))
    stats[1].flat[::7] = -np.inf  # nodes without a reading yet
    stats[2].flat[::7] = np.inf
    log_prior = np.log(rng.uniform(0.0, 1.0, shape[:3]))
    log_prior.flat[0] = -np.inf  # a node outside the prior's ranges
    got = [np.empty(shape) for _ in range(3)]
    bayes_kernels.uniform_weights(stats, log_prior, *shift, _FAR, *got)
    want = _reference_weights(stats, log_prior, *shift)
    for g, w, name in zip(got, want, ("log_w", "s_mean", "s_var"), strict=True):
        finite = np.isfinite(w)
        np.testing.assert_array_equal(np.isfinite(g), finite, err_msg=name)
        np.testing.assert_array_equal(g[~finite], w[~finite], err_msg=name)
        np.testing.assert_allclose(g[finite], w[finite], rtol=1e-14, atol=1e-15, err_msg=name)
    assert np.isfinite(want[0]).any() and not np.isfinite(want[0]).all()


def _truncated_normal(base, A, B, Q, s_lo, s_hi):
    """``log int L ds`` over [s_lo, s_hi] and the shift's moments, at 50 digits (mpmath)."""
    with mp.workdps(50):
        base, A, B, Q = (mp.mpf(float(v)) for v in (base, A, B, Q))
        c0 = base - Q / 2
        if s_lo == s_hi:
            return float(c0 + s_lo * (B - s_lo * A / 2)), s_lo, 0.0
        if A == 0:
            return float(c0 + mp.log(s_hi - s_lo)), 0.5 * (s_lo + s_hi), (s_hi - s_lo) ** 2 / 12
        m, sd = B / A, 1 / mp.sqrt(A)
        a, b = (s_lo - m) / sd, (s_hi - m) / sd
        Z = mp.ncdf(b) - mp.ncdf(a) if a < 0 else mp.ncdf(-a) - mp.ncdf(-b)
        pa, pb = mp.npdf(a) / Z, mp.npdf(b) / Z
        log_w = c0 + B * m / 2 + mp.log(mp.sqrt(2 * mp.pi) * sd * Z)
        var = sd**2 * (1 + a * pa - b * pb - (pa - pb) ** 2)
        return float(log_w), float(m + sd * (pa - pb)), float(var)


@pytest.mark.parametrize("shift", [(-0.6, 0.6), (0.1, 0.1)])
@pytest.mark.parametrize("shape", [(6, 5, 4, 7), (1, 5, 1, 3)])
def test_gaussian_weights_are_the_truncated_normal_integral(shift, shape, rng):
    # The likelihood's peak m = B / A inside the range, near its ends and far beyond
    # them (there the closed form's moments cancel to a thousandth of their terms); its
    # sd 1 / sqrt(A) from far wider than the range (no dose yet) to 1e-4.
    A = 10.0 ** rng.uniform(-4.0, 8.0, shape)
    A.flat[::5] = 0.0  # nodes without a reading of a dose
    m = rng.choice([0.0, 0.3, -0.59, 0.61, 0.65, -2.0, 5.0], shape) + rng.normal(0, 0.01, shape)
    stats = np.stack(
        (rng.normal(-50.0, 5.0, shape), A, A * m, A * m * m + rng.uniform(0.0, 20.0, shape))
    )
    log_prior = np.log(rng.uniform(0.1, 1.0, shape[:3]))
    got = [np.empty(shape) for _ in range(3)]
    bayes_kernels.gaussian_weights(stats, log_prior, *shift, *got)
    want = np.empty((3, *shape))
    for idx in np.ndindex(shape):
        want[(slice(None), *idx)] = _truncated_normal(*stats[(slice(None), *idx)], *shift)
    want[0] += log_prior[..., None]
    # log L's peak, base - (Q - B^2 / A) / 2, cancels Q's digits; and in a far tail
    # log Z ~ -beta^2 / 2 carries beta's rounding: each to rounding of its terms
    rounding = 1e-15 * (np.abs(stats[0]) + stats[3] + np.abs(want[0])) + 1e-13
    assert np.all(np.abs(got[0] - want[0]) <= rounding)
    np.testing.assert_allclose(got[1], want[1], rtol=0.0, atol=1e-10, err_msg="s_mean")
    np.testing.assert_allclose(got[2], want[2], rtol=1e-6, atol=1e-17, err_msg="s_var")
    # studies.bayes's entry point for arrays of any shape is the kernel
    log_w, s_mean, s_var = _shift_integral(_Stats(*stats[:, 0]), shift)
    np.testing.assert_allclose(log_w, got[0][0] - log_prior[0, ..., None], rtol=1e-15)
    np.testing.assert_array_equal(s_mean, got[1][0])
    np.testing.assert_array_equal(s_var, got[2][0])


def test_the_log_normal_cdf_is_scipys_in_both_tails():
    x = np.concatenate([np.linspace(-60.0, 40.0, 20_001), [-20.0, np.nextafter(-20.0, 0.0), 0.0]])
    got = np.array([bayes_kernels._log_ndtr(v) for v in x])
    # scipy takes log Phi = -Phi(-x) above x = 6 (relative error Phi(-x) / 2 < 1e-9)
    np.testing.assert_allclose(got, log_ndtr(x), rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(got[x < 6.0], log_ndtr(x[x < 6.0]), rtol=3e-15, atol=0.0)


def test_normalise_moments_are_the_numpy_mixture_moments(rng):
    n1, n2, n3, S = 5, 4, 3, 6
    shape = (n1, n2, n3, S)
    log_w = rng.normal(-300.0, 3.0, shape)  # far below 0: the step's largest is taken out
    log_w[..., 2] = -np.inf  # a step with no consistent node: weights 0, not NaN
    log_w[0, 0, 0, 4] = -np.inf
    T, cem = rng.normal(45.0, 1.0, shape), rng.gamma(2.0, 3.0, shape)
    s_m, s_v = rng.normal(0.0, 0.2, shape), rng.uniform(0.0, 0.01, shape)
    n = max(n1, n2, n3)
    mom, marginals, pairs = np.empty((7, S)), np.empty((3, n, S)), np.empty((3, n, n, S))
    p = log_w.copy()
    bayes_kernels.normalise_moments(p, T, cem, s_m, s_v, mom, marginals, pairs)

    top = log_w.max(axis=(0, 1, 2))
    top[~np.isfinite(top)] = 0.0
    q = np.exp(log_w - top)
    total = q.sum(axis=(0, 1, 2))
    q /= np.where(total == 0.0, 1.0, total)
    np.testing.assert_allclose(p, q, rtol=1e-14, atol=0.0)
    np.testing.assert_allclose(mom[6], total, rtol=1e-14)
    assert mom[6, 2] == 0.0 and np.all(p[..., 2] == 0.0)
    for values, row in ((T, 0), (cem, 2)):
        mean = np.einsum("abcs,abcs->s", q, values)
        dev = values - mean
        np.testing.assert_allclose(mom[row], mean, rtol=1e-13)
        np.testing.assert_allclose(
            mom[row + 1], np.einsum("abcs,abcs,abcs->s", q, dev, dev), rtol=1e-11
        )
    s_mean = np.einsum("abcs,abcs->s", q, s_m)
    s_var = np.einsum("abcs,abcs->s", q, (s_m - s_mean) ** 2 + s_v)
    np.testing.assert_allclose(mom[4], s_mean, rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(mom[5], s_var, rtol=1e-12)
    for j, axes in enumerate(((1, 2), (0, 2), (0, 1))):
        np.testing.assert_allclose(
            marginals[j, : shape[j]], q.sum(axis=axes), rtol=1e-13, atol=1e-300
        )
    for j, axis in enumerate((2, 1, 0)):
        m = q.sum(axis=axis)
        np.testing.assert_allclose(pairs[j, : m.shape[0], : m.shape[1]], m, rtol=1e-13, atol=1e-300)


def test_the_vectorised_exp_is_within_an_ulp_of_libm(rng):
    x = np.concatenate(
        [rng.uniform(-708.0, 709.0, 200_000), rng.uniform(-40.0, 40.0, 200_000), [0.0, -0.0]]
    )
    x = np.concatenate([x, np.nextafter(np.round(x[:1000] / math.log(2.0)) * math.log(2.0), 0)])
    got = np.empty_like(x)
    bayes_kernels.exp_values(x, got)
    want = np.exp(x)
    np.testing.assert_allclose(got, want, rtol=2.3e-16, atol=0.0)
    # beyond the normal range: clipped, never inf or 0
    out = np.empty(2)
    bayes_kernels.exp_values(np.array([-800.0, 800.0]), out)
    assert out[0] == pytest.approx(math.exp(-708.0)) and out[1] == pytest.approx(math.exp(709.0))


def test_the_vectorised_log_is_within_an_ulp_of_libm(rng):
    x = np.concatenate(
        [
            np.exp(rng.uniform(-700.0, 700.0, 200_000)),
            rng.uniform(0.5, 2.0, 200_000),  # about sqrt(2), where the mantissa is halved
            [
                1.0,
                0.5,
                2.0,
                math.sqrt(2.0),
                np.nextafter(math.sqrt(2.0), 2.0),
                2.2250738585072014e-308,
            ],
        ]
    )
    got = np.empty_like(x)
    bayes_kernels.log_values(x, got, np.empty_like(x))
    want = np.log(x)
    assert np.max(np.abs(got - want) / np.spacing(np.abs(want) + (want == 0.0))) <= 1.0
    # what is not a positive normal number takes the library's log
    odd = np.array([0.0, 5e-324, 1e-310, np.inf])
    out = np.empty(4)
    bayes_kernels.log_values(odd, out, np.empty(4))
    with np.errstate(divide="ignore"):
        np.testing.assert_array_equal(out, np.log(odd))
