"""The multiple-model estimator ``mm`` (MMAE): a bank of EKFs over a parameter grid.

Checked against references written here from the textbook formulas: with no
parameter states it is the EKF; with one grid point it is the EKF whose parameters
are pinned (prior variance and process noise zero); on a linear system with a
constant measurement bias on the grid, each member is the Kalman filter that knows
the bias, the weights are the members' Gaussian likelihoods, and the true member's
weight goes to 1.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

import nss
from estimators import create
from estimators.augment import ConstantStates
from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.gaussian import Gaussian
from estimators.linear import LinearDynamics, LinearMeasurement
from estimators.multiple_model import (
    MAX_MEMBERS,
    MMConfig,
    MultipleModelEstimator,
    PinnedParameters,
)
from estimators.testing import LinearProblem, kalman_reference, linear_problem
from plant import CemMeasurement

SD_BIAS = 0.7 / math.sqrt(3.0)
"""The bias's prior sd: with 3 points the grid is -0.7, 0, 0.7 (span sqrt(3))."""
BIAS = 0.7


def _biased(steps: int = 40, bias: float = BIAS, seed: int = 3) -> tuple[LinearProblem, Any]:
    """The suite's linear system with a constant bias on its measurement, ``y = H x + b``."""
    base = linear_problem(np.random.default_rng(seed), steps=steps)
    dyn = ConstantStates(base.dynamics, ("bias",), walk_std=0.01)
    meas = LinearMeasurement([[1.0, 0.5, 1.0]], base.measurement.R)
    prior = Gaussian([*base.prior.mean, 0.0], np.diag([0.5, 0.3, SD_BIAS**2]))
    return LinearProblem(base.dynamics, meas, prior, base.u, base.y + bias, base.x), dyn


def _kf_known_bias(
    problem: LinearProblem, bias: float, steps: int | None = None, noise_scale: float = 1.0
):
    """Textbook KF of the 2-state system with the bias known (and the measurement noise
    ``noise_scale`` times the assumed): means, covs, y_hat, S per step."""
    d = problem.dynamics
    H = problem.measurement.H[:, :2]
    R = noise_scale * problem.measurement.R
    x = problem.prior.mean[:2].copy()
    P = problem.prior.cov[:2, :2].copy()
    means, covs, y_hat, S_all = [x], [P], [], []
    K = len(problem.u) if steps is None else steps
    for k in range(K):
        x = d.A @ x + d.B[:, 0] * problem.u[k] + d.c
        P = d.A @ P @ d.A.T + d.Q
        yk = problem.y[k]
        if np.any(np.isnan(yk)):
            y_hat.append(None)
            S_all.append(None)
        else:
            yh = H @ x + bias
            S = H @ P @ H.T + R
            G = np.linalg.solve(S, H @ P).T
            x = x + G @ (yk - yh)
            P = (np.eye(2) - G @ H) @ P
            y_hat.append(yh)
            S_all.append(S)
        means.append(x)
        covs.append(P)
    return np.array(means), np.array(covs), y_hat, S_all


def _log_normal(y: np.ndarray, mean: np.ndarray, S: np.ndarray) -> float:
    e = y - mean
    return float(
        -0.5 * (e @ np.linalg.solve(S, e) + np.log(np.linalg.det(S)) + len(y) * np.log(2 * np.pi))
    )


# -------------------------------------------------------------- no parameters


def test_without_parameter_states_it_is_the_ekf() -> None:
    problem = linear_problem(np.random.default_rng(5), steps=30)
    ekf = create("ekf", problem.dynamics, problem.measurement)
    mm = create("mm", problem.dynamics, problem.measurement, {"points": 5})
    assert mm.members == 1
    for est in (ekf, mm):
        est.reset(problem.prior)
    for k in range(len(problem.u)):
        ga = ekf.step(problem.u[k], problem.y[k])
        gb = mm.step(problem.u[k], problem.y[k])
        np.testing.assert_allclose(gb.mean, ga.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(gb.cov, ga.cov, rtol=1e-12, atol=1e-12)
        a, b = ekf.last_step, mm.last_step
        assert a.updated == b.updated and a.repairs == b.repairs
        if a.updated:
            np.testing.assert_allclose(b.innovation, a.innovation, rtol=1e-12)
            np.testing.assert_allclose(b.innovation_cov, a.innovation_cov, rtol=1e-12)
            assert b.nis == pytest.approx(a.nis, rel=1e-12) and b.ess == 1.0
    np.testing.assert_array_equal(mm.weights, [1.0])


def test_without_parameter_states_it_is_the_ekf_on_the_shipped_nss() -> None:
    dyn = nss.load_dynamics("default")
    meas = CemMeasurement(rel_std=0.115, floor_min=0.005, dose_index=1)
    prior = Gaussian(dyn.rest_state(), np.diag([0.25, 1e-4] + [1.0] * (dyn.dim - 2)))
    ekf, mm = create("ekf", dyn, meas), create("mm", dyn, meas)
    u = np.r_[np.full(60, 65.0), np.full(20, 37.0)]
    y = np.full((80, 1), np.nan)
    x = dyn.rest_state()
    for k in range(80):
        x = dyn.f(x, u[k])
        if k % 3:
            y[k] = x[1] * 1.1
    ekf.reset(prior)
    mm.reset(prior)
    a, b = ekf.run(u, y), mm.run(u, y)
    np.testing.assert_allclose(b.means, a.means, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.covs, a.covs, rtol=1e-12, atol=1e-14)


# ----------------------------------------------------------- one grid point


def test_one_point_is_the_ekf_with_the_parameters_pinned() -> None:
    problem, dyn = _biased()
    mm = create("mm", dyn, problem.measurement, {"points": 1})
    assert mm.members == 1
    pinned = problem.prior.cov.copy()
    pinned[2, :] = pinned[:, 2] = 0.0
    ekf = create("ekf", PinnedParameters(dyn), problem.measurement)
    ekf.reset(Gaussian(problem.prior.mean, pinned))
    mm.reset(problem.prior)
    np.testing.assert_array_equal(mm.grid, [[0.0]])
    for k in range(len(problem.u)):
        ga = ekf.step(problem.u[k], problem.y[k])
        gb = mm.step(problem.u[k], problem.y[k])
        np.testing.assert_allclose(gb.mean, ga.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(gb.cov, ga.cov, rtol=1e-12, atol=1e-12)
        assert gb.cov[2, 2] == 0.0 and gb.mean[2] == 0.0  # the bias stays pinned
        if ekf.last_step.updated:
            assert mm.last_step.nis == pytest.approx(ekf.last_step.nis, rel=1e-12)


def test_pinned_parameters_zero_the_parameter_noise_only() -> None:
    _, dyn = _biased()
    pinned = PinnedParameters(dyn)
    assert pinned.state_names == dyn.state_names and pinned.dim == 3
    x = np.array([[1.0, -0.5, 0.3], [0.2, 0.1, -0.4]])
    Q, Q0 = pinned.process_noise(x, 1.0), dyn.process_noise(x, 1.0)
    assert Q.shape == (2, 3, 3)
    np.testing.assert_array_equal(Q[:, :2, :2], Q0[:, :2, :2])
    assert not Q[:, 2, :].any() and not Q[:, :, 2].any() and Q0[0, 2, 2] > 0
    fx, F, Q1 = pinned.linearize(x[0], 1.0)
    np.testing.assert_array_equal(fx, dyn.f(x[0], 1.0))
    np.testing.assert_array_equal(F, dyn.jacobian(x[0], 1.0)[0])
    np.testing.assert_array_equal(Q1, Q[0])


def test_members_start_from_the_prior_conditioned_on_their_parameters() -> None:
    problem, dyn = _biased()
    cov = np.array([[0.5, 0.1, 0.2], [0.1, 0.3, -0.1], [0.2, -0.1, 0.4]])
    prior = Gaussian([1.0, 0.0, 0.1], cov)
    mm = create("mm", dyn, problem.measurement, {"points": 5, "span": 2.0})
    mm.reset(prior)
    theta = 0.1 + 2.0 * np.sqrt(0.4) * np.linspace(-1, 1, 5)
    np.testing.assert_allclose(mm.grid[:, 0], theta, rtol=1e-15)
    gain = cov[:2, 2] / cov[2, 2]
    schur = cov[:2, :2] - np.outer(gain, cov[2, :2])
    for i, t in enumerate(theta):
        np.testing.assert_allclose(
            mm.member_means[i], [*(prior.mean[:2] + gain * (t - 0.1)), t], rtol=1e-13
        )
        np.testing.assert_allclose(mm.member_covs[i][:2, :2], schur, rtol=1e-13)
        assert not mm.member_covs[i][2].any()
    # initial weights: the prior density at the grid points, normalised
    dens = np.exp(-0.5 * (theta - 0.1) ** 2 / 0.4)
    np.testing.assert_allclose(mm.weights, dens / dens.sum(), rtol=1e-13)
    uniform = create("mm", dyn, problem.measurement, {"points": 5, "initial_weights": "uniform"})
    uniform.reset(prior)
    np.testing.assert_allclose(uniform.weights, np.full(5, 0.2), rtol=1e-15)


def test_the_grid_is_the_product_over_the_parameter_states() -> None:
    problem, dyn = _biased()
    two = ConstantStates(dyn, ("gain",), 0.0)
    meas = LinearMeasurement([[1.0, 0.5, 1.0, 0.0]], problem.measurement.R)
    mm = create("mm", two, meas, {"points": 3})
    assert mm.members == 9 and mm.parameter_names == ("bias", "gain")
    mm.reset(Gaussian([1.0, 0.0, 0.5, -1.0], np.diag([0.5, 0.3, 0.75, 3.0])))
    b = 0.5 + 1.5 * np.array([-1.0, 0.0, 1.0])
    g = -1.0 + 3.0 * np.array([-1.0, 0.0, 1.0])
    expected = np.array([[bi, gi] for bi in b for gi in g])
    np.testing.assert_allclose(mm.grid, expected, rtol=1e-15)
    mm.step(0.5, 2.0)  # the bank runs; every member keeps its values
    np.testing.assert_array_equal(mm.member_means[:, 2:], mm.grid)


# ------------------------------------------------------------- the weights


def test_the_weights_are_the_members_gaussian_likelihoods() -> None:
    problem, dyn = _biased()
    mm = create("mm", dyn, problem.measurement, {"points": 3, "weight_floor": 0.0})
    mm.reset(problem.prior)
    grid = mm.grid[:, 0]
    np.testing.assert_allclose(grid, [-BIAS, 0.0, BIAS], rtol=1e-15)
    logw = -0.5 * grid**2 / SD_BIAS**2  # the prior density at the grid points
    refs = [_kf_known_bias(problem, b, steps=2) for b in grid]
    w_before = np.exp(logw - np.logaddexp.reduce(logw))
    for k in range(2):
        mm.step(problem.u[k], problem.y[k])
        y_hats = np.array([r[2][k] for r in refs])
        S_all = np.array([r[3][k] for r in refs])
        loglik = [_log_normal(problem.y[k], y_hats[i], S_all[i]) for i in range(3)]
        # the mixture's predicted measurement, under the weights before the step
        y_mix = w_before @ y_hats
        S_mix = sum(
            w_before[i] * (S_all[i] + np.outer(y_hats[i] - y_mix, y_hats[i] - y_mix))
            for i in range(3)
        )
        info = mm.last_step
        np.testing.assert_allclose(info.innovation, problem.y[k] - y_mix, rtol=1e-12)
        np.testing.assert_allclose(info.innovation_cov, S_mix, rtol=1e-12)
        e = problem.y[k] - y_mix
        assert info.nis == pytest.approx(float(e @ np.linalg.solve(S_mix, e)), rel=1e-12)
        logw = logw + loglik
        w = np.exp(logw - np.logaddexp.reduce(logw))
        np.testing.assert_allclose(mm.weights, w, rtol=1e-10)
        assert info.ess == pytest.approx(1.0 / np.sum(w**2), rel=1e-12)
        for i in range(3):  # each member is the KF that knows its bias
            np.testing.assert_allclose(mm.member_means[i, :2], refs[i][0][k + 1], rtol=1e-10)
            np.testing.assert_allclose(mm.member_covs[i, :2, :2], refs[i][1][k + 1], rtol=1e-10)
        w_before = w


def test_noise_scales_are_hypotheses_weighed_like_the_grids_points() -> None:
    # Each grid point once per scale (the scale fastest): member (bias b, scale s) is the
    # KF that knows the bias and has the noise s R, weighted by its likelihood under the
    # prior on b and the scales' prior weights (MMAE over both is exact here).
    problem, dyn = _biased()
    scales, prior_s = (0.5, 1.0, 3.0), (2.0, 5.0, 3.0)
    cfg = {
        "points": 3,
        "weight_floor": 0.0,
        "noise_scales": scales,
        "noise_scale_weights": prior_s,
    }
    mm = create("mm", dyn, problem.measurement, cfg)
    mm.reset(problem.prior)
    assert mm.members == 9
    pairs = [(b, s) for b in (-BIAS, 0.0, BIAS) for s in scales]
    np.testing.assert_allclose(mm.grid[:, 0], [b for b, _ in pairs], rtol=1e-15)
    refs = [_kf_known_bias(problem, b, steps=5, noise_scale=s) for b, s in pairs]
    w_s = dict(zip(scales, prior_s, strict=True))
    logw = np.array([-0.5 * b**2 / SD_BIAS**2 + np.log(w_s[s]) for b, s in pairs])
    w0 = np.exp(logw - np.logaddexp.reduce(logw))
    np.testing.assert_allclose(mm.weights, w0, rtol=1e-12)
    np.testing.assert_allclose(w0.reshape(3, 3).sum(axis=0), np.array(prior_s) / 10, rtol=1e-12)
    for k in range(5):
        mm.step(problem.u[k], problem.y[k])
        if refs[0][2][k] is not None:
            logw = logw + [_log_normal(problem.y[k], r[2][k], r[3][k]) for r in refs]
        w = np.exp(logw - np.logaddexp.reduce(logw))
        np.testing.assert_allclose(mm.weights, w, rtol=1e-10)
        assert mm.noise_scale == pytest.approx(w @ [s for _, s in pairs], rel=1e-12)
        for i, r in enumerate(refs):
            np.testing.assert_allclose(mm.member_means[i, :2], r[0][k + 1], rtol=1e-10)
            np.testing.assert_allclose(mm.member_covs[i, :2, :2], r[1][k + 1], rtol=1e-10)


def test_one_member_at_another_noise_scale_is_the_kalman_filter_told_it() -> None:
    problem, dyn = _biased()
    mm = create("mm", dyn, problem.measurement, {"points": 1, "noise_scales": (2.5,)})
    mm.reset(problem.prior)
    mm.run(problem.u, problem.y)
    means, covs, _, _ = _kf_known_bias(problem, 0.0, noise_scale=2.5)
    np.testing.assert_allclose(mm.member_means[0, :2], means[-1], rtol=1e-10)
    np.testing.assert_allclose(mm.member_covs[0, :2, :2], covs[-1], rtol=1e-10)


def test_a_bank_over_noise_scales_alone_learns_the_sensors_noise() -> None:
    # No parameter states: a bank of Kalman filters that differ only in R. Readings
    # whose noise has 4 times the assumed variance put the weight on the scale 4.
    base = linear_problem(np.random.default_rng(8), steps=400, missing=())
    rng = np.random.default_rng(9)
    sd = 2.0 * math.sqrt(base.measurement.R[0, 0])
    y = base.x[1:] @ base.measurement.H.T + rng.normal(0.0, sd, (400, 1))
    cfg = {"noise_scales": (0.25, 1, 4), "weight_floor": 0.0}
    mm = create("mm", base.dynamics, base.measurement, cfg)
    with pytest.raises(EstimatorError, match="reset"):
        _ = mm.noise_scale
    mm.reset(base.prior)
    assert mm.members == 3 and mm.noise_scale == pytest.approx(7.0 / 4.0)
    mm.run(base.u, y)
    assert mm.weights[2] > 1 - 1e-9 and mm.noise_scale == pytest.approx(4.0, rel=1e-8)
    told = LinearProblem(
        base.dynamics,
        LinearMeasurement(base.measurement.H, 4.0 * base.measurement.R),
        base.prior,
        base.u,
        y,
        base.x,
    )
    means, covs, _, _ = kalman_reference(told)
    np.testing.assert_allclose(mm.estimate.mean, means[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(mm.estimate.cov, covs[-1], rtol=0, atol=1e-9)
    # one scale: no bank, no learning (the EKF itself); a scale other than 1 is used
    assert create("mm", base.dynamics, base.measurement).noise_scale is None
    four = create("mm", base.dynamics, base.measurement, {"noise_scales": (4.0,)})
    four.reset(base.prior)
    four.run(base.u, y)
    assert four.members == 1 and four.noise_scale is None
    np.testing.assert_allclose(four.estimate.mean, means[-1], rtol=1e-12)
    np.testing.assert_allclose(four.estimate.cov, covs[-1], rtol=1e-12)


def test_the_estimate_is_the_mixtures_moments() -> None:
    problem, dyn = _biased(bias=0.3)
    mm = create("mm", dyn, problem.measurement, {"points": 5})
    mm.reset(problem.prior)
    for k in range(3):
        g = mm.step(problem.u[k], problem.y[k])
        w, m, P = mm.weights, mm.member_means, mm.member_covs
        mean = w @ m
        d = m - mean
        cov = np.einsum("i,ijk->jk", w, P) + (d * w[:, None]).T @ d
        spacing = mm.grid[1, 0] - mm.grid[0, 0]
        cov[2, 2] += spacing**2 / 12.0  # the grid cell's own variance (Sheppard)
        np.testing.assert_allclose(g.mean, mean, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(g.cov, cov, rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(g.cov, g.cov.T)
        assert np.linalg.eigvalsh(g.cov)[0] > 0  # the bias's spread over the bank


def test_the_true_member_wins_and_the_estimate_becomes_its_kalman_filter() -> None:
    # the bias is weakly identifiable here (the input barely excites the states):
    # the true member's weight passes 0.99 after about 300 steps, 1 - 1e-7 by 1000
    problem, dyn = _biased(steps=1000)
    mm = create("mm", dyn, problem.measurement, {"points": 3})
    mm.reset(problem.prior)
    traj = mm.run(problem.u, problem.y)
    w = mm.weights
    assert mm.grid[2, 0] == pytest.approx(BIAS) and w[2] > 1 - 1e-6
    assert traj.ess[-1] == pytest.approx(1.0, abs=1e-5)
    means, covs, _, _ = _kf_known_bias(problem, BIAS)
    np.testing.assert_allclose(mm.member_means[2, :2], means[-1], rtol=1e-9)
    np.testing.assert_allclose(traj.means[-1, :2], means[-1], rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.covs[-1, :2, :2], covs[-1], rtol=0, atol=1e-6)
    assert traj.means[-1, 2] == pytest.approx(BIAS, abs=1e-6)
    # the bank is sure of its grid point: what is left is the cell's width (spacing^2 / 12)
    spacing = mm.grid[1, 0] - mm.grid[0, 0]
    assert traj.covs[-1, 2, 2] == pytest.approx(spacing**2 / 12.0, rel=1e-5)


def test_the_weight_floor_lets_a_member_recover() -> None:
    problem, dyn = _biased(steps=500, seed=4)
    y = problem.y.copy()
    y[300:] -= 2 * BIAS  # the bias jumps from +0.7 to -0.7 (grid points 2 and 0)
    weights = {}
    for floor in (1e-8, 0.0):
        mm = create("mm", dyn, problem.measurement, {"points": 3, "weight_floor": floor})
        mm.reset(problem.prior)
        mm.run(problem.u[:300], y[:300])
        assert mm.weights[2] > 0.9999
        weights[floor, "jump"] = mm.weights[0]
        mm.run(problem.u[300:], y[300:])
        weights[floor, "end"] = mm.weights[0]
    assert weights[1e-8, "jump"] == pytest.approx(1e-8, rel=1e-6)  # held at the floor
    assert weights[0.0, "jump"] < 1e-20  # without it: all but gone
    assert weights[1e-8, "end"] > 0.99  # so it recovers within 200 steps,
    assert weights[0.0, "end"] < 1e-9  # which it cannot from 1e-20


def test_a_missing_measurement_leaves_the_weights_unchanged() -> None:
    problem, dyn = _biased()
    mm = create("mm", dyn, problem.measurement, {"points": 3})
    mm.reset(problem.prior)
    mm.step(problem.u[0], problem.y[0])
    w = mm.weights
    mm.step(problem.u[1], np.nan)
    np.testing.assert_array_equal(mm.weights, w)
    assert not mm.last_step.updated and mm.last_step.ess == pytest.approx(1 / np.sum(w**2))


class _BiasFirst:
    """``dyn`` (states ``a, b, bias``) with its states reordered ``bias, a, b``."""

    perm = np.array([2, 0, 1])

    def __init__(self, dyn: Any) -> None:
        self._dyn = dyn
        self.dt_s = dyn.dt_s
        self.state_names = ("bias", "a", "b")
        self.state_groups = {"parameters": ("bias",), "physical": ("a", "b")}
        self.dim = 3

    def _in(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., np.argsort(self.perm)]

    def f(self, x, u):
        return self._dyn.f(self._in(x), u)[..., self.perm]

    def jacobian(self, x, u):
        F, G = self._dyn.jacobian(self._in(x), u)
        return F[..., self.perm[:, None], self.perm], G[..., self.perm, :]

    def process_noise(self, x, u):
        return self._dyn.process_noise(self._in(x), u)[..., self.perm[:, None], self.perm]


def test_parameter_states_anywhere_in_the_layout() -> None:
    problem, dyn = _biased()
    perm = _BiasFirst.perm
    first = _BiasFirst(dyn)
    H = problem.measurement.H[:, perm]
    meas = LinearMeasurement(H, problem.measurement.R)
    prior = Gaussian(problem.prior.mean[perm], problem.prior.cov[np.ix_(perm, perm)])
    a = create("mm", dyn, problem.measurement, {"points": 5})
    b = create("mm", first, meas, {"points": 5})
    a.reset(problem.prior)
    b.reset(prior)
    ta, tb = a.run(problem.u, problem.y), b.run(problem.u, problem.y)
    np.testing.assert_allclose(tb.means, ta.means[:, perm], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(tb.covs, ta.covs[:, perm[:, None], perm], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(b.weights, a.weights, rtol=1e-12)


def test_a_partly_missing_measurement_uses_the_observed_components() -> None:
    problem, dyn = _biased()
    H1 = problem.measurement.H
    two = LinearMeasurement(np.vstack([H1, [[0.0, 1.0, 0.0]]]), np.diag([0.04, 0.09]))
    one = LinearMeasurement(H1, [[0.04]])
    a, b = create("mm", dyn, two), create("mm", dyn, one)
    a.reset(problem.prior)
    b.reset(problem.prior)
    for k in range(5):
        y = problem.y[k, 0]
        ga = a.step(problem.u[k], [y, np.nan])
        gb = b.step(problem.u[k], y)
        np.testing.assert_allclose(ga.mean, gb.mean, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(a.weights, b.weights, rtol=1e-13)
    ga = a.step(problem.u[5], [problem.y[5, 0], 0.3])  # both seen: a 2-d innovation
    info = a.last_step
    assert info.innovation.shape == (2,) and info.innovation_cov.shape == (2, 2)
    e, S = info.innovation, info.innovation_cov
    assert info.nis == pytest.approx(float(e @ np.linalg.solve(S, e)), rel=1e-12)
    assert abs(a.weights.sum() - 1.0) < 1e-14


# ------------------------------------------------------------ configuration


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ({"points": 4}, "odd"),
        ({"points": 0}, "odd"),
        ({"span": 0.0}, "span"),
        ({"weight_floor": -1e-3}, "weight_floor"),
        ({"initial_weights": "flat"}, "initial_weights"),
        ({"noise_scales": ()}, "noise_scales"),
        ({"noise_scales": (1.0, -2.0)}, "noise_scales"),
        ({"noise_scales": (1.0, math.inf)}, "noise_scales"),
        ({"noise_scales": "1,4"}, "noise_scales"),
        ({"noise_scales": (1.0, True)}, "noise_scales"),
        ({"noise_scales": (1.0, 4.0, 1.0)}, "twice"),
        ({"noise_scales": (1.0, 4.0), "noise_scale_weights": (1.0,)}, "one per noise scale"),
        ({"noise_scales": (1.0, 4.0), "noise_scale_weights": (1.0, 0.0)}, "positive"),
        ({"noise_scales": (1.0, 4.0), "noise_scale_weights": "1,1"}, "noise_scale_weights"),
    ],
)
def test_bad_configs_are_refused(config, match) -> None:
    with pytest.raises(EstimatorConfigError, match=match):
        MMConfig(**config)


def test_the_bank_size_is_capped() -> None:
    problem, dyn = _biased()
    many = ConstantStates(dyn, ("p1", "p2"), 0.0)  # 3 parameter states
    meas = LinearMeasurement([[1.0, 0.5, 1.0, 0.0, 0.0]], problem.measurement.R)
    assert create("mm", many, meas, {"points": 9}).members == 729
    with pytest.raises(EstimatorConfigError, match=f"more than {MAX_MEMBERS}"):
        create("mm", many, meas, {"points": 11})
    with pytest.raises(EstimatorConfigError, match="weight_floor"):
        MultipleModelEstimator(dyn, problem.measurement, MMConfig(weight_floor=0.4))


def _with_inner_parameter() -> tuple[Any, LinearMeasurement, Gaussian, np.ndarray, np.ndarray]:
    """A model whose own parameter state ``drift`` (a constant input to x0) is a state of
    the core, and a measurement bias appended: ``y = x0 + 0.5 x1 + bias``."""
    A = [[0.9, 0.1, 1.0], [0.0, 0.8, 0.0], [0.0, 0.0, 1.0]]
    core = LinearDynamics(
        A, [[0.1], [0.2], [0.0]], np.diag([1e-3, 1e-3, 1e-6]), state_names=("x0", "x1", "drift")
    )
    core.state_groups = {"physical": ("x0", "x1"), "parameters": ("drift",)}
    dyn = ConstantStates(core, ("bias",), 0.0)
    meas = LinearMeasurement([[1.0, 0.5, 0.0, 1.0]], [[0.01]])
    prior = Gaussian([0.0, 0.0, 0.0, 0.0], np.diag([0.1, 0.1, 0.04, 0.25]))
    rng = np.random.default_rng(5)
    u = rng.uniform(-1.0, 1.0, 30)
    x = np.array([0.2, -0.1, 0.05, 0.3])
    ys = []
    for uk in u:
        x = dyn.f(x, uk)
        ys.append([x[0] + 0.5 * x[1] + x[3] + rng.normal(0.0, 0.1)])
    return dyn, meas, prior, u, np.array(ys)


def test_grid_states_leave_the_other_parameters_to_each_members_filter() -> None:
    dyn, meas, prior, u, y = _with_inner_parameter()
    mm = create("mm", dyn, meas, {"points": 1, "grid_states": ["bias"]})
    assert mm.members == 1 and mm.parameter_names == ("bias",)
    pinned = prior.cov.copy()
    pinned[3, :] = pinned[:, 3] = 0.0
    ekf = create("ekf", PinnedParameters(dyn, (3,)), meas)
    ekf.reset(Gaussian(prior.mean, pinned))
    mm.reset(prior)
    for k in range(len(u)):
        ga, gb = ekf.step(u[k], y[k]), mm.step(u[k], y[k])
        np.testing.assert_allclose(gb.mean, ga.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(gb.cov, ga.cov, rtol=1e-12, atol=1e-12)
    assert gb.cov[3, 3] == 0.0  # the gridded bias is pinned ...
    assert 0.0 < gb.cov[2, 2] < 0.5 * prior.cov[2, 2]  # ... the drift is estimated
    assert create("mm", dyn, meas, {"points": 3, "grid_states": ["bias"]}).members == 3
    assert create("mm", dyn, meas, {"points": 3}).members == 9


def test_bad_grid_states_are_one_error() -> None:
    dyn, meas, *_ = _with_inner_parameter()
    with pytest.raises(EstimatorConfigError, match="not a parameter state"):
        create("mm", dyn, meas, {"grid_states": ["x0"]})
    with pytest.raises(EstimatorConfigError, match="appended constant state"):
        create("mm", dyn, meas, {"grid_states": ["drift"]})
    with pytest.raises(EstimatorConfigError, match="list of state names"):
        MMConfig(grid_states="bias")


# ------------------------------------------------------ the shipped NSS model


def test_the_bank_runs_on_the_shipped_nss_with_a_sensor_shift() -> None:
    base = nss.load_dynamics("default")
    dyn = ConstantStates(base, ("sensor_shift",), 1e-4)
    n = base.dim  # the shift's index
    meas = CemMeasurement(rel_std=0.115, floor_min=0.005, dose_index=1, shift_index=n)
    prior = Gaussian(np.r_[base.rest_state(), 0.0], np.diag([0.25, 1e-4] + [1] * (n - 2) + [0.12]))
    mm = create("mm", dyn, meas, {"points": 5})
    mm.reset(prior)
    u = np.r_[np.full(120, 65.0), np.full(30, 37.0)]
    x, y = base.rest_state(), np.empty((150, 1))
    rng = np.random.default_rng(2)
    for k in range(150):  # a shift on the grid, and the sensor noise the model assumes
        x = base.f(x, u[k])
        y[k] = x[1] * (1 + mm.grid[3, 0]) + 0.115 * math.hypot(x[1], 0.005) * rng.normal()
    traj = mm.run(u, y)
    assert np.all(np.isfinite(traj.means)) and traj.repairs.sum() == 0
    assert mm.weights[3] > 0.99
    # each member equals an EKF with its shift pinned, over the pinned model
    ekf = create("ekf", PinnedParameters(dyn), meas)
    member = np.diag(prior.cov).copy()
    member[n] = 0.0
    ekf.reset(Gaussian([*prior.mean[:n], mm.grid[3, 0]], np.diag(member)))
    ref = ekf.run(u, y)
    np.testing.assert_allclose(mm.member_means[3], ref.means[-1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(mm.member_covs[3], ref.covs[-1], rtol=1e-8, atol=1e-14)
    # ... and so with the dose's lognormal increment compensated, which widens it
    lognormal = {"lognormal_increments": ["CEM_min"]}
    mm_ln = create("mm", dyn, meas, {"points": 5, **lognormal})
    mm_ln.reset(prior)
    mm_ln.run(u, y)
    ekf_ln = create("ekf", PinnedParameters(dyn), meas, lognormal)
    ekf_ln.reset(Gaussian([*prior.mean[:n], mm.grid[3, 0]], np.diag(member)))
    ref_ln = ekf_ln.run(u, y)
    np.testing.assert_allclose(mm_ln.member_means[3], ref_ln.means[-1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(mm_ln.member_covs[3], ref_ln.covs[-1], rtol=1e-8, atol=1e-14)
    assert ref_ln.covs[60, 0, 0] > ref.covs[60, 0, 0]  # T while the dose rises
    with pytest.raises(EstimatorConfigError, match="a gridded parameter state"):
        create("mm", dyn, meas, {"lognormal_increments": ["sensor_shift"]})
    with pytest.raises(EstimatorConfigError, match=r"^mm: lognormal_increments: no state named"):
        create("mm", dyn, meas, {"lognormal_increments": ["dose"]})


def test_each_gridded_state_reports_its_own_cells_variance() -> None:
    # two parameters of different prior spread: each gets (its spacing)^2 / 12
    dyn = ConstantStates(LinearDynamics([[0.9]], [[0.0]], [[0.01]]), ("a", "b"))
    meas = LinearMeasurement([[1.0, 1.0, 0.5]], [[0.01]])
    mm = create("mm", dyn, meas, {"points": 3, "initial_weights": "uniform"})
    prior = Gaussian([0.0, 0.0, 0.0], np.diag([1.0, 0.04, 0.25]))
    mm.reset(prior)
    g = mm.estimate
    grid = mm.grid
    for j, sd in enumerate((0.2, 0.5)):
        spacing = math.sqrt(3.0) * sd  # 3 points over +- sqrt(3) sd
        discrete = float(np.mean((grid[:, j] - grid[:, j].mean()) ** 2))
        assert g.cov[1 + j, 1 + j] == pytest.approx(discrete + spacing**2 / 12.0, rel=1e-12)
    assert g.cov[1, 2] == pytest.approx(0.0, abs=1e-15)  # the grid is a product: no coupling
