"""The regularised particle filter: its kernel, Liu-West shrinkage, and what they buy.

Values are checked three ways: bit for bit against a replay of the estimator's
generator (the algorithm, exactly), as sample moments over many draws with
tolerances derived from the sample size (the kernel's covariance, Liu-West's
preservation of the parameters' mean and variance), and against the exact Kalman
filter on linear-Gaussian systems with small process noise (what the kernel is
for: the unregularised filter's particles collapse there, the regularised one's do
not).
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import pytest
from scipy import stats

from estimators import (
    EstimatorConfigError,
    Gaussian,
    LinearDynamics,
    LinearMeasurement,
    ParticleFilter,
    PFConfig,
    create,
)
from estimators.particle import (
    kernel_move,
    liu_west_shrinkage,
    silverman_bandwidth,
    weighted_moments,
)
from estimators.registry import make_config
from estimators.resampling import systematic
from estimators.testing import LinearProblem, kalman_reference

KERNELS = ("gaussian_kernel", "shrinkage_kernel")


class DriftWithParameter(LinearDynamics):
    """``x = [theta, pos]``: a constant drift ``theta`` (a parameter state) moves ``pos``.

    ``theta' = theta + w_theta``, ``pos' = pos + dt theta + w_pos``; ``q_theta = 0``
    makes ``theta`` exactly constant (the filter's parameter particles then change only
    through resampling and the Liu-West move).
    """

    state_groups: ClassVar[dict[str, tuple[str, ...]]] = {
        "parameters": ("theta",),
        "physical": ("pos",),
    }

    def __init__(self, q_theta: float = 0.0, q_pos: float = 1e-6, dt_s: float = 0.1) -> None:
        super().__init__(
            [[1.0, 0.0], [dt_s, 1.0]],
            [[0.0], [0.0]],
            np.diag([q_theta, q_pos]),
            dt_s=dt_s,
            state_names=("theta", "pos"),
        )


def _drift_problem(q_theta: float, steps: int, seed: int) -> LinearProblem:
    """A sampled trajectory of :class:`DriftWithParameter`, position measured (sd 0.05)."""
    dyn = DriftWithParameter(q_theta=q_theta)
    meas = LinearMeasurement([[0.0, 1.0]], [[0.05**2]], output_names=("pos",))
    prior = Gaussian([0.5, 0.0], np.diag([0.3**2, 0.1**2]))
    rng = np.random.default_rng(seed)
    x = np.empty((steps + 1, 2))
    x[0] = rng.multivariate_normal(prior.mean, prior.cov)
    y = np.empty((steps, 1))
    for k in range(steps):
        x[k + 1] = dyn.f(x[k], 0.0) + rng.multivariate_normal(np.zeros(2), dyn.Q)
        y[k] = x[k + 1, 1] + rng.normal(0.0, 0.05)
    return LinearProblem(dyn, meas, prior, np.zeros(steps), y, x)


# ----------------------------------------------------------------- configuration
@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("regularization", "epanechnikov", "regularization must be"),
        ("regularization", "", "regularization must be"),
        ("bandwidth_scale", 0.0, "bandwidth_scale must be"),
        ("bandwidth_scale", -0.5, "bandwidth_scale must be"),
        ("bandwidth_scale", math.nan, "bandwidth_scale must be"),
        ("bandwidth_scale", math.inf, "bandwidth_scale must be"),
        ("parameter_discount", 0.3, "parameter_discount must be"),
        ("parameter_discount", 0.0, "parameter_discount must be"),
        ("parameter_discount", 1.01, "parameter_discount must be"),
        ("parameter_discount", math.nan, "parameter_discount must be"),
    ],
)
def test_each_bad_setting_is_one_config_error(field, value, message) -> None:
    with pytest.raises(EstimatorConfigError, match=message) as info:
        PFConfig(**{field: value})
    assert "\n" not in str(info.value) and repr(value).strip("'") in str(info.value)


def test_settings_parse_from_strings_and_accept_their_bounds() -> None:
    cfg = make_config(
        PFConfig,
        {"regularization": "gaussian_kernel", "bandwidth_scale": "0.5", "parameter_discount": "1"},
        name="pf",
    )
    assert cfg == PFConfig(
        regularization="gaussian_kernel", bandwidth_scale=0.5, parameter_discount=1.0
    )
    assert PFConfig(parameter_discount=1.0 / 3.0).parameter_discount == pytest.approx(1.0 / 3.0)
    # "none" is a choice here, not None
    assert make_config(PFConfig, {"regularization": "none"}, name="pf").regularization == "none"
    with pytest.raises(EstimatorConfigError, match="bandwidth_scale"):
        make_config(PFConfig, {"bandwidth_scale": "0"}, name="pf")


def test_the_default_is_the_shrinkage_kernel_at_1_5_times_the_optimal_bandwidth() -> None:
    """The measured choice (see estimators/particle.py and tests/bench/bench_pf_particles.py)."""
    cfg = PFConfig()
    assert (cfg.regularization, cfg.bandwidth_scale, cfg.parameter_discount) == (
        "shrinkage_kernel",
        1.5,
        0.98,
    )


# --------------------------------------------------------------- the kernel's numbers
def test_bandwidth_is_the_optimal_gaussian_kernel_bandwidth() -> None:
    assert silverman_bandwidth(500, 5) == pytest.approx((4.0 / (500 * 7)) ** (1.0 / 9.0), rel=1e-15)
    assert silverman_bandwidth(500, 5, 0.5) == pytest.approx(0.5 * silverman_bandwidth(500, 5))
    # scalar state, 1000 particles: (4 / 3000)^(1/5)
    assert silverman_bandwidth(1000, 1) == pytest.approx(0.266065, abs=1e-6)
    hs = [silverman_bandwidth(n, 3) for n in (100, 1000, 10_000)]
    assert hs[0] > hs[1] > hs[2] > 0.0


def test_liu_west_shrinkage_of_the_discount_factor() -> None:
    assert liu_west_shrinkage(0.98) == pytest.approx(0.9897959183673469, rel=1e-15)
    assert liu_west_shrinkage(1.0) == 1.0  # no move
    assert liu_west_shrinkage(1.0 / 3.0) == pytest.approx(0.0, abs=1e-15)  # a fresh Gaussian draw
    a = liu_west_shrinkage(0.95)
    assert 1.0 - a * a == pytest.approx(1.0 - ((3 * 0.95 - 1) / (2 * 0.95)) ** 2)


def _sample_cov_tolerance(C: np.ndarray, N: int, z: float = 5.0) -> np.ndarray:
    """``z`` standard errors of each element of a Gaussian sample covariance of ``N`` draws."""
    d = np.diag(C)
    return z * np.sqrt((np.outer(d, d) + C * C) / N)


def test_kernel_draws_have_covariance_h2_times_the_weighted_covariance() -> None:
    rng = np.random.default_rng(11)
    N, h = 200_000, 0.3
    C = np.array([[0.25, 0.06, -0.02], [0.06, 0.16, 0.03], [-0.02, 0.03, 0.09]])
    X = np.tile([37.0, 1.0, 0.0], (N, 1))  # every particle alike: the move is the draw
    moved = kernel_move(X, np.zeros(3), C, rng, bandwidth=h)
    D = moved - X
    np.testing.assert_array_less(np.abs(D.mean(axis=0)), 5.0 * h * np.sqrt(np.diag(C) / N))
    S = np.cov(D, rowvar=False, bias=True)
    np.testing.assert_array_less(np.abs(S - h * h * C), _sample_cov_tolerance(h * h * C, N))


def test_a_singular_covariance_moves_only_the_states_particles_disagree_on() -> None:
    rng = np.random.default_rng(12)
    N, h = 100_000, 0.5
    C = np.array([[0.04, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.01]])  # state 1 agreed on
    C_rank1 = np.array([[1.0, 2.0], [2.0, 4.0]]) * 0.01  # two states moving as one
    X = np.zeros((N, 3))
    moved = kernel_move(X, np.zeros(3), C, rng, bandwidth=h)
    assert np.all(moved[:, 1] == 0.0) and np.all(np.isfinite(moved))
    S = np.cov(moved, rowvar=False, bias=True)
    np.testing.assert_array_less(np.abs(S - h * h * C), _sample_cov_tolerance(h * h * C, N) + 1e-15)
    m2 = kernel_move(np.zeros((N, 2)), np.zeros(2), C_rank1, rng, bandwidth=h)
    np.testing.assert_allclose(m2[:, 1], 2.0 * m2[:, 0], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("regularization", KERNELS)
def test_the_filter_moves_resampled_particles_by_the_kernel_exactly(regularization) -> None:
    """Replays the generator: prior draw, systematic resampling, kernel draw.

    The model has no process noise, so after ``predict`` the particles are the moved
    resampled ones; ``theta`` (a parameter) gets Liu-West, ``pos`` the plain kernel or
    the shrinkage kernel.
    """
    N, seed = 400, 3
    dyn = LinearDynamics(
        np.eye(2), np.zeros((2, 1)), np.zeros((2, 2)), state_names=("theta", "pos")
    )
    dyn.state_groups = {"parameters": ("theta",), "physical": ("pos",)}  # type: ignore[attr-defined]
    meas = LinearMeasurement([[0.0, 1.0]], [[0.04]])
    cfg = PFConfig(
        n_particles=N,
        resample_threshold=1.0,
        regularization=regularization,
        bandwidth_scale=1.3,
        parameter_discount=0.95,
    )
    pf = ParticleFilter(dyn, meas, cfg, np.random.default_rng(seed))
    pf.reset(Gaussian([0.5, 1.0], [[0.09, 0.03], [0.03, 0.25]]))
    pf.update(1.4)
    X, logw = np.array(pf.particles), np.array(pf.log_weights)
    pf.predict(0.0)
    assert pf.last_step.resampled

    replay = np.random.default_rng(seed)
    replay.standard_normal((N, 2))  # the prior sample
    idx = systematic(logw, replay)
    eps = replay.standard_normal((N, 2))
    w = np.exp(logw)
    m = w @ X
    C = ((X - m) * w[:, None]).T @ (X - m)
    h = 1.3 * (4.0 / (N * 4.0)) ** (1.0 / 6.0)
    a = (3 * 0.95 - 1) / (2 * 0.95)
    s = math.sqrt(1.0 - h * h) if regularization == "shrinkage_kernel" else 1.0
    # theta: Liu-West; pos: its regression on theta moves with theta, the residual
    # gets the kernel (scalar formulas, written out)
    beta = C[1, 0] / C[0, 0]
    d_theta = X[idx, 0] - m[0]
    d_theta_new = a * d_theta + math.sqrt(1 - a * a) * math.sqrt(C[0, 0]) * eps[:, 0]
    resid = X[idx, 1] - m[1] - beta * d_theta
    resid_new = s * resid + h * math.sqrt(C[1, 1] - beta * C[0, 1]) * eps[:, 1]
    expected = np.stack([m[0] + d_theta_new, m[1] + beta * d_theta_new + resid_new], axis=1)
    np.testing.assert_allclose(pf.particles, expected, rtol=1e-12, atol=1e-12)


def test_without_regularisation_resampled_particles_are_copies() -> None:
    dyn = LinearDynamics(np.eye(2), np.zeros((2, 1)), np.zeros((2, 2)))
    meas = LinearMeasurement([[0.0, 1.0]], [[0.04]])
    cfg = PFConfig(n_particles=400, resample_threshold=1.0, regularization="none")
    pf = ParticleFilter(dyn, meas, cfg, np.random.default_rng(3))
    pf.reset(Gaussian([0.5, 1.0], [[0.09, 0.03], [0.03, 0.25]]))
    pf.update(1.4)
    pf.predict(0.0)
    assert len(np.unique(pf.particles[:, 0])) < 400 / 2


# ------------------------------------------------------------------------ Liu-West
@pytest.mark.parametrize("regularization", KERNELS)
def test_liu_west_keeps_the_parameters_weighted_mean_and_variance(regularization) -> None:
    """After resampling and the Liu-West move, the parameter particles' sample mean and
    variance equal the weighted ones before, in expectation.

    Tolerances (5 standard errors) come from the sample size: given the particles
    before, the new sample mean has variance at most ``V / N`` (resampling adds at most
    the multinomial ``a^2 V / N``, the kernel ``(1 - a^2) V / N``); the new sample
    variance has variance at most about ``(mu_4' - V^2) / N``, ``mu_4'`` the fourth
    central moment of ``a theta + (1 - a) m + sqrt((1 - a^2) V) eps``.
    """
    N, delta = 200_000, 0.9
    dyn = DriftWithParameter(q_theta=0.0, q_pos=0.0)  # theta exactly constant
    meas = LinearMeasurement([[0.0, 1.0]], [[0.05**2]])
    cfg = PFConfig(
        n_particles=N,
        resample_threshold=1.0,
        regularization=regularization,
        parameter_discount=delta,
    )
    pf = ParticleFilter(dyn, meas, cfg, np.random.default_rng(22))
    # theta and pos correlated: measuring pos reweights (and skews) theta
    pf.reset(Gaussian([0.5, 0.0], [[0.09, 0.024], [0.024, 0.01]]))
    pf.update(0.12)
    w = np.exp(pf.log_weights)
    assert 1.0 / np.sum(w * w) < 0.5 * N  # uneven weights
    theta = np.array(pf.particles[:, 0])
    m = float(w @ theta)
    V = float(w @ (theta - m) ** 2)
    mu4 = float(w @ (theta - m) ** 4)
    pf.predict(0.0)
    assert pf.last_step.resampled
    new = pf.particles[:, 0]  # the move itself: f leaves theta as it is, without noise
    a = liu_west_shrinkage(delta)
    assert abs(new.mean() - m) <= 5.0 * math.sqrt(V / N)
    mu4_new = a**4 * mu4 + 6 * a * a * (1 - a * a) * V * V + 3 * (1 - a * a) ** 2 * V * V
    assert abs(new.var() - V) <= 5.0 * math.sqrt((mu4_new - V * V) / N)
    assert len(np.unique(new)) == N  # and every particle differs again
    # without the shrinkage towards m, the kernel alone would give V (2 - a^2)
    assert new.var() < V * (1.0 + 0.5 * (1 - a * a))


def test_the_whole_move_keeps_or_inflates_the_covariance_as_documented() -> None:
    """With a parameter state: Liu-West keeps its variance and (through the regression)
    the cross-covariances; the other states' covariance is kept by the shrinkage
    kernel and grows by ``h^2 C_x|theta`` under the plain one."""
    N, h, a = 200_000, 0.4, liu_west_shrinkage(0.9)
    C0 = np.array([[0.09, 0.05, -0.02], [0.05, 0.16, 0.04], [-0.02, 0.04, 0.25]])
    X = np.random.default_rng(31).multivariate_normal([1.0, 37.0, 0.0], C0, size=N)
    m, C = weighted_moments(X, np.full(N, 1.0 / N))
    p = np.array([0])
    B = C[1:, :1] / C[0, 0]
    C_cond = C[1:, 1:] - B @ C[:1, 1:]
    inflation = np.zeros((3, 3))
    inflation[1:, 1:] = h * h * C_cond
    for shrink, expected in ((True, C), (False, C + inflation)):
        moved = kernel_move(
            X, m, C, np.random.default_rng(32), bandwidth=h, shrink=shrink,
            parameters=p, parameter_shrinkage=a,
        )  # fmt: skip
        # given X, the moved set's moments vary only through the kernel's draws
        np.testing.assert_array_less(np.abs(moved.mean(axis=0) - m), 5 * np.sqrt(np.diag(C) / N))
        S = np.cov(moved, rowvar=False, bias=True)
        np.testing.assert_array_less(np.abs(S - expected), _sample_cov_tolerance(expected, N))
    # and the plain kernel's inflation is 15 standard errors or more: the check sees it
    assert np.all(np.diag(inflation)[1:] > 3 * np.diag(_sample_cov_tolerance(C, N))[1:])


# --------------------------------------------- against the exact Kalman filter
STEPS, N_TRACK, REPLICAS = 100, 500, 16
CHECKPOINTS = (10, 25, 50, 75, 100)


def _replicas(
    problem: LinearProblem, regularization: str
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Means and variances ``(R, K + 1, n)`` of independent runs; distinct final thetas."""
    means, variances, distinct = [], [], []
    for r in range(REPLICAS):
        pf = create(
            "pf",
            problem.dynamics,
            problem.measurement,
            {"n_particles": N_TRACK, "regularization": regularization},
            np.random.default_rng(np.random.SeedSequence(40, spawn_key=(r,))),
        )
        pf.reset(problem.prior)
        traj = pf.run(problem.u, problem.y)
        means.append(traj.means)
        variances.append(np.diagonal(traj.covs, axis1=1, axis2=2))
        distinct.append(len(np.unique(pf.particles[:, 0])))
    return np.array(means), np.array(variances), distinct


def _plain(problem: LinearProblem) -> LinearProblem:
    """The same problem over a model without state groups (every state physical)."""
    d = problem.dynamics
    bare = LinearDynamics(d.A, d.B, d.Q, dt_s=d.dt_s, state_names=d.state_names)
    return LinearProblem(bare, problem.measurement, problem.prior, problem.u, problem.y, problem.x)


#: theta a random walk of sd 1e-4 per step, every state physical (the plain kernel on all),
#: or exactly constant and declared a parameter (Liu-West on it)
PROBLEMS = {
    "physical": lambda: _plain(_drift_problem(q_theta=1e-8, steps=STEPS, seed=5)),
    "parameter": lambda: _drift_problem(q_theta=0.0, steps=STEPS, seed=5),
}


@pytest.fixture(scope="module")
def tracking() -> dict[tuple[str, str], tuple]:
    out = {}
    for kind, make in PROBLEMS.items():
        problem = make()
        kf_means, kf_covs, _, _ = kalman_reference(problem)
        kf_vars = np.diagonal(kf_covs, axis1=1, axis2=2)
        for reg in ("none", *KERNELS):
            out[kind, reg] = (*_replicas(problem, reg), kf_means, kf_vars)
    return out


@pytest.mark.parametrize("kind", list(PROBLEMS))
def test_the_shrinkage_kernel_tracks_the_kalman_filter(tracking, kind) -> None:
    """Replica averages of the mean and variance of both states at the checkpoints are
    within a Student-t bound of the exact filter (Bonferroni over the compared numbers,
    family-wise false alarms 1e-3), as in :mod:`estimators.testing`."""
    M, V, _, kf_means, kf_vars = tracking[kind, "shrinkage_kernel"]
    idx = list(CHECKPOINTS)
    t = stats.t.ppf(1.0 - 1e-3 / (2 * 4 * len(idx)), REPLICAS - 1)
    for what, est, ref in (
        ("mean", M[:, idx], kf_means[idx]),
        ("variance", V[:, idx], kf_vars[idx]),
    ):
        se = est.std(axis=0, ddof=1) / math.sqrt(REPLICAS)
        err = np.abs(est.mean(axis=0) - ref)
        assert np.all(err <= t * se), (what, (err / se).max())
    # and the Monte Carlo error of one run's mean is a fraction of the posterior sd
    rms = np.sqrt(np.mean((M[:, idx] - kf_means[idx]) ** 2, axis=0) / kf_vars[idx])
    assert rms.max() < 0.5


@pytest.mark.parametrize("kind", list(PROBLEMS))
def test_without_regularisation_the_particles_collapse(tracking, kind) -> None:
    """The bootstrap filter's spread of theta falls far below the exact posterior's, and
    a constant parameter's particles end as a few distinct values; regularised, all
    differ."""
    M, V, distinct, kf_means, kf_vars = tracking[kind, "none"]
    assert V[:, -1, 0].mean() / kf_vars[-1, 0] < 0.6
    rms = math.sqrt(np.mean((M[:, -1, 0] - kf_means[-1, 0]) ** 2) / kf_vars[-1, 0])
    assert rms > 1.5  # its mean errs by more than the posterior sd
    for reg in KERNELS:
        assert min(tracking[kind, reg][2]) == N_TRACK
    if kind == "parameter":
        assert max(distinct) <= 10


def test_the_plain_kernel_inflates_the_covariance(tracking) -> None:
    """Why the plain kernel is not the default: on the physical problem (small process
    noise) it adds ``h^2 C`` at each resampling, and the variance of theta ends well
    above the exact posterior's."""
    _, V, _, _, kf_vars = tracking["physical", "gaussian_kernel"]
    assert V[:, -1, 0].mean() / kf_vars[-1, 0] > 1.2
