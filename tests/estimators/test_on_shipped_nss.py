"""Issue 4's accuracy target on the real models (slow; skipped without a shipped NSS).

FEM plant (1D fast path, exact for the insulated domain) with alpha +20 %, 70 C
switched off at 100 s, CEM sensed with random +-20 % uniform error; every estimator
runs over the shipped NSS with the matching sensor model. Its maximum temperature
error before the switch-off must stay below 1.0 C.

The open-loop baseline cannot correct the diffusivity error (that is what it shows),
so for it the test only asserts that measurements help: its error exceeds the EKF's.
The estimators run over the model as the studies and ``necrotherm estimate`` use it:
with process noise on its latent states (``studies.wiring.assumed_dynamics``,
``latent_std`` 0.01). Without it the learned Q leaves the latent states fixed, and the
particle filter's posterior collapses 1.1 C away from the truth (measured at 2,000
and 10,000 particles).
"""

from __future__ import annotations

import numpy as np
import pytest

from estimators import Gaussian, create

pytestmark = pytest.mark.slow

CONFIGS = {"openloop": None, "ekf": None, "ukf": None, "pf": {"n_particles": 2000}, "fls": None}


@pytest.fixture(scope="module")
def scenario():
    nss = pytest.importorskip("nss")
    plant = pytest.importorskip("plant")
    from studies.wiring import assumed_dynamics

    try:
        dyn = assumed_dynamics("default", 1.0, 0.01)
    except Exception as exc:
        pytest.skip(f"shipped NSS not available: {exc}")
    assert nss.load_dynamics("default").dim == dyn.dim
    cfg = plant.PlantConfig(
        domain=plant.Domain(dim=1), tissue=plant.BRAIN.with_errors(0.2), cem=plant.CemParameters()
    )
    steps = 300
    u = np.where(np.arange(steps) < 100, 70.0, 37.0)
    T, cem = plant.simulate_at_depth(u, 0.005, cfg)
    y = plant.CemSensor(random_halfwidth=0.2).sample(cem, np.random.default_rng(0))
    meas = plant.CemMeasurement.for_sensor(0.2)
    x0 = np.zeros(dyn.dim)
    x0[0] = 37.0
    prior = Gaussian(x0, np.diag([0.25, 1e-6] + [1e-4] * (dyn.dim - 2)))
    return dyn, meas, prior, u, y, T


def _max_error(scenario, name):
    dyn, meas, prior, u, y, T = scenario
    est = create(name, dyn, meas, CONFIGS[name], np.random.default_rng(1))
    est.reset(prior)
    traj = est.run(u, y[1:])
    return float(np.max(np.abs(traj.means[:101, 0] - T[:101])))


def test_openloop_baseline_is_worse_than_the_ekf(scenario):
    assert _max_error(scenario, "openloop") > _max_error(scenario, "ekf")


@pytest.mark.parametrize("name", ["ekf", "ukf", "pf", "fls"])
def test_max_error_before_switch_off_below_1C(scenario, name):
    err = _max_error(scenario, name)
    print(f"{name}: max |T error| before switch-off {err:.3f} C")
    assert err < 1.0
