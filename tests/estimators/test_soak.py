"""10,000-step soak of every estimator on the noisy nonlinear dose model.

Twenty heating cycles (150 s at 70 C, 350 s at 37 C) with relative +-20 % sensing and
10 % of the samples missing: the covariances must stay symmetric PSD and nothing may
become NaN. Cheap estimators run by default; the slower ones are marked slow.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from estimators import Gaussian, create
from tests.estimators.conftest import simulate_toy

STEPS = 10_000
CONFIGS = {
    "openloop": None,
    "ekf": None,
    "ukf": None,
    "pf": {"n_particles": 200},
    "fls": {"lag_steps": 10},
}
SLOW = {"fls", "pf"}


def _cases() -> list:
    out = []
    for name in CONFIGS:
        marks = [pytest.mark.slow] if name in SLOW else []
        out.append(pytest.param(name, marks=marks, id=name))
    return out


@pytest.mark.parametrize("name", _cases())
def test_soak_keeps_covariances_psd(name, dose_toy):
    dyn, meas = dose_toy
    rng = np.random.default_rng(99)
    u = np.where((np.arange(STEPS) % 500) < 150, 70.0, 37.0)
    x, y = simulate_toy(dyn, meas, u, rng)
    y[rng.random(STEPS) < 0.1] = np.nan
    est = create(name, dyn, meas, CONFIGS[name], np.random.default_rng(7))
    est.reset(Gaussian([37.0, 0.0], [[0.25, 0.0], [0.0, 1e-4]]))
    t0 = time.perf_counter()
    traj = est.run(u, y)
    elapsed = time.perf_counter() - t0
    print(f"{name}: {STEPS} steps in {elapsed:.2f} s, repairs {int(traj.repairs.sum())}")
    assert np.all(np.isfinite(traj.means)) and np.all(np.isfinite(traj.covs))
    np.testing.assert_array_equal(traj.covs, np.swapaxes(traj.covs, 1, 2))
    lam = np.linalg.eigvalsh(traj.covs)
    assert np.all(lam[:, 0] >= -1e-12 * np.trace(traj.covs, axis1=1, axis2=2))
    assert x[-1, 1] > 500.0  # the dose really grew over the soak
