"""The shipped ``parametric`` model: its parameter states, and its accuracy against the FEM.

Tolerances are about twice the errors measured when it was shipped (the paper
protocol, 70 C off at 100 s, 500 s; five latent states, trained with long regulated
episodes): at ``d_alpha = d_R = 0`` max ``|T err|`` 0.005 C and max ``|CEM err|``
0.013 min (``default``: 0.007 C, 0.10 min); at ``d_alpha = +0.2``, ``d_R = +-0.2``
0.019 C and 0.13-0.73 % of the final dose (``default``, which assumes the nominal
tissue: more than 1 C).
"""

from __future__ import annotations

import numpy as np
import pytest

import nss
from estimators.layout import StateLayout
from nss.checkpoint import load
from plant.error_models import Diffusivity, DoseConstant, build_plant
from plant.protocols import parse
from plant.target import TargetPlant

STEPS = 500


@pytest.fixture(scope="module")
def dyn() -> nss.NSSDynamics:
    return nss.load_dynamics("parametric")


def _truth(d_alpha: float, d_R: float, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The FEM truth plant under the error models, stepped through ``u``."""
    plant = TargetPlant(build_plant(errors=(Diffusivity(d_alpha), DoseConstant(d_R))), STEPS, 0.005)
    steps = [plant.truth, *(plant.step(v) for v in u)]
    return np.array([t.T_C for t in steps]), np.array([t.CEM_min for t in steps])


def _rollout(dyn: nss.NSSDynamics, u: np.ndarray, d_alpha: float, d_R: float) -> np.ndarray:
    x0 = dyn.rest_state()
    s = dyn.arch.slices
    if s.d_alpha is not None:
        x0[s.d_alpha], x0[s.d_R] = d_alpha, d_R
    return dyn.rollout(x0, u)


def test_layout_parameters_and_noise(dyn: nss.NSSDynamics) -> None:
    layout = StateLayout.of(dyn)
    assert layout.group("parameters") == ("d_alpha", "d_R")
    latent = ("z1", "z2", "z3", "z4", "z5")
    assert layout.names == ("T_C", "CEM_min", *latent, "d_alpha", "d_R")
    assert layout.slice("parameters") == slice(7, 9)
    assert dyn.arch.time_scaled and dyn.noise.parameter_std == 1e-4
    Q = dyn.process_noise(dyn.rest_state(), 37.0)
    np.testing.assert_array_equal(np.diag(Q)[7:], 1e-8)
    meta = load(nss.pretrained_path("parametric")).meta
    assert meta["train_command"].startswith(
        "necrotherm train --data data/parametric.npz --data data/parametric-regulated.npz"
    )
    assert meta["dataset_command"].startswith(
        "necrotherm dataset --kind parametric --out data/parametric.npz && "
        "necrotherm dataset --kind parametric-regulated --steps 1500"
    )
    assert nss.load_dynamics("parametric", parameter_std=1e-3).noise.parameter_std == 1e-3


def test_nominal_accuracy_matches_default(dyn: nss.NSSDynamics) -> None:
    u = parse("step-off:100").values(STEPS)
    T, c = _truth(0.0, 0.0, u)
    x = _rollout(dyn, u, 0.0, 0.0)
    assert np.abs(x[:, 0] - T).max() <= 0.01
    assert np.abs(x[:, 1] - c).max() <= 0.03


@pytest.mark.parametrize("d_R", [-0.2, 0.2])
def test_accuracy_under_a_diffusivity_and_a_dose_constant_error(
    dyn: nss.NSSDynamics, d_R: float
) -> None:
    u = parse("step-off:100").values(STEPS)
    T, c = _truth(0.2, d_R, u)
    x = _rollout(dyn, u, 0.2, d_R)
    assert np.abs(x[:, 0] - T).max() <= 0.04
    assert abs(x[-1, 1] / c[-1] - 1.0) <= 0.015
    # The nominal model, facing the same plant, is off by more than a degree.
    nominal = nss.load_dynamics("default").rollout(nss.load_dynamics("default").rest_state(), u)
    assert np.abs(nominal[:, 0] - T).max() > 1.0
