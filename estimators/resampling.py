"""Vectorised resampling schemes: ``(log_weights, rng) -> ancestor indices``.

All three take unnormalised log-weights of shape ``(N,)`` and return ``N`` indices
into the particle array, drawn so that index ``i`` appears ``N w_i`` times in
expectation. They differ in variance: systematic (one uniform, lowest variance in
practice) < stratified (one uniform per stratum) < multinomial (i.i.d. draws).
Indices are clipped to ``N - 1`` so a cumulative sum that rounds below one can
never index past the end (a filterpy bug).

References
----------
Douc, Cappe & Moulines (2005), "Comparison of resampling schemes for particle filtering".
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.special import logsumexp

from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.interfaces import FloatArray

__all__ = [
    "RESAMPLERS",
    "effective_sample_size",
    "multinomial",
    "normalized_weights",
    "stratified",
    "systematic",
]


def normalized_weights(log_weights: FloatArray) -> FloatArray:
    """``exp(log_w - logsumexp(log_w))``, summing to one."""
    lw = np.asarray(log_weights, dtype=np.float64)
    c = logsumexp(lw)
    if not np.isfinite(c):
        raise EstimatorError("all particle weights are zero or not finite")
    return np.exp(lw - c)


def effective_sample_size(log_weights: FloatArray) -> float:
    """Kish's effective sample size ``1 / sum(w_i^2)`` of normalised weights."""
    w = normalized_weights(log_weights)
    return float(1.0 / np.dot(w, w))


def _search(w: FloatArray, positions: FloatArray) -> np.ndarray:
    cdf = np.cumsum(w)
    idx = np.searchsorted(cdf, positions * cdf[-1], side="right")
    return np.minimum(idx, w.shape[0] - 1)


def systematic(log_weights: FloatArray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling: positions ``(j + U) / N`` with one ``U ~ U[0, 1)``."""
    w = normalized_weights(log_weights)
    N = w.shape[0]
    return _search(w, (np.arange(N) + rng.random()) / N)


def stratified(log_weights: FloatArray, rng: np.random.Generator) -> np.ndarray:
    """Stratified resampling: positions ``(j + U_j) / N`` with independent ``U_j``."""
    w = normalized_weights(log_weights)
    N = w.shape[0]
    return _search(w, (np.arange(N) + rng.random(N)) / N)


def multinomial(log_weights: FloatArray, rng: np.random.Generator) -> np.ndarray:
    """Multinomial resampling: ``N`` i.i.d. draws from the weights (sorted uniforms)."""
    w = normalized_weights(log_weights)
    N = w.shape[0]
    return _search(w, np.sort(rng.random(N)))


RESAMPLERS: dict[str, Callable[[FloatArray, np.random.Generator], np.ndarray]] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
}


def get_resampler(name: str) -> Callable[[FloatArray, np.random.Generator], np.ndarray]:
    """Resampling function by name (``systematic``, ``stratified``, ``multinomial``)."""
    try:
        return RESAMPLERS[name]
    except KeyError:
        raise EstimatorConfigError(
            f"unknown resampler {name!r} (choose {', '.join(RESAMPLERS)})"
        ) from None
