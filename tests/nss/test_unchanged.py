"""The shipped models without parameter states compute exactly what they did before them.

``data/nonparametric_reference.npz`` holds outputs of ``paper`` written by
:func:`outputs` at commit c83fc46, before the NSS had parameter states, and of
``default`` written when it was retrained with five latent states (its ``paper``
entries were checked unchanged then): a rollout
on the paper protocol, one-state ``linearize`` and ``f_and_jacobian``, and a batch
spanning several chunks. They must be reproduced to round-off: the kernels are
compiled for the host CPU (fused multiply-adds where it has them), so another CPU may
differ in the last bits, far below the 1e-10 that any change of the model's arithmetic
would exceed (on this machine the outputs are equal bit for bit).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import nss
from plant.protocols import parse

REFERENCE = Path(__file__).parent / "data" / "nonparametric_reference.npz"
MODELS = ("paper", "default")


def outputs(name: str) -> dict[str, np.ndarray]:
    """What is compared: the same calls on the shipped model ``name``."""
    dyn = nss.load_dynamics(name)
    rng = np.random.default_rng(20240601)
    out: dict[str, np.ndarray] = {}
    u = parse("step-off:100").values(500)
    out["rollout"] = dyn.rollout(dyn.rest_state(), u)
    N = 60  # more than two chunks of the batched kernels, the last one partial
    X = np.tile(dyn.rest_state(), (N, 1))
    X[:, 0] = rng.uniform(37.0, 65.0, N)
    X[:, 1] = 10.0 ** rng.uniform(-4.0, 3.0, N)
    X[:, 2:] = rng.normal(size=(N, dyn.dim - 2))
    X[:3, 0] = 43.0
    U = rng.uniform(37.0, 70.0, N)
    out["X"], out["U"] = X, U
    xb, Fb, Gb = dyn.f_and_jacobian(X, U)
    out["batch_f"], out["batch_F"], out["batch_G"] = xb, Fb, Gb
    out["batch_Q"] = dyn.linearize(X, U)[2]
    one = [dyn.linearize(X[i], np.array([U[i]])) for i in range(12)]
    out["one_f"] = np.array([o[0] for o in one])
    out["one_F"] = np.array([o[1] for o in one])
    out["one_Q"] = np.array([o[2] for o in one])
    out["one_G"] = np.array([dyn.f_and_jacobian(X[i], U[i])[2] for i in range(12)])
    out["one_q"] = np.array([dyn.process_noise(X[i], U[i]) for i in range(12)])
    return out


def write_reference() -> None:
    """Write :data:`REFERENCE` (run at the commit the models are compared with)."""
    arrays = {f"{m}/{k}": v for m in MODELS for k, v in outputs(m).items()}
    np.savez_compressed(REFERENCE, **arrays)


@pytest.mark.parametrize("name", MODELS)
def test_shipped_models_compute_what_they_did_before_parameter_states(name: str) -> None:
    ref = np.load(REFERENCE)
    got = outputs(name)
    for key, value in got.items():
        expected = ref[f"{name}/{key}"]
        assert value.shape == expected.shape, key
        np.testing.assert_allclose(
            value, expected, rtol=1e-10, atol=1e-12, err_msg=f"{name}: {key}"
        )
