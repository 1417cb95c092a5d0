"""The particle filter's draws, exactly: the prior sample and the predict's noise.

The filter promises the same numbers for the same stream (studies depend on it), so
each check replays the estimator's generator by hand and compares bit for bit.
"""

from __future__ import annotations

import numpy as np

from estimators import Gaussian, LinearDynamics, LinearMeasurement, PFConfig, create
from estimators.particle import _chol1

A = np.array([[0.9, 0.1], [0.0, 1.0]])
Q = np.array([[0.04, 0.01], [0.01, 0.09]])
PRIOR = Gaussian([37.0, 1.0], [[0.25, 0.05], [0.05, 0.16]])


def _pf(n: int = 64, seed: int = 7):
    dyn = LinearDynamics(A, np.zeros((2, 1)), Q)
    meas = LinearMeasurement(np.array([[0.0, 1.0]]), np.array([[0.01]]))
    cfg = PFConfig(n_particles=n, resample_threshold=0.0)
    return create("pf", dyn, meas, cfg, np.random.default_rng(seed))


def test_the_prior_sample_is_mean_plus_draws_times_the_cholesky_factor() -> None:
    pf = _pf()
    pf.reset(PRIOR)
    z = np.random.default_rng(7).standard_normal((64, 2))
    L = np.linalg.cholesky(PRIOR.cov)
    np.testing.assert_array_equal(pf.particles, PRIOR.mean + z @ L.T)


def test_predict_moves_each_particle_and_adds_its_own_draw() -> None:
    pf = _pf()
    pf.reset(PRIOR)
    X0 = pf.particles.copy()
    pf.predict(0.0)
    replay = np.random.default_rng(7)
    replay.standard_normal((64, 2))  # the prior sample
    z = replay.standard_normal((64, 2))
    expected = X0 @ A.T + z @ np.linalg.cholesky(Q).T
    np.testing.assert_allclose(pf.particles, expected, rtol=1e-14, atol=1e-12)


def test_chol1_is_the_lower_cholesky_factor_and_falls_back_for_singular_matrices() -> None:
    M = np.array([[4.0, 2.0], [2.0, 5.0]])
    np.testing.assert_array_equal(_chol1(M), np.linalg.cholesky(M))
    S = np.array([[1.0, 1.0], [1.0, 1.0]])  # singular: a square root from the eigenvectors
    L = _chol1(S)
    np.testing.assert_allclose(L @ L.T, S, atol=1e-12)
