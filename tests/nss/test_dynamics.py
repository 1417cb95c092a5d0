"""NSSDynamics: equals the torch model; analytic Jacobian == jacrev == central differences."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nss.checkpoint import NSSCheckpoint
from nss.dynamics import NSSDynamics
from tests.nss.conftest import ARCHS, make_net, noise_for

DYNS = {k: NSSCheckpoint.from_net(make_net(a), noise_for(a)).dynamics() for k, a in ARCHS.items()}
NETS64 = {k: NSSCheckpoint.from_net(make_net(a), noise_for(a)).net().double()
          for k, a in ARCHS.items()}


def _state(dyn: NSSDynamics, T: float, logc: float, z: list[float]) -> np.ndarray:
    x = np.zeros(dyn.dim)
    x[0], x[1] = T, 10.0**logc
    x[2:] = z[: dyn.dim - 2]
    return x


states = st.tuples(
    st.sampled_from(sorted(ARCHS)),
    st.floats(37.0, 65.0),
    st.floats(-4.0, 3.0),
    st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=2),
    st.floats(37.0, 70.0),
)


@settings(max_examples=40, deadline=None)
@given(states)
def test_jacobian_matches_autograd_and_central_differences(case) -> None:
    name, T, logc, z, u = case
    dyn, net = DYNS[name], NETS64[name]
    x = _state(dyn, T, logc, z)
    F, G = dyn.jacobian(x, u)
    # torch.func.jacrev on the float64 torch model (same float32 weights).
    Fx, Gu = torch.func.jacrev(lambda a, b: net(a[None], b[None])[0], argnums=(0, 1))(
        torch.tensor(x), torch.tensor(u, dtype=torch.float64))
    Fx, Gu = Fx.detach(), Gu.detach()
    np.testing.assert_allclose(F, Fx.numpy(), rtol=1e-10, atol=1e-10 * (1 + np.abs(F).max()))
    np.testing.assert_allclose(G[:, 0], Gu.numpy(), rtol=1e-10, atol=1e-10 * (1 + np.abs(G).max()))
    # Central differences with a per-coordinate step (CEM spans decades).
    h = 1e-6 * np.maximum(np.abs(x), 1.0)
    h[1] = 1e-5 * (x[1] + 0.1)
    Fd = np.empty_like(F)
    for j in range(dyn.dim):
        e = np.zeros(dyn.dim)
        e[j] = h[j]
        Fd[:, j] = (dyn.f(x + e, u) - dyn.f(x - e, u)) / (2 * h[j])
    Gd = (dyn.f(x, u + 1e-5) - dyn.f(x, u - 1e-5)) / 2e-5
    scale = 1 + np.abs(F).max()
    np.testing.assert_allclose(F, Fd, rtol=1e-5, atol=1e-6 * scale)
    np.testing.assert_allclose(G[:, 0], Gd, rtol=1e-5, atol=1e-6 * (1 + np.abs(G).max()))


def test_batch_equals_loop_and_broadcasting() -> None:
    rng = np.random.default_rng(1)
    for dyn in DYNS.values():
        X = np.column_stack([rng.uniform(37, 60, 7), rng.uniform(0, 20, 7),
                             rng.normal(size=(7, dyn.dim - 2))])
        U = rng.uniform(37, 70, 7)
        fb = dyn.f(X, U)
        Fb, Gb = dyn.jacobian(X, U)
        Qb = dyn.process_noise(X, U)
        for i in range(7):
            np.testing.assert_allclose(dyn.f(X[i], U[i]), fb[i], rtol=1e-14, atol=1e-12)
            F, G = dyn.jacobian(X[i], U[i])
            np.testing.assert_allclose(F, Fb[i], rtol=1e-13, atol=1e-12)
            np.testing.assert_allclose(G, Gb[i], rtol=1e-13, atol=1e-12)
            np.testing.assert_allclose(dyn.process_noise(X[i], U[i]), Qb[i], rtol=1e-13)
        assert fb.shape == X.shape and Fb.shape == (7, dyn.dim, dyn.dim)
        assert Gb.shape == (7, dyn.dim, 1) and Qb.shape == (7, dyn.dim, dyn.dim)
        # u as (..., 1), a scalar u, and extra leading axes.
        np.testing.assert_array_equal(dyn.f(X, U[:, None]), fb)
        np.testing.assert_array_equal(dyn.f(X, 50.0)[2], dyn.f(X[2], 50.0))
        assert dyn.f(X.reshape(7, 1, -1), U.reshape(7, 1)).shape == (7, 1, dyn.dim)
        xn, F3, _ = dyn.f_and_jacobian(X, U)
        np.testing.assert_array_equal(xn, fb)
        np.testing.assert_array_equal(F3, Fb)


def test_float64_wrapper_equals_torch_model() -> None:
    rng = np.random.default_rng(2)
    for name, a in ARCHS.items():
        net32 = make_net(a)
        dyn = DYNS[name]
        X = np.column_stack([rng.uniform(37, 60, 50), rng.uniform(0, 20, 50),
                             rng.normal(size=(50, dyn.dim - 2))])
        U = rng.uniform(37, 70, 50)
        with torch.no_grad():
            ref32 = net32(torch.tensor(X, dtype=torch.float32),
                          torch.tensor(U, dtype=torch.float32)).double().numpy()
            ref64 = NETS64[name](torch.tensor(X), torch.tensor(U)).numpy()
        got = dyn.f(X, U)
        np.testing.assert_allclose(got, ref64, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(got, ref32, rtol=2e-5, atol=1e-4)


def test_protocol_shape_and_process_noise_psd() -> None:
    for dyn in DYNS.values():
        assert dyn.state_names[:2] == ("T_C", "CEM_min") and len(dyn.state_names) == dyn.dim
        x0 = dyn.rest_state()
        Q = dyn.process_noise(x0, 37.0)
        assert np.all(np.linalg.eigvalsh(Q) > 0)
        traj = dyn.rollout(x0, np.full(5, 50.0))
        assert traj.shape == (6, dyn.dim)
        np.testing.assert_array_equal(traj[1], dyn.f(x0, 50.0))


def test_residual_structure_near_identity_at_init() -> None:
    from nss.model import NSSNet
    from tests.nss.conftest import NORM

    a = ARCHS["latent"]
    net = NSSNet(a, NORM, 1.0, torch.Generator().manual_seed(0))
    dyn = NSSCheckpoint.from_net(net, noise_for(a)).dynamics()
    x = np.array([45.0, 3.0, 0.1, -0.2])
    step = dyn.f(x, 60.0) - x
    assert abs(step[0]) < 1e-2 and np.all(np.abs(step[2:]) < 1e-2)
    assert step[1] > 0  # the dose only grows
