"""Pure kernels against textbook formulas."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import EstimatorError
from estimators.kalman import chol_solve, condition_on, nis, predict_moments, psd_repair


def _spd(rng, n, batch=()):
    A = rng.normal(size=(*batch, n, n))
    return A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(n)


@pytest.mark.parametrize("p", [1, 2, 3])
def test_chol_solve_matches_solve_batched(rng, p):
    S = _spd(rng, p, (4,))
    B = rng.normal(size=(4, p, 2))
    np.testing.assert_allclose(chol_solve(S, B), np.linalg.solve(S, B), rtol=1e-10)


def test_chol_solve_rejects_indefinite():
    with pytest.raises(EstimatorError):
        chol_solve(np.array([[1.0, 2.0], [2.0, 1.0]]), np.eye(2))
    with pytest.raises(EstimatorError):
        chol_solve(np.array([[0.0]]), np.eye(1))


@pytest.mark.parametrize("p", [1, 2])
def test_condition_on_matches_textbook(rng, p):
    n = 3
    x, P = rng.normal(size=n), _spd(rng, n)
    H, R = rng.normal(size=(p, n)), _spd(rng, p)
    y = rng.normal(size=p)
    res = condition_on(x, P, y, H @ x, H, R)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)  # reference only
    np.testing.assert_allclose(res.x, x + K @ (y - H @ x), rtol=1e-10)
    np.testing.assert_allclose(res.P, (np.eye(n) - K @ H) @ P, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.S, S, rtol=1e-12)
    e = y - H @ x
    assert res.nis == pytest.approx(float(e @ np.linalg.solve(S, e)), rel=1e-10)
    assert nis(e, S) == pytest.approx(res.nis, rel=1e-12)
    np.testing.assert_array_equal(res.P, res.P.T)


def test_batched_condition_equals_loop(rng):
    n, p, B = 2, 1, 5
    x, P = rng.normal(size=(B, n)), _spd(rng, n, (B,))
    H, R = rng.normal(size=(B, p, n)), _spd(rng, p, (B,))
    y = rng.normal(size=(B, p))
    res = condition_on(x, P, y, (H @ x[..., None])[..., 0], H, R)
    for b in range(B):
        one = condition_on(x[b], P[b], y[b], H[b] @ x[b], H[b], R[b])
        np.testing.assert_allclose(res.x[b], one.x, rtol=1e-13)
        np.testing.assert_allclose(res.P[b], one.P, rtol=1e-13)
        assert res.nis[b] == pytest.approx(one.nis, rel=1e-13)


def test_predict_moments(rng):
    P, F, Q = _spd(rng, 2), rng.normal(size=(2, 2)), _spd(rng, 2)
    _, P1 = predict_moments(np.ones(2), P, F, Q)
    np.testing.assert_allclose(P1, F @ P @ F.T + Q, rtol=1e-12)
    np.testing.assert_array_equal(P1, P1.T)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_psd_repair_counts_only_real_repairs(rng, n):
    good = _spd(rng, n)
    fixed, count = psd_repair(good)
    assert count == 0
    np.testing.assert_allclose(fixed, good, rtol=1e-15)
    bad = good - (np.linalg.eigvalsh(good)[0] + 0.5) * np.eye(n)
    batch = np.stack([good, bad, bad])
    fixed, count = psd_repair(batch)
    assert count == 2
    assert np.linalg.eigvalsh(fixed).min() >= -1e-12
    np.testing.assert_allclose(fixed[0], good, rtol=1e-15)


def test_joseph_update_equals_short_form_at_the_optimal_gain_and_stays_psd(rng):
    from estimators.kalman import joseph_update

    n, p = 3, 1
    P, H, R = _spd(rng, n), rng.normal(size=(p, n)), _spd(rng, p)
    K = np.linalg.solve(H @ P @ H.T + R, H @ P).T
    np.testing.assert_allclose(joseph_update(P, K, H, R), (np.eye(n) - K @ H) @ P, atol=1e-12)
    bad_gain = 5.0 * K  # far from optimal: the short form loses PSD, Joseph does not
    assert np.linalg.eigvalsh(joseph_update(P, bad_gain, H, R)).min() >= 0.0


def test_joseph_update_is_the_textbook_formula_over_broadcast_batches(rng):
    from estimators.kalman import joseph_update

    n, p, B = 4, 2, 5
    P, H, R = _spd(rng, n, (B,)), rng.normal(size=(p, n)), _spd(rng, p)
    K = rng.normal(size=(B, n, p))
    A = np.eye(n) - K @ H
    ref = A @ P @ np.swapaxes(A, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    out = joseph_update(P, K, H, R)  # H and R shared by the batch
    assert out.shape == (B, n, n)
    np.testing.assert_allclose(out, 0.5 * (ref + np.swapaxes(ref, -1, -2)), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(out, np.swapaxes(out, -1, -2))
    np.testing.assert_array_equal(joseph_update(P[0], K[0], H, R), out[0])
