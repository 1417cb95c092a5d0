"""Compiled one-belief kernels equal the numpy kernels of estimators.kalman."""

from __future__ import annotations

import numpy as np

from estimators.compiled import condition_scalar, predict_condition_scalar, predict_cov
from estimators.kalman import condition_on, predict_moments


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T + 0.1 * np.eye(n)


def test_predict_cov_equals_predict_moments_and_flags_indefinite() -> None:
    rng = np.random.default_rng(0)
    for n in (1, 2, 5, 7):
        F, P, Q = rng.normal(size=(n, n)), _spd(rng, n), _spd(rng, n)
        got, pd = predict_cov(F, P, Q)
        _, ref = predict_moments(np.zeros(n), P, F, Q)
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13 * np.abs(ref).max())
        np.testing.assert_array_equal(got, got.T)
        assert pd
        # a non-contiguous F (the NSS hands out a view of [F | G]) gives the same
        FG = np.hstack([F, np.ones((n, 1))])
        np.testing.assert_array_equal(predict_cov(FG[:, :n], P, Q)[0], got)
    Q = -np.eye(3)  # F P F^T + Q indefinite: flagged, so the caller repairs it
    assert not predict_cov(np.zeros((3, 3)), np.eye(3), Q)[1]


def test_condition_scalar_equals_condition_on() -> None:
    rng = np.random.default_rng(1)
    for n in (1, 3, 5):
        x, P = rng.normal(size=n), _spd(rng, n)
        h, r, y, yp = rng.normal(size=n), 0.3, 1.7, 0.2
        xn, Pn, s, pd = condition_scalar(x, P, y - yp, h, r)
        ref = condition_on(x, P, np.array([y]), np.array([yp]), h[None, :], np.array([[r]]))
        np.testing.assert_allclose(xn, ref.x, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(Pn, ref.P, rtol=1e-12, atol=1e-13 * np.abs(ref.P).max())
        assert abs(s - ref.S[0, 0]) <= 1e-13 * s
        np.testing.assert_array_equal(Pn, Pn.T)
        assert pd
    # a non-positive innovation variance is reported through S, nothing else is used
    assert not condition_scalar(np.zeros(2), np.zeros((2, 2)), 1.0, np.ones(2), 0.0)[2] > 0.0


def test_ekf_repairs_an_indefinite_prediction_and_counts_it() -> None:
    from estimators import Gaussian, create
    from estimators.linear import LinearMeasurement

    class BadNoise:  # a user model whose Q is indefinite
        state_names = ("a", "b")
        dt_s = 1.0
        dim = 2

        def f(self, x, u):
            return np.asarray(x, dtype=float)

        def jacobian(self, x, u):
            return np.eye(2), np.zeros((2, 1))

        def process_noise(self, x, u):
            return np.diag([0.1, -5.0])

    ekf = create("ekf", BadNoise(), LinearMeasurement([[1.0, 0.0]], [[1.0]]))
    ekf.reset(Gaussian(np.zeros(2), np.eye(2)))
    ekf.predict(0.0)
    assert ekf.last_step.repairs == 1
    lam = np.linalg.eigvalsh(ekf.estimate.cov)
    np.testing.assert_allclose(lam, [0.0, 1.1], atol=1e-12)
    ekf.update(0.5)
    assert ekf.last_step.repairs == 1 and ekf.last_step.updated
    two_calls = ekf.estimate
    # step() takes the fused kernel, which hands an indefinite prediction back to the
    # two-call path: the same estimate and the same count
    ekf.reset(Gaussian(np.zeros(2), np.eye(2)))
    fused = ekf.step(0.0, 0.5)
    assert ekf.last_step.repairs == 1 and ekf.last_step.updated
    np.testing.assert_array_equal(fused.mean, two_calls.mean)
    np.testing.assert_array_equal(fused.cov, two_calls.cov)


def test_fused_step_kernel_is_predict_then_condition_bitwise() -> None:
    rng = np.random.default_rng(3)
    for n in (1, 2, 5):
        F, P, Q = rng.normal(size=(n, n)), _spd(rng, n), _spd(rng, n)
        x_pred, h, e, r = rng.normal(size=n), rng.normal(size=n), 0.7, 0.2
        x, Pn, s, status = predict_condition_scalar(x_pred, P, F, Q, e, h, r)
        P_pred, pd = predict_cov(F, P, Q)
        x2, P2, s2, pd2 = condition_scalar(x_pred, P_pred, e, h, r)
        assert pd and pd2 and status == 0
        np.testing.assert_array_equal(x, x2)
        np.testing.assert_array_equal(Pn, P2)
        assert s == s2
    eye = np.eye(2)
    # an indefinite prediction: status 2, nothing conditioned
    assert predict_condition_scalar(np.zeros(2), eye, eye, -5.0 * eye, 0.1, np.ones(2), 1.0)[3] == 2
    # a non-positive innovation variance: status 3
    zero = np.zeros((2, 2))
    assert predict_condition_scalar(np.zeros(2), eye, eye, zero, 0.1, np.ones(2), -5.0)[3] == 3


def test_batch_kernels_equal_the_one_belief_kernels_bitwise() -> None:
    from estimators.compiled import condition_scalar_batch, predict_cov_batch

    rng = np.random.default_rng(2)
    B, n = 6, 4
    F = rng.normal(size=(B, n, n))
    P = np.stack([_spd(rng, n) for _ in range(B)])
    Q = np.stack([_spd(rng, n) for _ in range(B)])
    Q[2] = -10.0 * np.eye(n)  # one indefinite prediction in the batch
    Pb, pdb = predict_cov_batch(F, P, Q)
    x, h = rng.normal(size=(B, n)), rng.normal(size=(B, n))
    e, r = rng.normal(size=B), rng.uniform(0.1, 1.0, B)
    xb, Pcb, Sb, pdc = condition_scalar_batch(x, P, e, h, r)
    for b in range(B):
        P1, pd1 = predict_cov(F[b], P[b], Q[b])
        np.testing.assert_array_equal(Pb[b], P1)
        assert pdb[b] == pd1 == (b != 2)
        x1, Pc1, s1, pdc1 = condition_scalar(x[b], P[b], e[b], h[b], r[b])
        np.testing.assert_array_equal(xb[b], x1)
        np.testing.assert_array_equal(Pcb[b], Pc1)
        assert Sb[b] == s1 and pdc[b] == pdc1


def test_owned_gaussian_keeps_kernel_buffers_and_copies_views() -> None:
    from estimators import Gaussian

    P, _ = predict_cov(np.eye(3), np.eye(3), np.eye(3))
    x = np.zeros(3)
    g = Gaussian.handed_over(x, P)
    assert g.cov is P and g.mean is x  # handed over, not copied
    base = np.eye(4)
    view = base[:3, :3]
    h = Gaussian.handed_over(np.zeros(3), view)
    assert h.cov is not view and h.cov.base is None
    base[0, 0] = 5.0  # the owner of the view changes: the Gaussian does not
    assert h.cov[0, 0] == 1.0


def test_parallel_batch_kernels_equal_the_serial_ones_bitwise() -> None:
    import numba

    from estimators.compiled import (
        condition_scalar_batch,
        condition_scalar_batch_parallel,
        parallel_safe,
        predict_cov_batch,
        predict_cov_batch_parallel,
    )

    assert isinstance(parallel_safe(), bool)
    rng = np.random.default_rng(5)
    B, n = 300, 5  # several tasks of 64, the last one partial
    F = rng.normal(size=(B, n, n))
    P = np.stack([_spd(rng, n) for _ in range(B)])
    Q = np.stack([_spd(rng, n) for _ in range(B)])
    Q[77] = -10.0 * np.eye(n)
    x, h = rng.normal(size=(B, n)), rng.normal(size=(B, n))
    e, r = rng.normal(size=B), rng.uniform(0.1, 1.0, B)
    before = numba.get_num_threads()
    try:
        for threads in sorted({1, numba.config.NUMBA_NUM_THREADS}):
            numba.set_num_threads(threads)
            pred = predict_cov_batch_parallel(F, P, Q)
            for a, b in zip(pred, predict_cov_batch(F, P, Q), strict=True):
                np.testing.assert_array_equal(a, b)
            par = condition_scalar_batch_parallel(x, P, e, h, r)
            for a, b in zip(par, condition_scalar_batch(x, P, e, h, r), strict=True):
                np.testing.assert_array_equal(a, b)
    finally:
        numba.set_num_threads(before)
    assert not predict_cov_batch_parallel(F, P, Q)[1][77]


def test_batch_ekf_from_two_threads_at_once_gives_the_serial_results() -> None:
    """BatchEKF's parallel kernels (and the NSS's) may be entered from two threads."""
    from concurrent.futures import ThreadPoolExecutor

    from estimators import BatchEKF, Gaussian
    from estimators.linear import LinearDynamics, LinearMeasurement

    n, B = 3, 600
    dyn = LinearDynamics(0.9 * np.eye(n), np.ones((n, 1)), 0.01 * np.eye(n))
    meas = LinearMeasurement([[0.0, 1.0, 0.0]], [[0.1]])
    ys = np.random.default_rng(6).normal(size=(8, B))

    def run(_: int) -> np.ndarray:
        bekf = BatchEKF(dyn, meas)
        bekf.reset(Gaussian(np.zeros(n), np.eye(n)), batch=B)
        for y in ys:
            bekf.step(np.ones(B), y)
        return bekf.covs

    serial = run(0)
    with ThreadPoolExecutor(2) as pool:
        for covs in pool.map(run, range(4)):
            np.testing.assert_array_equal(covs, serial)
