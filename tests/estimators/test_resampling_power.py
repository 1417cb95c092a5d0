"""Resampling counts against their exact distributions, with a stated false-alarm rate.

For fixed weights ``w`` (``N = 16`` particles, with ``N w`` between 0.05 and 3.2 and
intervals that straddle stratum boundaries), the count ``c_i`` of ancestor ``i`` has
a known distribution under each scheme (``C_i = w_1 + ... + w_i``):

- multinomial: ``c_i ~ Binomial(N, w_i)``;
- stratified: stratum ``j`` picks ``i`` with probability ``p_ij = N |[C_{i-1}, C_i) ∩
  [j/N, (j+1)/N)|``, independently of the other strata, so ``c_i`` is a sum of
  independent Bernoulli(``p_ij``) (Poisson-binomial);
- systematic: ``c_i = ceil(N C_i - U) - ceil(N C_{i-1} - U)`` for the one uniform
  ``U``; each ``c_i`` is ``floor(N w_i)`` or ``floor(N w_i) + 1`` and the whole count
  vector is a step function of ``U`` with known steps, so its distribution is a
  finite list of vectors with exact probabilities.

Each test draws ``REPS`` resamplings and, per particle, a chi-square goodness-of-fit
test of the count histogram and a z-test of the mean count (``E c_i = N w_i``
exactly); systematic adds a chi-square test of the whole count vector. An outcome of
probability zero fails at once. Bonferroni over the ``2 N (+1)`` tests keeps the
false-alarm probability of each test function at most ``ALPHA = 1e-3`` (to the
accuracy of the chi-square/normal approximations, with bins of expected count >= 5).

Measured (``REPS = 500``; seeds 0..19 for each variant, planted by replacing the
function, with the same checks; the smallest p-value of a test function is
compared with ``ALPHA / (2 N (+1))``, about 3e-5):

- stratified, offsets ``j + 1`` or ``j - 1`` (off by one): 20/20 seeds fail, p = 0
  (counts of probability zero);
- stratified, one uniform for all strata (i.e. systematic): 20/20, p <= 7e-66;
- stratified, random strata ``floor(N rng.random(N))`` (i.e. multinomial): 20/20, p = 0;
- stratified, ``(j + rng.random() * N) / N``, or positions divided by ``N + 1``: 20/20, p = 0;
- systematic, one uniform per stratum (i.e. stratified): 20/20, p = 0;
- systematic, offsets ``j + 1``: 20/20, p = 0;
- multinomial with stratified / systematic positions: 20/20, p <= 1e-119 / 2e-175.

The correct schemes passed for all 20 seeds (smallest p-values 1.2e-3, 4.6e-3 and
1.0e-4 for stratified, systematic and multinomial). Calibration over 200 other
seeds: the Bonferroni-adjusted smallest p-value fell below 0.05 in 3 %, 2 % and
2.5 % of them and below 1e-3 in none, so the false-alarm rate is at most nominal.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from itertools import pairwise

import numpy as np
import pytest
from scipy import stats

from estimators import resampling

N = 16
NW = np.array(
    [2.3, 0.4, 1.55, 0.05, 3.2, 0.75, 1.0, 0.6, 1.25, 0.2, 1.8, 0.45, 0.9, 0.35, 0.1, 1.1]
)  # N w_i; sums to N
W = NW / NW.sum()
REPS = 500
ALPHA = 1e-3
SEED = 20240611


def _edges() -> np.ndarray:
    """``N C_i`` for i = -1..N-1 (C_{-1} = 0), in the resamplers' own float arithmetic."""
    cdf = np.cumsum(resampling.normalized_weights(np.log(W)))
    return N * np.concatenate([[0.0], cdf / cdf[-1]])


def _stratum_probabilities() -> np.ndarray:
    """``p[i, j]``: probability that stratum ``j`` picks ancestor ``i`` (stratified)."""
    e = _edges()
    j = np.arange(N)
    overlap = np.minimum(e[1:, None], j[None, :] + 1.0) - np.maximum(e[:-1, None], j[None, :])
    return np.clip(overlap, 0.0, 1.0)


def _poisson_binomial(p: np.ndarray) -> np.ndarray:
    pmf = np.array([1.0])
    for q in p:
        if q > 0.0:
            pmf = np.convolve(pmf, [1.0 - q, q])
    return np.pad(pmf, (0, N + 1 - pmf.size))


def _binomial(i: int) -> np.ndarray:
    return stats.binom.pmf(np.arange(N + 1), N, W[i])


def _floor_or_ceil(i: int) -> np.ndarray:
    pmf = np.zeros(N + 1)
    n = int(np.floor(NW[i]))
    f = NW[i] - n
    pmf[n] += 1.0 - f
    if f > 0:
        pmf[n + 1] += f
    return pmf


def _systematic_vectors() -> dict[tuple[int, ...], float]:
    """Exact distribution of the systematic count vector: {counts: probability}."""
    e = _edges()
    cuts = np.unique(np.round(np.concatenate([[0.0, 1.0], e - np.floor(e)]), 12))
    dist: dict[tuple[int, ...], float] = {}
    for a, b in pairwise(cuts):
        U = 0.5 * (a + b)
        c = np.ceil(e[1:] - U) - np.ceil(e[:-1] - U)
        key = tuple(int(v) for v in c)
        dist[key] = dist.get(key, 0.0) + (b - a)
    return dist


def _chi2_pvalue(observed: np.ndarray, expected_p: np.ndarray, reps: int) -> float:
    """Chi-square goodness of fit over bins merged to an expected count of >= 5.

    An observation in a bin of probability zero gives 0.
    """
    if np.any(observed[expected_p <= 1e-14] > 0):
        return 0.0
    obs_bins, exp_bins = [], []
    o_acc = e_acc = 0.0
    for o, p in zip(observed, expected_p, strict=True):
        o_acc, e_acc = o_acc + o, e_acc + p * reps
        if e_acc >= 5.0:
            obs_bins.append(o_acc)
            exp_bins.append(e_acc)
            o_acc = e_acc = 0.0
    if obs_bins:
        obs_bins[-1] += o_acc
        exp_bins[-1] += e_acc
    if len(obs_bins) < 2:
        return 1.0
    o, ex = np.array(obs_bins), np.array(exp_bins)
    return float(stats.chi2.sf(np.sum((o - ex) ** 2 / ex), o.size - 1))


def _counts(fn: Callable, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    logw = np.log(W)
    return np.array([np.bincount(fn(logw, rng), minlength=N) for _ in range(REPS)])


def _marginal_pvalues(counts: np.ndarray, pmfs: list[np.ndarray]) -> list[float]:
    """Per particle: chi-square p-value of its count histogram and the mean's z-test p-value."""
    reps = counts.shape[0]
    out = []
    k = np.arange(N + 1)
    for i, pmf in enumerate(pmfs):
        hist = np.bincount(counts[:, i], minlength=N + 1)
        out.append(_chi2_pvalue(hist, pmf, reps))
        mean = float(pmf @ k)
        assert mean == pytest.approx(NW[i], abs=1e-9)  # the exact pmf has mean N w_i
        var = float(pmf @ (k - mean) ** 2)
        if var > 0:
            z = (counts[:, i].mean() - mean) / np.sqrt(var / reps)
            out.append(float(2 * stats.norm.sf(abs(z))))
        elif np.any(counts[:, i] != mean):
            out.append(0.0)
    return out


def stratified_pvalues(fn: Callable, seed: int) -> list[float]:
    p = _stratum_probabilities()
    return _marginal_pvalues(_counts(fn, seed), [_poisson_binomial(p[i]) for i in range(N)])


def systematic_pvalues(fn: Callable, seed: int) -> list[float]:
    counts = _counts(fn, seed)
    out = _marginal_pvalues(counts, [_floor_or_ceil(i) for i in range(N)])
    dist = _systematic_vectors()
    seen = Counter(tuple(int(v) for v in row) for row in counts)
    if set(seen) - set(dist):
        return [*out, 0.0]  # a count vector systematic resampling cannot produce
    keys = list(dist)
    observed = np.array([seen.get(key, 0) for key in keys], dtype=float)
    return [*out, _chi2_pvalue(observed, np.array([dist[key] for key in keys]), counts.shape[0])]


def multinomial_pvalues(fn: Callable, seed: int) -> list[float]:
    return _marginal_pvalues(_counts(fn, seed), [_binomial(i) for i in range(N)])


def _assert_consistent(pvalues: list[float]) -> None:
    # Bonferroni: the test function's false-alarm probability is at most ALPHA
    assert min(pvalues) > ALPHA / len(pvalues), f"smallest p-value {min(pvalues):.3g}"


def test_exact_distributions_are_proper() -> None:
    """Guards the reference distributions themselves (each sums to one, mean N w)."""
    p = _stratum_probabilities()
    np.testing.assert_allclose(p.sum(axis=0), 1.0, atol=1e-12)  # each stratum picks one
    np.testing.assert_allclose(p.sum(axis=1), NW, atol=1e-12)
    assert np.sum((p > 0) & (p < 1)) >= 20  # many strata really are random
    # unlike systematic, stratified counts can leave {floor(N w), floor(N w) + 1}:
    # N w = 1.55 on [2.7, 4.25) is 1 + Bernoulli(0.3) + Bernoulli(0.25), so 3 is possible
    pmf = _poisson_binomial(p[2])
    np.testing.assert_allclose(pmf[:4], [0.0, 0.7 * 0.75, 0.3 * 0.75 + 0.7 * 0.25, 0.075])
    dist = _systematic_vectors()
    assert sum(dist.values()) == pytest.approx(1.0)
    assert all(sum(key) == N for key in dist) and len(dist) >= 8
    mean = sum(np.array(key) * q for key, q in dist.items())
    np.testing.assert_allclose(mean, NW, atol=1e-9)


def test_stratified_counts_follow_their_exact_distribution() -> None:
    """Guards stratified resampling's strata (offsets, one uniform per stratum, stratum order)."""
    _assert_consistent(stratified_pvalues(resampling.stratified, SEED))


def test_systematic_counts_follow_their_exact_distribution() -> None:
    """Guards systematic resampling (one shared uniform, offsets j / N)."""
    counts = _counts(resampling.systematic, SEED)
    floor = np.floor(NW).astype(int)
    assert np.all((counts == floor) | (counts == floor + 1))
    _assert_consistent(systematic_pvalues(resampling.systematic, SEED))


def test_multinomial_counts_follow_their_exact_distribution() -> None:
    """Guards multinomial resampling drawing i.i.d. ancestors (binomial counts)."""
    _assert_consistent(multinomial_pvalues(resampling.multinomial, SEED))
