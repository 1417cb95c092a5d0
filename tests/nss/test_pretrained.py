"""Slow: the shipped models meet looser versions of the issue-3 targets."""

from __future__ import annotations

import numpy as np
import pytest

from nss import load_dynamics
from plant.dataset import make_paper_dataset, simulate_at_depth
from plant.protocols import parse

pytestmark = pytest.mark.slow


def _rollout_err(dyn, spec: str) -> tuple[np.ndarray, np.ndarray]:
    u = parse(spec).values(500)
    T, c = simulate_at_depth(u)
    x = dyn.rollout(dyn.rest_state(), u)
    return np.abs(x[:, 0] - T), np.abs(x[:, 1] - c)


@pytest.mark.parametrize("name", ["paper", "default", "parametric"])
def test_paper_protocol(name: str) -> None:
    eT, ec = _rollout_err(load_dynamics(name), "step-off:100")
    assert eT[:101].max() <= 0.5 and eT[101:].max() <= 1.0
    assert ec[:101].max() <= 1.0 and ec[101:].max() <= 5.0


@pytest.mark.parametrize("name", ["paper", "default", "parametric"])
def test_all_training_episodes(name: str) -> None:
    dyn = load_dynamics(name)
    ds = make_paper_dataset()
    x = dyn.rollout(np.broadcast_to(dyn.rest_state(), (ds.n_episodes, dyn.dim)), ds.u_C)
    assert np.abs(x[..., 0] - ds.T_C).max() <= 1.0


@pytest.mark.parametrize(
    "spec", ["constant:55", "ramp:37,70,150", "step-off:150,60", "pulses:40,40,3"]
)
def test_default_held_out(spec: str) -> None:
    eT, _ = _rollout_err(load_dynamics("default"), spec)
    assert eT.max() <= 1.0


@pytest.mark.parametrize("name", ["paper", "default", "parametric"])
def test_perturbed_starts_stay_bounded_and_return(name: str) -> None:
    dyn = load_dynamics(name)
    u = parse("step-off:100").values(500)
    ref = dyn.rollout(dyn.rest_state(), u)
    for k0 in (50, 100, 200):
        for dT, fac in ((0.5, 2.0), (-0.5, 0.5), (0.5, 0.5), (-0.5, 2.0)):
            x0 = ref[k0].copy()
            x0[0] += dT
            x0[1] *= fac
            x = dyn.rollout(x0, u[k0:])
            dev = np.abs(x[:, 0] - ref[k0:, 0])
            assert np.isfinite(x).all()
            assert dev.max() <= 1.0 and dev[-1] < 0.5 * abs(dT)
            # The dose offset neither explodes nor changes sign.
            assert np.all(x[:, 1] > 0) and np.abs(x[:, 1] - ref[k0:, 1]).max() <= (
                abs(fac - 1) * ref[k0, 1] + 5.0
            )
