"""Estimator-specific behaviour beyond the conformance suite."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from estimators import (
    BatchEKF,
    EKFConfig,
    ExtendedKalmanFilter,
    Gaussian,
    LinearDynamics,
    LinearMeasurement,
    PFConfig,
    create,
)
from estimators.errors import EstimatorConfigError
from estimators.fixed_lag import FixedLagSmoother, FLSConfig
from estimators.ukf import UnscentedKalmanFilter as UKFAdapter
from tests.estimators.conftest import simulate_toy

PRIOR = Gaussian([37.0, 0.0], [[0.25, 0.0], [0.0, 1e-4]])


def _protocol(K, on=120):
    u = np.full(K, 37.0)
    u[:on] = 70.0
    return u


@pytest.fixture
def toy_data(dose_toy, rng):
    dyn, meas = dose_toy
    u = _protocol(200)
    x, y = simulate_toy(dyn, meas, u, rng)
    y[::7] = np.nan
    return dyn, meas, u, x, y


def test_ekf_constraints_clip_the_mean(dose_toy):
    dyn, meas = dose_toy
    plain = ExtendedKalmanFilter(dyn, meas)
    con = ExtendedKalmanFilter(
        dyn, meas, EKFConfig(nonnegative_states=("CEM_min",), nondecreasing_states=("CEM_min",))
    )
    for est in (plain, con):
        est.reset(PRIOR)
    ys = [-0.5, -0.5, 0.2, 0.0]
    prev = 0.0
    for y in ys:
        g_plain = plain.step(40.0, y)
        g = con.step(40.0, y)
        assert g.mean[1] >= 0.0 and g.mean[1] >= prev
        prev = g.mean[1]
    assert g_plain.mean[1] < con.estimate.mean[1]
    assert plain.step(40.0, -1.0).mean[1] < 0.0  # constraints are off by default
    with pytest.raises(ValueError, match="index 2 out of range"):
        ExtendedKalmanFilter(dyn, meas, EKFConfig(nonnegative_states=(2,)))


def test_ekf_constraints_name_states_and_still_read_deprecated_indices(dose_toy):
    dyn, meas = dose_toy
    y = [-0.5, -0.5, 0.2, 0.0]

    def run(**config):
        est = ExtendedKalmanFilter(dyn, meas, EKFConfig(**config))
        est.reset(PRIOR)
        return np.array([est.step(40.0, v).mean for v in y])

    by_name = run(nonnegative_states=("CEM_min",), nondecreasing_states=("CEM_min",))
    with pytest.warns(DeprecationWarning, match=r"by index \(1\) is deprecated.*'CEM_min'"):
        by_index = run(nonnegative_states=(1,), nondecreasing_states=(1,))
    with pytest.warns(DeprecationWarning):
        by_text = run(nonnegative_states=("1",))  # an index from a command line
    np.testing.assert_array_equal(by_name, by_index)
    assert (by_text[:, 1] >= 0.0).all()
    with pytest.raises(EstimatorConfigError) as info:
        ExtendedKalmanFilter(dyn, meas, EKFConfig(nondecreasing_states=("CEM",)))
    assert str(info.value) == (
        "ekf: nondecreasing_states: no state named 'CEM'; states: T_C, CEM_min"
    )
    assert EKFConfig(nonnegative_states="CEM_min").nonnegative_states == ("CEM_min",)
    with pytest.raises(EstimatorConfigError, match="state names"):
        EKFConfig(nonnegative_states=(True,))


class _ExpMeasurement:
    output_names = ("y",)

    def h(self, x):
        return np.exp(np.asarray(x)[..., :1])

    def jacobian(self, x):
        x = np.asarray(x)
        H = np.zeros((*x.shape[:-1], 1, 2))
        H[..., 0, 0] = np.exp(x[..., 0])
        return H

    def noise(self, x):
        return np.full((*np.shape(x)[:-1], 1, 1), 0.01)


def test_iterated_update_reaches_the_map_point():
    # Gauss-Newton fixpoint of the IEKF: P0^-1 (x - x0) = H(x)^T R^-1 (y - h(x)).
    dyn = LinearDynamics(np.eye(2), np.zeros((2, 1)), 1e-9 * np.eye(2))
    meas = _ExpMeasurement()
    prior = Gaussian([0.0, 0.0], [[1.0, 0.3], [0.3, 1.0]])
    y = np.array([3.0])
    out = {}
    for it in (1, 30):
        est = ExtendedKalmanFilter(dyn, meas, EKFConfig(iterations=it))
        est.reset(prior)
        est.predict(0.0)
        x0, P0 = est.estimate.mean.copy(), est.estimate.cov.copy()
        est.update(y)
        out[it] = est.estimate.mean
    x = out[30]
    H, R = meas.jacobian(x), meas.noise(x)
    lhs = np.linalg.solve(P0, x - x0)
    rhs = H.T @ np.linalg.solve(R, y - meas.h(x))
    np.testing.assert_allclose(lhs, rhs, atol=1e-8)
    assert abs(np.exp(out[30][0]) - 3.0) < abs(np.exp(out[1][0]) - 3.0)


def test_partially_missing_measurement_uses_observed_components():
    dyn = LinearDynamics(0.9 * np.eye(2), np.ones((2, 1)), 0.1 * np.eye(2))
    H = np.array([[1.0, 0.0], [0.5, 1.0]])
    R = np.array([[0.2, 0.05], [0.05, 0.3]])
    full = ExtendedKalmanFilter(dyn, LinearMeasurement(H, R))
    sub = ExtendedKalmanFilter(dyn, LinearMeasurement(H[1:], R[1:, 1:]))
    prior = Gaussian([0.0, 1.0], np.eye(2))
    full.reset(prior)
    sub.reset(prior)
    a = full.step(0.5, [np.nan, 2.0])
    b = sub.step(0.5, [2.0])
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-14)
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-14)
    assert full.last_step.updated


def test_batch_ekf_equals_ekf_per_run(dose_toy, rng):
    dyn, meas = dose_toy
    B, K = 6, 150
    u = np.where(np.arange(K)[None, :] < rng.integers(20, 140, B)[:, None], 70.0, 37.0)
    ys = np.empty((B, K))
    for b in range(B):
        _, ys[b] = simulate_toy(dyn, meas, u[b], rng)
    ys[rng.random((B, K)) < 0.2] = np.nan
    batch = BatchEKF(dyn, meas)
    batch.reset(PRIOR, batch=B)
    singles = [ExtendedKalmanFilter(dyn, meas) for _ in range(B)]
    for s in singles:
        s.reset(PRIOR)
    for k in range(K):
        means, covs = batch.step(u[:, k], ys[:, k])
        for b, s in enumerate(singles):
            g = s.step(u[b, k], ys[b, k])
            np.testing.assert_allclose(means[b], g.mean, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(covs[b], g.cov, rtol=1e-10, atol=1e-14)
            if np.isnan(ys[b, k]):
                assert np.isnan(batch.nis[b])
            else:
                assert batch.nis[b] == pytest.approx(s.last_step.nis, rel=1e-9)


def test_ukf_adapter_equals_plain_filterpy(toy_data):
    # The batched adapter must reproduce filterpy's own loop-based UKF exactly (same
    # sigma points, same transform; only the gain is solved instead of inverted).
    dyn, meas, u, _, y = toy_data
    ours = UKFAdapter(dyn, meas)
    ours.reset(PRIOR)
    pts = MerweScaledSigmaPoints(2, alpha=1.0, beta=2.0, kappa=0.0)
    ref = UnscentedKalmanFilter(
        2, 1, 1.0, hx=lambda x: meas.h(x), fx=lambda x, dt, u: dyn.f(x, u), points=pts
    )
    ref.x, ref.P = PRIOR.mean.copy(), PRIOR.cov.copy() + 1e-12 * np.eye(2)
    ours.reset(Gaussian(ref.x, ref.P))
    for k in range(len(u)):
        ref.Q = dyn.process_noise(ref.x, u[k])
        ref.predict(u=np.array([u[k]]))
        if not np.isnan(y[k]):
            ref.update(np.array([y[k]]), R=meas.noise(ref.x))
        g = ours.step(u[k], y[k])
        np.testing.assert_allclose(g.mean, ref.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(g.cov, ref.P, rtol=1e-7, atol=1e-12)


def test_pf_resampling_threshold_and_diagnostics(toy_data):
    dyn, meas, u, _, y = toy_data
    always = create(
        "pf",
        dyn,
        meas,
        {"resample_threshold": "1.0", "n_particles": "300"},
        np.random.default_rng(1),
    )
    never = create(
        "pf", dyn, meas, PFConfig(resample_threshold=0.0, n_particles=300), np.random.default_rng(1)
    )
    for est in (always, never):
        est.reset(PRIOR)
    flags_a, flags_n = [], []
    for k in range(30):
        always.step(u[k], y[k])
        never.step(u[k], y[k])
        flags_a.append(always.last_step.resampled)
        flags_n.append(never.last_step.resampled)
        assert 1.0 <= always.last_step.ess <= 300.0 + 1e-9
    # threshold 1: resample whenever the weights are not uniform, i.e. after every update
    assert flags_a[1:] == [bool(np.isfinite(y[k - 1])) for k in range(1, 30)]
    assert not any(flags_n)
    assert always.particles.shape == (300, 2)
    assert np.exp(always.log_weights).sum() == pytest.approx(1.0)


def test_pf_roughening_jitters_after_resampling(toy_data):
    dyn, meas, u, _, y = toy_data
    runs = {}
    for K in (0.0, 0.2):
        est = create(
            "pf",
            dyn,
            meas,
            PFConfig(n_particles=400, resample_threshold=1.0, roughening=K),
            np.random.default_rng(5),
        )
        est.reset(PRIOR)
        traj = est.run(u[:50], y[:50])
        assert np.all(np.isfinite(traj.means))
        runs[K] = traj.means
    assert not np.array_equal(runs[0.0], runs[0.2])


def test_pf_tracks_the_toy_temperature(toy_data):
    dyn, meas, u, x, y = toy_data
    est = create("pf", dyn, meas, {"n_particles": 2000}, np.random.default_rng(2))
    est.reset(PRIOR)
    traj = est.run(u, y)
    # measured dose pins temperature once the dose rises (after ~60 s at 70 C)
    err = np.abs(traj.means[80:, 0] - x[80:, 0])
    assert np.median(err / traj.stds[80:, 0]) < 2.0


def test_fls_window_and_smoothed_output(toy_data):
    dyn, meas, u, _, y = toy_data
    est = FixedLagSmoother(dyn, meas, FLSConfig(lag_steps=10))
    est.reset(PRIOR)
    est.run(u[:60], y[:60])
    steps, traj = est.smoothed()
    assert steps[-1] == 60 and len(steps) in (10, 11)
    np.testing.assert_allclose(traj.means[-1], est.estimate.mean, rtol=1e-12)
    np.testing.assert_allclose(traj.covs[-1], est.estimate.cov, rtol=1e-12)
    assert np.all(np.diff(steps) == 1)


def test_fls_huber_resists_an_outlier():
    dyn = LinearDynamics([[1.0]], [[0.0]], [[1e-4]])
    meas = LinearMeasurement([[1.0]], [[0.01]])
    prior = Gaussian([0.0], [[1.0]])
    ys = np.zeros(30)
    ys[20] = 5.0  # a 50-sigma outlier
    finals = {}
    for k in (None, 1.345):
        est = FixedLagSmoother(dyn, meas, FLSConfig(lag_steps=40, huber_k=k))
        est.reset(prior)
        traj = est.run(np.zeros(30), ys)
        finals[k] = traj.means[21, 0]
    assert abs(finals[1.345]) < 0.2 * abs(finals[None])


class _FusedLinear(LinearDynamics):
    """LinearDynamics with the optional one-pass ``f_and_jacobian``; counts its calls."""

    calls = 0

    def f_and_jacobian(self, x, u):
        type(self).calls += 1
        F, G = self.jacobian(x, u)
        return self.f(x, u), F, G


@pytest.mark.parametrize("name", ["openloop", "ekf", "fls"])
def test_optional_f_and_jacobian_is_used_and_exact(name):
    from estimators.testing import linear_problem

    prob = linear_problem(np.random.default_rng(8))
    d = prob.dynamics
    fused = _FusedLinear(d.A, d.B, d.Q, d.c)
    outs = []
    for dyn in (d, fused):
        est = create(name, dyn, prob.measurement)
        est.reset(prob.prior)
        outs.append(est.run(prob.u, prob.y))
    assert _FusedLinear.calls >= len(prob.u)
    np.testing.assert_allclose(outs[0].means, outs[1].means, rtol=1e-12)
    np.testing.assert_allclose(outs[0].covs, outs[1].covs, rtol=1e-12)


def test_batch_ekf_per_run_priors_and_errors(dose_toy):
    dyn, meas = dose_toy
    b = BatchEKF(dyn, meas)
    with pytest.raises(ValueError, match="reset"):
        b.predict(np.zeros(2))
    means = np.array([[37.0, 0.0], [40.0, 1.0]])
    covs = np.stack([np.eye(2) * 0.1, np.eye(2) * 0.2])
    b.reset((means, covs))
    assert b.batch == 2
    np.testing.assert_array_equal(b.means, means)
    with pytest.raises(ValueError, match="NaN"):
        b.predict([np.nan, 40.0])
    with pytest.raises(ValueError, match="y must be"):
        b.update(np.zeros((3, 1)))
    b.predict([70.0, 37.0])
    b.update([np.nan, np.nan])
    assert np.all(np.isnan(b.nis))


def test_pf_logsumexp_equals_scipy() -> None:
    from scipy.special import logsumexp

    from estimators.particle import _logsumexp

    rng = np.random.default_rng(8)
    for a in (rng.normal(0, 50, 1000), np.array([-1e300, 0.0]), np.full(5, -800.0)):
        assert _logsumexp(a) == pytest.approx(float(logsumexp(a)), rel=1e-14, abs=1e-12)
    assert _logsumexp(np.full(3, -np.inf)) == -np.inf
    assert np.isnan(_logsumexp(np.array([0.0, np.nan])))


class _LinearizedLinear(LinearDynamics):
    """LinearDynamics with the optional one-pass ``linearize``; counts its calls."""

    calls = 0

    def linearize(self, x, u):
        type(self).calls += 1
        return self.f(x, u), self.jacobian(x, u)[0], self.process_noise(x, u)


class _LinearizedMeasurement(LinearMeasurement):
    """LinearMeasurement with the optional one-pass ``linearize``; counts its calls."""

    calls = 0

    def linearize(self, x):
        type(self).calls += 1
        return np.array(self.h(x)), self.jacobian(x), self.noise(x)


@pytest.mark.parametrize("name", ["ekf", "openloop", "fls"])
def test_optional_linearize_extensions_are_used_and_exact(name):
    from estimators.testing import linear_problem

    prob = linear_problem(np.random.default_rng(9))
    d, m = prob.dynamics, prob.measurement
    lin_d = _LinearizedLinear(d.A, d.B, d.Q, d.c)
    lin_m = _LinearizedMeasurement(m.H, m.R)
    _LinearizedLinear.calls = _LinearizedMeasurement.calls = 0
    outs = []
    for dyn, meas in ((d, m), (lin_d, lin_m)):
        est = create(name, dyn, meas)
        est.reset(prob.prior)
        outs.append(est.run(prob.u, prob.y))
    if name == "ekf":  # the EKF asks each model once per step through the extensions
        assert _LinearizedLinear.calls == len(prob.u)
        assert _LinearizedMeasurement.calls == np.isfinite(prob.y[:, 0]).sum()
    np.testing.assert_allclose(outs[0].means, outs[1].means, rtol=1e-12)
    np.testing.assert_allclose(outs[0].covs, outs[1].covs, rtol=1e-12)
    np.testing.assert_allclose(outs[0].nis, outs[1].nis, rtol=1e-12)


def test_check_models_accepts_exact_extensions_and_names_a_wrong_one():
    from estimators.testing import check_models, linear_problem

    prob = linear_problem(np.random.default_rng(10))
    d, m = prob.dynamics, prob.measurement
    x = np.array([0.3, -0.2])
    assert check_models(d, m, x, 1.0) == []  # no optional methods: nothing to check
    lin_d = _LinearizedLinear(d.A, d.B, d.Q, d.c)
    lin_m = _LinearizedMeasurement(m.H, m.R)
    assert check_models(lin_d, lin_m, x, 1.0) == ["Dynamics.linearize", "Measurement.linearize"]
    assert check_models(lin_d, lin_m, np.stack([x, 2 * x]), np.ones((2, 1)))

    class WrongQ(_LinearizedLinear):
        def linearize(self, x, u):
            fx, F, Q = super().linearize(x, u)
            return fx, F, 2.0 * Q

    with pytest.raises(AssertionError, match=r"Dynamics\.linearize: Q"):
        check_models(WrongQ(d.A, d.B, d.Q, d.c), m, x, 1.0)

    class ListH(_LinearizedMeasurement):
        def linearize(self, x):
            h, H, R = super().linearize(x)
            return h, H.tolist(), R

    with pytest.raises(AssertionError, match="H is not a float64 ndarray"):
        check_models(d, ListH(m.H, m.R), x, 1.0)

    from estimators.interfaces import rollout_by_steps

    class OwnPath(_LinearizedLinear):
        def linearized_rollout(self, x0, u):
            return tuple(rollout_by_steps(self, x0, u))

    assert check_models(OwnPath(d.A, d.B, d.Q, d.c), m, x, 1.0)[-1] == (
        "Dynamics.linearized_rollout"
    )

    class PathOffByAStep(OwnPath):
        def linearized_rollout(self, x0, u):
            X, F, G, Q = super().linearized_rollout(x0, u)
            return np.vstack([X[:1], X[:-1]]), F, G, Q

    with pytest.raises(AssertionError, match=r"Dynamics\.linearized_rollout: X"):
        check_models(PathOffByAStep(d.A, d.B, d.Q, d.c), m, x, 1.0)

    class OwnStates(_LinearizedLinear):
        def rollout(self, x0, u):
            return rollout_by_steps(self, x0, u).X

    assert check_models(OwnStates(d.A, d.B, d.Q, d.c), m, x, 1.0)[-1] == "Dynamics.rollout"

    class StatesOffByAStep(OwnStates):
        def rollout(self, x0, u):
            X = super().rollout(x0, u)
            return np.vstack([X[:1], X[:-1]])

    with pytest.raises(AssertionError, match=r"Dynamics\.rollout"):
        check_models(StatesOffByAStep(d.A, d.B, d.Q, d.c), m, x, 1.0)


@pytest.mark.parametrize("name", ["ekf", "ukf", "pf", "fls", "openloop"])
def test_step_checks_its_inputs_before_predicting(name):
    from estimators.testing import linear_problem

    prob = linear_problem(np.random.default_rng(11))
    est = create(name, prob.dynamics, prob.measurement, rng=np.random.default_rng(0))
    est.reset(prob.prior)
    before = est.estimate
    for bad in (np.inf, np.float64(-np.inf), [1.0, 2.0]):
        with pytest.raises(ValueError, match="y "):
            est.step(1.0, bad)
        np.testing.assert_array_equal(est.estimate.mean, before.mean)  # no half step
        np.testing.assert_array_equal(est.estimate.cov, before.cov)
    for bad_u in (np.nan, np.float64(np.inf), [1.0, np.nan]):
        with pytest.raises(ValueError, match="u contains NaN or inf"):
            est.step(bad_u, 1.0)
    # scalars of either float type take the same path as arrays
    a = create(name, prob.dynamics, prob.measurement, rng=np.random.default_rng(0))
    b = create(name, prob.dynamics, prob.measurement, rng=np.random.default_rng(0))
    a.reset(prob.prior)
    b.reset(prob.prior)
    for k in range(4):
        ga = a.step(float(prob.u[k]), np.float64(prob.y[k, 0]))
        gb = b.step(np.array([prob.u[k]]), prob.y[k])
        np.testing.assert_array_equal(ga.mean, gb.mean)
        np.testing.assert_array_equal(ga.cov, gb.cov)


def test_batch_ekf_gives_the_same_numbers_with_and_without_threads(dose_toy, rng, monkeypatch):
    """Above PARALLEL_MIN_BATCH runs the Kalman kernels go parallel, unless numba's
    threading layer is not thread-safe (then, as here when forced, they stay serial)."""
    import numba

    import estimators.kalman as kalman_module  # BatchEKF runs the EKF's kernels from here
    from estimators.compiled import PARALLEL_MIN_BATCH

    dyn, meas = dose_toy
    B, K = PARALLEL_MIN_BATCH + 7, 20
    u = np.where(np.arange(K)[None, :] < rng.integers(5, 15, B)[:, None], 70.0, 37.0)
    ys = np.abs(rng.normal(0.5, 0.3, (B, K)))
    ys[rng.random((B, K)) < 0.2] = np.nan

    def run() -> tuple[np.ndarray, np.ndarray]:
        b = BatchEKF(dyn, meas)
        b.reset(PRIOR, batch=B)
        for k in range(K):
            b.step(u[:, k], ys[:, k])
        return b.means, b.covs

    calls = []
    kernel = kalman_module.predict_cov_batch_parallel
    monkeypatch.setattr(
        kalman_module, "predict_cov_batch_parallel", lambda *a: calls.append(1) or kernel(*a)
    )
    threaded = run()
    if numba.get_num_threads() > 1 and kalman_module.parallel_safe():
        assert len(calls) == K  # the parallel kernel did run
    n_threaded = len(calls)
    monkeypatch.setattr(kalman_module, "parallel_safe", lambda: False)
    serial = run()
    assert len(calls) == n_threaded  # ... and not once it was ruled out
    for a, b in zip(threaded, serial, strict=True):
        np.testing.assert_array_equal(a, b)
