"""Parameters estimated jointly as constant states (:class:`estimators.augment.ConstantStates`).

On a linear-Gaussian system augmented with a constant sensor bias, joint estimation
is linear and exact: every Gaussian filter must equal the exact Kalman filter on the
augmented state, and the PF must come close. The CEM sensor's relative shift as a
state (``CemMeasurement(shift_index=...)``) is checked against autograd-free finite
differences.
"""

from __future__ import annotations

import numpy as np
import pytest

from estimators import StateLayout, create
from estimators.augment import ConstantStates
from estimators.errors import EstimatorConfigError
from estimators.gaussian import Gaussian
from estimators.linear import LinearDynamics, LinearMeasurement
from estimators.testing import LinearProblem, kalman_reference, linear_problem
from plant import CemMeasurement
from plant.errors import ConfigError

WALK_STD = 0.01
BIAS = 0.7


def _augmented_problem() -> tuple[LinearProblem, ConstantStates]:
    """The suite's linear system with a constant bias on its measurement, y = H x + b."""
    base = linear_problem(np.random.default_rng(3), steps=40)
    d = base.dynamics
    dyn = ConstantStates(d, ("bias",), walk_std=WALK_STD)
    A = np.block([[d.A, np.zeros((2, 1))], [np.zeros((1, 2)), np.ones((1, 1))]])
    Q = np.zeros((3, 3))
    Q[:2, :2] = d.Q
    Q[2, 2] = WALK_STD**2
    exact = LinearDynamics(A, np.vstack([d.B, [[0.0]]]), Q, c=[*d.c, 0.0])
    meas = LinearMeasurement([[1.0, 0.5, 1.0]], base.measurement.R)
    prior = Gaussian([*base.prior.mean, 0.0], np.diag([0.5, 0.3, 1.0]))
    y = base.y + BIAS  # the bias the filters must find (NaNs stay missing)
    x = np.column_stack([base.x, np.full(len(base.x), BIAS)])
    return LinearProblem(exact, meas, prior, base.u, y, x), dyn


def test_constant_states_are_constant_and_named_as_parameters() -> None:
    problem, dyn = _augmented_problem()
    x = np.array([1.0, -0.5, 0.3])
    np.testing.assert_array_equal(dyn.f(x, 1.0), problem.dynamics.f(x, 1.0))
    fx, F, Q = dyn.linearize(x, 1.0)
    np.testing.assert_array_equal(fx, dyn.f(x, 1.0))
    np.testing.assert_array_equal(F, problem.dynamics.A)
    np.testing.assert_allclose(Q, problem.dynamics.Q, rtol=1e-15)
    batch = np.stack([x, x + 1.0])
    np.testing.assert_array_equal(dyn.f(batch, 1.0)[:, 2], batch[:, 2])
    assert dyn.process_noise(batch, 1.0).shape == (2, 3, 3)
    # a batch of states linearises as each one does (what BatchEKF and mm call)
    fb, Fb, Qb = dyn.linearize(batch, np.ones((2, 1)))
    for b in range(2):
        one = dyn.linearize(batch[b], 1.0)
        np.testing.assert_allclose(fb[b], one[0], rtol=1e-15)
        np.testing.assert_array_equal(Fb[b], one[1])
        np.testing.assert_allclose(Qb[b], one[2], rtol=1e-15)
    layout = StateLayout.of(dyn)
    assert layout.group("parameters") == ("bias",) and layout.index("bias") == 2
    assert dyn.state_names == ("a", "b", "bias")


@pytest.mark.parametrize("name", ["ekf", "ukf"])
def test_every_gaussian_filter_is_the_exact_kalman_filter_on_the_augmented_state(name) -> None:
    problem, dyn = _augmented_problem()
    est = create(name, dyn, problem.measurement, None, np.random.default_rng(0))
    est.reset(problem.prior)
    traj = est.run(problem.u, problem.y)
    means, covs, _, _ = kalman_reference(problem)
    np.testing.assert_allclose(traj.means, means, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(traj.covs, covs, rtol=1e-9, atol=1e-12)
    # the bias is learnt from the data: within 3 sd of the truth, and much surer than a priori
    assert abs(means[-1, 2] - BIAS) < 3 * np.sqrt(covs[-1, 2, 2])
    assert covs[-1, 2, 2] < 0.25  # prior variance 1


def test_the_particle_filter_finds_the_bias_too() -> None:
    problem, dyn = _augmented_problem()
    est = create("pf", dyn, problem.measurement, {"n_particles": 4000}, np.random.default_rng(1))
    est.reset(problem.prior)
    traj = est.run(problem.u, problem.y)
    means, covs, _, _ = kalman_reference(problem)
    sd = np.sqrt(covs[-1, 2, 2])
    assert abs(traj.means[-1, 2] - means[-1, 2]) < 0.5 * sd


def test_appending_needs_a_last_parameters_group_and_a_valid_walk() -> None:
    class Odd:
        dim = 2
        state_names = ("p", "T_C")

        def __init__(self) -> None:
            self.state_groups = {"parameters": ("p",), "physical": ("T_C",)}

    with pytest.raises(EstimatorConfigError, match="not last"):
        ConstantStates(Odd(), ("s",))
    with pytest.raises(EstimatorConfigError, match="walk_std"):
        ConstantStates(linear_problem(np.random.default_rng(0)).dynamics, ("s",), -1.0)


def test_the_shifted_sensor_model_and_its_jacobian() -> None:
    m = CemMeasurement(rel_std=0.1, floor_min=0.01, dose_index=1, shift_index=3)
    x = np.array([45.0, 2.0, 0.1, -0.25])
    np.testing.assert_allclose(m.h(x), [2.0 * 0.75], rtol=1e-15)
    eps = 1e-6
    fd = np.array([(m.h(x + eps * e) - m.h(x - eps * e))[0] / (2 * eps) for e in np.eye(4)])
    np.testing.assert_allclose(m.jacobian(x)[0], fd, rtol=1e-8, atol=1e-10)
    y, H, R = m.linearize(x)
    np.testing.assert_array_equal(y, m.h(x))
    np.testing.assert_array_equal(H, m.jacobian(x))
    assert R[0, 0] == pytest.approx(0.01 * (4.0 + 1e-4))  # relative to the true dose
    batch = np.stack([x, x * 0.5])
    np.testing.assert_allclose(m.h(batch)[:, 0], [1.5, 1.0 * (1 - 0.125)], rtol=1e-15)
    np.testing.assert_array_equal(m.jacobian(batch)[1], m.jacobian(batch[1]))
    unshifted = CemMeasurement(rel_std=0.1, dose_index=1)
    assert unshifted.h(x)[0] == 2.0
    with pytest.raises(ConfigError, match="different states"):
        CemMeasurement(rel_std=0.1, dose_index=1, shift_index=1)
    with pytest.raises(ConfigError, match="shift_index must be >= 0"):
        CemMeasurement(rel_std=0.1, shift_index=-2)


@pytest.mark.parametrize("model", ["linear", "nss"])
def test_constant_states_f_and_jacobian_is_f_and_the_jacobian_in_one_pass(model) -> None:
    # one pass of the base (the MPC's rollout calls it every step), same values as
    # f and jacobian: the linear base has no f_and_jacobian, the NSS has one
    if model == "linear":
        base = LinearDynamics([[0.9, 0.1], [0.0, 0.8]], [[0.5], [0.2]], np.eye(2) * 0.01)
    else:
        import nss

        base = nss.load_dynamics("parametric")
    dyn = ConstantStates(base, ("gain", "offset"), 1e-3)
    rng = np.random.default_rng(4)
    x = np.zeros((6, dyn.dim))
    x[:, 0] = 37.0 + 8.0 * rng.random(6)  # a temperature for the NSS, a state for both
    x[:, -2:] = rng.normal(0.0, 0.2, (6, 2))
    u = np.array([55.0])
    for xi in (x[0], x):
        fx, F, G = dyn.f_and_jacobian(xi, u)
        F_ref, G_ref = dyn.jacobian(xi, u)
        np.testing.assert_array_equal(fx, dyn.f(xi, u))
        np.testing.assert_array_equal(F, F_ref)
        np.testing.assert_array_equal(G, G_ref)
        assert F.shape[-2:] == (dyn.dim, dyn.dim) and G.shape[-2:] == (dyn.dim, 1)
