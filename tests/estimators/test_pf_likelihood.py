"""The particle filter's weights against hand-computed Gaussian log-densities.

With a state-dependent measurement noise ``R(x_i)`` (the CEM sensor's relative
noise), the normalising term ``log(2 pi R(x_i))`` differs between particles and
changes the weights; with a constant ``R`` it would cancel in the normalisation.
The checks update the particles sampled at ``reset`` directly (no predict, so no
process noise is drawn) and compare ``log_weights`` with scipy's log-densities.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.special import logsumexp

from estimators import Gaussian, ParticleFilter, PFConfig
from tests.estimators.conftest import DoseToy, RelativeCem

N = 400


def _normalised(logw: np.ndarray) -> np.ndarray:
    return logw - logsumexp(logw)


def _pf(measurement, prior: Gaussian, seed: int) -> ParticleFilter:
    pf = ParticleFilter(
        DoseToy(), measurement, PFConfig(n_particles=N), np.random.default_rng(seed)
    )
    pf.reset(prior)
    return pf


def test_scalar_update_weights_are_gaussian_log_densities() -> None:
    """Guards the PF's scalar log-likelihood losing its -0.5 log(2 pi R(x_i)) term."""
    meas = RelativeCem(rel_std=0.3, floor_min=0.05)
    pf = _pf(meas, Gaussian(np.array([42.0, 1.0]), np.diag([0.25, 0.16])), seed=4)
    X = np.array(pf.particles)
    sd = np.sqrt(meas.noise(X)[:, 0, 0])
    assert sd.max() / sd.min() > 3.0  # R differs a lot between particles
    y = 1.3
    pf.update(np.array([y]))
    loglik = stats.norm.logpdf(y, loc=X[:, 1], scale=sd)
    expected = _normalised(np.full(N, -np.log(N)) + loglik)
    np.testing.assert_allclose(pf.log_weights, expected, rtol=0, atol=1e-10)
    # without the normalising term the weights would be clearly different
    wrong = _normalised(-0.5 * ((y - X[:, 1]) / sd) ** 2)
    assert np.max(np.abs(wrong - expected)) > 0.5
    # a second measurement multiplies in its likelihood (log-weights add)
    pf.update(np.array([0.9]))
    expected2 = _normalised(expected + stats.norm.logpdf(0.9, loc=X[:, 1], scale=sd))
    np.testing.assert_allclose(pf.log_weights, expected2, rtol=0, atol=1e-10)
    w = np.exp(expected2)
    assert pf.last_step.ess == pytest.approx(1.0 / np.sum(w * w), rel=1e-10)


class _TwoSensors:
    """Both states measured, with correlated noise whose scale depends on the state."""

    output_names = ("T_C", "CEM_min")

    def h(self, x):
        return np.asarray(x, dtype=float)[..., :2]

    def jacobian(self, x):
        x = np.asarray(x, dtype=float)
        return np.broadcast_to(np.eye(2), (*x.shape[:-1], 2, 2)).copy()

    def noise(self, x):
        x = np.asarray(x, dtype=float)
        s1 = 0.2 + 0.1 * np.abs(x[..., 0] - 40.0)
        s2 = 0.05 + 0.3 * np.abs(x[..., 1])
        R = np.empty((*x.shape[:-1], 2, 2))
        R[..., 0, 0] = s1 * s1
        R[..., 1, 1] = s2 * s2
        R[..., 0, 1] = R[..., 1, 0] = 0.6 * s1 * s2
        return R


def test_vector_update_weights_are_gaussian_log_densities() -> None:
    """Guards the PF's vector log-likelihood losing its log det(2 pi R(x_i)) term."""
    meas = _TwoSensors()
    pf = _pf(meas, Gaussian(np.array([41.0, 1.0]), np.diag([1.0, 0.16])), seed=6)
    X = np.array(pf.particles)
    R = meas.noise(X)
    y = np.array([41.5, 1.2])
    pf.update(y)
    loglik = np.array([stats.multivariate_normal(mean=X[i], cov=R[i]).logpdf(y) for i in range(N)])
    expected = _normalised(np.full(N, -np.log(N)) + loglik)
    np.testing.assert_allclose(pf.log_weights, expected, rtol=0, atol=1e-9)
    # the innovation and its covariance under the prior (uniform) weights
    info = pf.last_step
    h_mean = X.mean(axis=0)
    S = np.cov(X.T, bias=True) + R.mean(axis=0)
    np.testing.assert_allclose(info.innovation, y - h_mean, rtol=1e-12)
    np.testing.assert_allclose(info.innovation_cov, S, rtol=1e-10)
    e = y - h_mean
    assert info.nis == pytest.approx(e @ np.linalg.solve(S, e), rel=1e-10)


class _SingularSensors(_TwoSensors):
    """Two readings of one quantity: R has rank one for every particle."""

    def noise(self, x):
        s = 0.1 + 0.2 * np.abs(np.asarray(x, dtype=float)[..., 1])
        return s[..., None, None] ** 2 * np.ones((2, 2))


class _NegativeNoise(RelativeCem):
    def noise(self, x):
        return -super().noise(x)


@pytest.mark.parametrize(
    ("measurement", "y", "message"),
    [
        (_SingularSensors(), [1.0, 1.0], "not positive definite for some particle"),
        (_NegativeNoise(rel_std=0.3, floor_min=0.05), [1.0], "must be positive for every"),
    ],
)
def test_a_measurement_noise_without_a_density_is_an_estimator_error(
    measurement, y, message
) -> None:
    """A singular or negative R gives the PF's one-line error, not numpy's LinAlgError."""
    from estimators import EstimatorError

    pf = _pf(measurement, Gaussian(np.array([42.0, 1.0]), np.diag([0.25, 0.16])), seed=2)
    with pytest.raises(EstimatorError, match=message):
        pf.update(np.array(y))
