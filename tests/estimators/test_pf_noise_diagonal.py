"""The diagonal of the process noise (``Dynamics.process_noise_diagonal``): the floats of
``process_noise``'s diagonal through every wrapper the studies use, and a particle filter
that draws from it exactly as from the matrices."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import Gaussian, LinearDynamics, create
from estimators.augment import ConstantStates
from estimators.interfaces import process_noise_diagonal
from plant.sensors import CemMeasurement
from studies.wiring import build_dynamics, with_sensor_shift


@pytest.fixture(scope="module")
def models():
    constant = build_dynamics("paper", 1.5, 0.01)
    heating = build_dynamics("parametric", 1.0, 0.002, latent_drive="heating")
    joint = with_sensor_shift(
        build_dynamics("parametric", 1.0, 0.002, body_walk_std_C=1e-4, latent_drive="heating"),
        1e-4,
    )
    return {"paper": constant, "parametric+heating": heating, "joint": joint}


def _states(dyn, N: int, rng: np.random.Generator) -> np.ndarray:
    X = np.zeros((N, dyn.dim))
    X[:, 0] = rng.uniform(37.0, 55.0, N)
    X[:, 1] = rng.uniform(0.0, 20.0, N)
    X[:, 2:] = rng.normal(0.0, 0.05, (N, dyn.dim - 2))
    return X


@pytest.mark.parametrize("name", ["paper", "parametric+heating", "joint"])
def test_the_diagonal_is_that_of_the_matrices_bit_for_bit(models, name) -> None:
    dyn = models[name]
    rng = np.random.default_rng(3)
    X = _states(dyn, 40, rng)
    for u in (np.array([70.0]), np.array([52.0]), rng.uniform(37.0, 70.0, (40, 1))):
        dyn.f(X, u)  # as a particle filter calls them: f first, then the noise
        diag = process_noise_diagonal(dyn, X, u)
        assert diag is not None and diag.shape == X.shape
        np.testing.assert_array_equal(diag, np.diagonal(dyn.process_noise(X, u), 0, -2, -1))
    for u in (70.0, np.array([45.0])):  # one state
        diag = process_noise_diagonal(dyn, X[5], u)
        np.testing.assert_array_equal(diag, np.diagonal(dyn.process_noise(X[5], u)))


def test_a_model_without_it_gives_none() -> None:
    lin = LinearDynamics(np.eye(2), np.zeros((2, 1)), np.diag([0.1, 0.2]))
    assert process_noise_diagonal(lin, np.zeros((3, 2)), 1.0) is None
    assert process_noise_diagonal(ConstantStates(lin, ("g",), 0.01), np.zeros((3, 3)), 1.0) is None


class _MatricesOnly:
    """The same model without ``process_noise_diagonal``: the particle filter's old route."""

    def __init__(self, dyn) -> None:
        self._dyn = dyn
        self.state_names, self.dt_s, self.dim = dyn.state_names, dyn.dt_s, dyn.dim
        self.state_groups = dyn.state_groups  # the parameter states move by their own kernel

    def f(self, x, u):
        return self._dyn.f(x, u)

    def jacobian(self, x, u):
        return self._dyn.jacobian(x, u)

    def process_noise(self, x, u):
        return self._dyn.process_noise(x, u)


@pytest.mark.parametrize("name", ["paper", "joint"])
def test_the_particle_filter_draws_the_same_particles_either_way(models, name) -> None:
    dyn = models[name]
    n = dyn.dim
    meas = CemMeasurement.for_sensor(0.2)
    prior = Gaussian(np.r_[37.0, np.zeros(n - 1)], np.diag([0.25, 1e-6] + [1e-3] * (n - 2)))
    u = np.where(np.arange(60) < 40, 70.0, 37.0)
    y = np.linspace(0.0, 3.0, 60)
    out = []
    for model in (dyn, _MatricesOnly(dyn)):
        pf = create("pf", model, meas, {"n_particles": 300}, np.random.default_rng(8))
        pf.reset(prior)
        out.append(np.array([pf.step(u[k], y[k]).mean for k in range(60)]))
        out.append(pf._X.copy())
    np.testing.assert_array_equal(out[0], out[2])
    np.testing.assert_array_equal(out[1], out[3])
