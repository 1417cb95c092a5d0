"""The planner's compiled recursions (control.paths, the variance along a path) and its LP
solver (control.lp)."""

from __future__ import annotations

import numpy as np
import pytest

from control.lp import DenseLP
from control.paths import block_sensitivities
from estimators.compiled import predict_variance_along


def _random_path(rng: np.random.Generator, K: int = 12, n: int = 4):
    F = np.eye(n) + 0.2 * rng.normal(size=(K, n, n))
    G = rng.normal(size=(K, n, 1))
    A = rng.normal(size=(K, n, n))
    Q = 0.01 * A @ np.swapaxes(A, 1, 2)
    return F, G, Q


def test_block_sensitivities_equal_the_derivative_of_a_linear_rollout() -> None:
    """On a linear time-varying system the sensitivity is exact: the change of every
    state after a unit change of one block's input."""
    rng = np.random.default_rng(0)
    F, G, _ = _random_path(rng)
    block_of = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, -1, -1, -1])

    def rollout(v: np.ndarray) -> np.ndarray:
        x = np.zeros(F.shape[1])
        out = []
        for k in range(F.shape[0]):
            u = v[block_of[k]] if block_of[k] >= 0 else 0.0
            x = F[k] @ x + G[k, :, 0] * u
            out.append(x)
        return np.array(out)

    S = block_sensitivities(F, G, block_of, 3)
    base = rollout(np.zeros(3))
    for b in range(3):
        e = np.zeros(3)
        e[b] = 1.0
        np.testing.assert_allclose(S[:, :, b], rollout(e) - base, rtol=1e-12, atol=1e-12)
    # an input before block 1 starts does not move the states before it
    assert np.all(S[:3, :, 1] == 0.0)


def test_variance_along_is_the_kalman_predict() -> None:
    rng = np.random.default_rng(1)
    F, _, Q = _random_path(rng)
    A = rng.normal(size=(4, 4))
    P = A @ A.T
    expected = []
    for k in range(F.shape[0]):
        P = F[k] @ P @ F[k].T + Q[k]
        expected.append(P[2, 2])
    np.testing.assert_allclose(predict_variance_along(A @ A.T, F, Q, 2), expected, rtol=1e-12)


def test_the_lp_finds_a_known_vertex() -> None:
    """max x + y subject to x + 2 y <= 4, 3 x + y <= 6, 0 <= x, y <= 10: (1.6, 1.2)."""
    lp = DenseLP()
    A = np.array([[1.0, 2.0], [3.0, 1.0]])
    x = lp.solve(np.array([-1.0, -1.0]), A, np.array([4.0, 6.0]), np.zeros(2), np.full(2, 10.0))
    assert x is not None
    np.testing.assert_allclose(x, [1.6, 1.2], atol=1e-9)
    # the same solver again, another problem, an unbounded column
    x = lp.solve(np.array([1.0, -1.0]), A, np.array([4.0, 6.0]), np.zeros(2), np.array([1, np.inf]))
    assert x is not None
    np.testing.assert_allclose(x, [0.0, 2.0], atol=1e-9)


def test_an_infeasible_lp_gives_none_and_the_solver_goes_on() -> None:
    lp = DenseLP()
    # x <= -1 with x >= 0
    assert lp.solve(np.ones(1), np.ones((1, 1)), np.array([-1.0]), np.zeros(1), np.ones(1)) is None
    x = lp.solve(-np.ones(1), np.ones((1, 1)), np.array([0.5]), np.zeros(1), np.ones(1))
    assert x is not None and x[0] == pytest.approx(0.5)


def test_a_pickled_lp_starts_a_fresh_solver() -> None:
    import pickle

    lp = DenseLP()
    lp.solve(-np.ones(1), np.ones((1, 1)), np.array([0.5]), np.zeros(1), np.ones(1))
    copy = pickle.loads(pickle.dumps(lp))
    x = copy.solve(-np.ones(1), np.ones((1, 1)), np.array([0.25]), np.zeros(1), np.ones(1))
    assert x is not None and x[0] == pytest.approx(0.25)
