"""Resampling schemes: unbiased counts, their variance ordering, and edge cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from estimators.resampling import (
    RESAMPLERS,
    effective_sample_size,
    get_resampler,
    multinomial,
    stratified,
    systematic,
)

N = 50


def _weights(rng):
    w = rng.gamma(0.5, size=N)
    return w / w.sum()


def _counts(fn, logw, rng, reps):
    return np.array([np.bincount(fn(logw, rng), minlength=N) for _ in range(reps)])


@pytest.mark.parametrize("name", list(RESAMPLERS))
def test_counts_are_unbiased(rng, name):
    # E[count_i] = N w_i; over 2000 replications the average count is within 6 Monte
    # Carlo standard errors of N w_i (multinomial variance N w (1 - w) bounds all three).
    w = _weights(rng)
    reps = 2000
    c = _counts(get_resampler(name), np.log(w), rng, reps)
    se = np.sqrt(N * w * (1 - w) / reps)
    assert np.all(np.abs(c.mean(axis=0) - N * w) <= 6 * se + 1e-12)
    assert np.all(c.sum(axis=1) == N)


def test_systematic_counts_are_floor_or_ceil(rng):
    w = _weights(rng)
    c = _counts(systematic, np.log(w), rng, 200)
    assert np.all((c == np.floor(N * w)) | (c == np.ceil(N * w)))


def test_variance_ordering(rng):
    w = _weights(rng)
    var = {
        f.__name__: _counts(f, np.log(w), rng, 1000).var(axis=0).sum() for f in RESAMPLERS.values()
    }
    assert var["systematic"] <= var["stratified"] <= var["multinomial"]
    # multinomial total variance is sum N w (1 - w)
    assert var["multinomial"] == pytest.approx(np.sum(N * w * (1 - w)), rel=0.15)


def test_multinomial_matches_multinomial_distribution(rng):
    w = np.array([0.1, 0.2, 0.3, 0.4])
    idx = np.concatenate([multinomial(np.log(w), rng) for _ in range(500)])
    counts = np.bincount(idx, minlength=4)
    chi2 = np.sum((counts - counts.sum() * w) ** 2 / (counts.sum() * w))
    assert chi2 < stats.chi2.ppf(0.999, 3)


@pytest.mark.parametrize("fn", [systematic, stratified, multinomial])
def test_indices_stay_in_range_with_extreme_weights(rng, fn):
    logw = np.full(1000, -1e3)
    logw[-1] = 0.0  # all mass on the last particle
    idx = fn(logw, rng)
    assert idx.min() >= 0 and idx.max() <= 999
    assert np.all(idx == 999)


def test_ess_and_unknown_name():
    assert effective_sample_size(np.zeros(10)) == pytest.approx(10.0)
    assert effective_sample_size(np.log([1.0, 0.0 + 1e-300, 1e-300])) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unknown resampler"):
        get_resampler("residual")
