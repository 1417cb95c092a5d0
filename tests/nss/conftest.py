"""Fixtures for the NSS tests: a small random net, its checkpoint, a linear system."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from nss.architecture import NSSArchitecture
from nss.checkpoint import NSSCheckpoint, save
from nss.model import NSSNet
from nss.noise import ProcessNoise
from nss.normalization import Normalizer
from nss.training import Trajectories
from plant.dose import cumulative_cem43

NORM = Normalizer(
    T_mean_C=45.0,
    T_std_C=5.0,
    dT_scale_C=0.05,
    u_mean_C=50.0,
    u_std_C=15.0,
    cem_eps_min=0.1,
    logc_mean=0.0,
    logc_std=3.0,
    lograte_mean=0.0,
    lograte_std=5.0,
)


def make_net(arch: NSSArchitecture, seed: int = 0) -> NSSNet:
    """A net with O(1) random weights everywhere (so every Jacobian term is exercised)."""
    net = NSSNet(arch, NORM, 1.0, torch.Generator().manual_seed(seed))
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    return net


def noise_for(arch: NSSArchitecture) -> ProcessNoise:
    """A valid process-noise record for ``arch``."""
    return ProcessNoise(
        T_std_C=0.01,
        cem_rel_std=0.05,
        cem_abs_std_min=1e-9,
        latent_std=0.002,
        n_latent=arch.n_latent,
        n_parameters=len(arch.parameters),
        parameter_std=1e-3,
    )


ARCHS = {
    "latent": NSSArchitecture(hidden=(8, 16, 8), n_latent=2),
    "paper2state": NSSArchitecture(
        hidden=(8, 16, 8), n_latent=0, dose_input=True, dose_structure=False
    ),
    "dose_input_latent": NSSArchitecture(
        hidden=(6, 6), n_latent=1, dose_input=True, linear_bypass=False
    ),
    # parameter states: both, as shipped (d_alpha scaling time); and in the other order
    # with the other flags
    "parametric": NSSArchitecture(hidden=(8, 16, 8), n_latent=2, parameters=("d_alpha", "d_R")),
    "parametric_reversed": NSSArchitecture(
        hidden=(6, 6),
        n_latent=1,
        dose_input=True,
        linear_bypass=False,
        parameters=("d_R", "d_alpha"),
        parameter_scale=0.3,
        alpha_time_scale=False,
    ),
}


def random_states(dim: int, arch: NSSArchitecture, N: int, rng: np.random.Generator) -> np.ndarray:
    """``(N, dim)`` states: T in [37, 60] C, CEM in [0, 20] min, normal latent states and
    parameter states in +-0.4 (``d_R > -1``: the dose constant stays positive)."""
    X = np.column_stack(
        [rng.uniform(37, 60, N), rng.uniform(0, 20, N), rng.normal(size=(N, dim - 2))]
    )
    X[:, arch.slices.parameters] = rng.uniform(-0.4, 0.4, (N, len(arch.parameters)))
    return X


@pytest.fixture(params=sorted(ARCHS))
def net(request: pytest.FixtureRequest) -> NSSNet:
    """A random float32 net for each architecture variant."""
    return make_net(ARCHS[request.param])


@pytest.fixture
def ckpt_path(tmp_path: Path) -> Path:
    """A saved checkpoint of a random net."""
    arch = ARCHS["latent"]
    path = tmp_path / "model.safetensors"
    save(path, NSSCheckpoint.from_net(make_net(arch), noise_for(arch), {"validation": {"x": 1.0}}))
    return path


def linear_trajectories(n_episodes: int = 16, steps: int = 120, seed: int = 0) -> Trajectories:
    """Episodes of a known second-order linear system with T = 37 + s[0].

    ``s[k+1] = A s[k] + B (u[k] - 37)``; inputs are random steps in [37, 70] C;
    the dose follows Sapareto-Dewey from the temperature.
    """
    A = np.array([[0.95, 0.04], [0.0, 0.97]])
    B = np.array([0.0, 0.03])
    rng = np.random.default_rng(seed)
    u = np.full((n_episodes, steps), 37.0)
    for e in range(n_episodes):
        t_on, t_off = sorted(rng.integers(0, steps, 2))
        u[e, t_on : t_off + 1] = rng.uniform(45.0, 70.0)
    s = np.zeros((n_episodes, steps + 1, 2))
    for k in range(steps):
        s[:, k + 1] = s[:, k] @ A.T + (u[:, k, None] - 37.0) * B
    T = 37.0 + s[:, :, 0]
    return Trajectories(u, T, cumulative_cem43(T, 1.0), 1.0, "linear-test")


@pytest.fixture(scope="session")
def linear_data() -> Trajectories:
    """The known linear system's episodes."""
    return linear_trajectories()
