"""``Estimator.run``'s per-step diagnostics against ``last_step`` after each ``step``.

``run`` records, at entry ``k + 1`` of its trajectory, the NIS, ESS and repair count
of ``step(u[k], y[k])``; entry 0 (the prior) has none. Stepping by hand over the same
inputs from the same prior (``reset`` rewinds the random stream) must give the same
numbers at the same indices, including steps whose measurement is missing.
"""

from __future__ import annotations

import numpy as np
import pytest

from estimators import Gaussian, available, create
from tests.estimators.conftest import DoseToy, RelativeCem, simulate_toy

K = 40
MISSING = (3, 4, 17, 30)  # steps whose measurement is NaN
SETTINGS = {"pf": {"n_particles": 300, "resample_threshold": 0.7}, "fls": {"lag_steps": 5}}


def _inputs(seed: int) -> tuple[np.ndarray, np.ndarray]:
    dyn, meas = DoseToy(), RelativeCem()
    u = np.where(np.arange(K) < 30, 70.0, 37.0)
    _, y = simulate_toy(dyn, meas, u, np.random.default_rng(seed))
    y = y.copy()
    y[list(MISSING)] = np.nan
    return u, y


def _prior() -> Gaussian:
    return Gaussian(np.array([37.0, 0.0]), np.diag([0.25, 1e-4]))


def _stepped(est, prior: Gaussian, u: np.ndarray, y: np.ndarray):
    est.reset(prior)
    nis, ess, repairs = [], [], []
    for k in range(u.shape[0]):
        est.step(u[k], y[k])
        info = est.last_step
        nis.append(info.nis)
        ess.append(info.ess)
        repairs.append(info.repairs)
    return np.array(nis), np.array(ess), np.array(repairs)


def _check(traj, nis, ess, repairs) -> None:
    assert np.isnan(traj.nis[0]) and np.isnan(traj.ess[0]) and traj.repairs[0] == 0
    np.testing.assert_array_equal(traj.nis[1:], nis)  # NaNs compare equal here
    np.testing.assert_array_equal(traj.ess[1:], ess)
    np.testing.assert_array_equal(traj.repairs[1:], repairs)


@pytest.mark.parametrize("name", sorted(available()))
def test_run_records_each_steps_diagnostics_at_its_own_index(name: str) -> None:
    """Guards run() storing NIS/ESS/repairs one step early or late (index k vs k+1)."""
    u, y = _inputs(11)
    est = create(name, DoseToy(), RelativeCem(), SETTINGS.get(name), np.random.default_rng(5))
    prior = _prior()
    est.reset(prior)
    traj = est.run(u, y)
    nis, ess, repairs = _stepped(est, prior, u, y)
    _check(traj, nis, ess, repairs)
    # the per-step values vary, so a shifted copy cannot match by accident
    if est.uses_measurements:
        assert np.all(np.isnan(nis[list(MISSING)]))
        observed = np.delete(nis, MISSING)
        assert np.all(np.isfinite(observed)) and np.unique(observed).size == observed.size
    else:  # the open-loop baseline still reports the NIS it would have had
        assert np.isfinite(nis[0]) and np.unique(nis[np.isfinite(nis)]).size > K // 2
    if name == "pf":
        assert np.all(np.isfinite(ess)) and np.unique(ess).size > K // 2


class _RepairingToy(DoseToy):
    """DoseToy whose process noise is indefinite at the inputs in ``bad_inputs``.

    ``Q[0, 0] = -5`` makes the predicted temperature variance negative, so the
    filter must repair the covariance in exactly those steps.
    """

    def __init__(self, bad_inputs: tuple[float, ...]) -> None:
        super().__init__()
        self.bad_inputs = bad_inputs

    def process_noise(self, x, u):
        Q = super().process_noise(x, u)
        if float(np.ravel(u)[0]) in self.bad_inputs:
            Q = Q.copy()
            Q[..., 0, 0] = -5.0
        return Q


@pytest.mark.parametrize("name", ["openloop", "ekf"])
def test_run_records_repairs_of_the_step_that_made_them(name: str) -> None:
    """Guards run()'s repairs column being shifted against the steps that repaired."""
    u, y = _inputs(12)
    u = u.copy()
    bad = (3, 9, 10, 25)  # steps 3 (whose y is missing), 9, 10 and 25 need a repair
    u[list(bad)] = 71.0
    est = create(name, _RepairingToy((71.0,)), RelativeCem(), None, None)
    prior = _prior()
    est.reset(prior)
    traj = est.run(u, y)
    nis, ess, repairs = _stepped(est, prior, u, y)
    _check(traj, nis, ess, repairs)
    expected = np.zeros(K, dtype=np.int64)
    expected[list(bad)] = 1
    np.testing.assert_array_equal(repairs, expected)
    np.testing.assert_array_equal(traj.repairs, np.concatenate([[0], expected]))
