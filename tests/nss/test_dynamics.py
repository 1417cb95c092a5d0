"""NSSDynamics: equals the torch model; analytic Jacobian == jacrev == central differences."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from nss.checkpoint import NSSCheckpoint
from nss.dynamics import NSSDynamics
from tests.nss.conftest import ARCHS, make_net, noise_for, random_states

DYNS = {k: NSSCheckpoint.from_net(make_net(a), noise_for(a)).dynamics() for k, a in ARCHS.items()}
NETS64 = {
    k: NSSCheckpoint.from_net(make_net(a), noise_for(a)).net().double() for k, a in ARCHS.items()
}


def _state(dyn: NSSDynamics, T: float, logc: float, z: list[float], p: list[float]) -> np.ndarray:
    s = dyn.arch.slices
    x = np.zeros(dyn.dim)
    x[0], x[1] = T, 10.0**logc
    x[s.latent] = z[: dyn.arch.n_latent]
    x[s.parameters] = p[: len(dyn.arch.parameters)]
    return x


states = st.tuples(
    st.sampled_from(sorted(ARCHS)),
    st.floats(37.0, 65.0),
    st.floats(-4.0, 3.0),
    st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=2),
    st.floats(37.0, 70.0),
    st.lists(st.floats(-0.4, 0.4), min_size=2, max_size=2),
)


@settings(max_examples=60, deadline=None)
@given(states)
def test_jacobian_matches_autograd_and_central_differences(case) -> None:
    """For every architecture, parameter columns (d_alpha, d_R) and rows included."""
    name, T, logc, z, u, p = case
    dyn, net = DYNS[name], NETS64[name]
    x = _state(dyn, T, logc, z, p)
    F, G = dyn.jacobian(x, u)
    # torch.func.jacrev on the float64 torch model (same float32 weights).
    Fx, Gu = torch.func.jacrev(lambda a, b: net(a[None], b[None])[0], argnums=(0, 1))(
        torch.tensor(x), torch.tensor(u, dtype=torch.float64)
    )
    Fx, Gu = Fx.detach(), Gu.detach()
    np.testing.assert_allclose(F, Fx.numpy(), rtol=1e-10, atol=1e-10 * (1 + np.abs(F).max()))
    np.testing.assert_allclose(G[:, 0], Gu.numpy(), rtol=1e-10, atol=1e-10 * (1 + np.abs(G).max()))
    # Central differences with a per-coordinate step (CEM spans decades). They are
    # meaningless across the dose rate's kink at 43 C (R switches there).
    T_mean = 0.5 * (x[0] + dyn.f(x, u)[0])
    assume(abs(T_mean - 43.0) > 1e-2)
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
        X = random_states(dyn.dim, dyn.arch, 7, rng)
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
        # one state runs its own kernel (vector products): equal to rounding, not bitwise
        np.testing.assert_allclose(dyn.f(X, 50.0)[2], dyn.f(X[2], 50.0), rtol=1e-14, atol=1e-12)
        assert dyn.f(X.reshape(7, 1, -1), U.reshape(7, 1)).shape == (7, 1, dyn.dim)
        xn, F3, _ = dyn.f_and_jacobian(X, U)
        np.testing.assert_array_equal(xn, fb)
        np.testing.assert_array_equal(F3, Fb)


def test_float64_wrapper_equals_torch_model() -> None:
    rng = np.random.default_rng(2)
    for name, a in ARCHS.items():
        net32 = make_net(a)
        dyn = DYNS[name]
        X = random_states(dyn.dim, dyn.arch, 50, rng)
        U = rng.uniform(37, 70, 50)
        with torch.no_grad():
            ref32 = (
                net32(torch.tensor(X, dtype=torch.float32), torch.tensor(U, dtype=torch.float32))
                .double()
                .numpy()
            )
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


# -- fast paths vs a plain reference ----------------------------------------------
def _reference(dyn: NSSDynamics, x: np.ndarray, u: float):
    """Straightforward f, F, G of one state, layer by layer from the stored weights."""
    nm, arch, s = dyn.norm, dyn.arch, dyn.arch.slices
    n = dyn.dim
    a = [(x[0] - nm.T_mean_C) / nm.T_std_C]
    da = [np.eye(n + 1)[0] / nm.T_std_C]  # d feature / d [x, u]
    if arch.dose_input:
        a.append((np.log(x[1] + nm.cem_eps_min) - nm.logc_mean) / nm.logc_std)
        da.append(np.eye(n + 1)[1] / ((x[1] + nm.cem_eps_min) * nm.logc_std))
    for i in range(arch.n_latent):
        a.append(x[2 + i])
        da.append(np.eye(n + 1)[2 + i])
    if s.d_alpha is not None:
        a.append(x[s.d_alpha] / arch.parameter_scale)
        da.append(np.eye(n + 1)[s.d_alpha] / arch.parameter_scale)
    a.append((u - nm.u_mean_C) / nm.u_std_C)
    da.append(np.eye(n + 1)[n] / nm.u_std_C)
    a, da = np.array(a), np.array(da)
    h, dh = a, da
    for W, b in zip(dyn._W[:-1], dyn._b[:-1], strict=True):
        h = np.tanh(W @ h + b)
        dh = (1.0 - h**2)[:, None] * (W @ dh)
    o = dyn._W[-1] @ h + dyn._b[-1]
    do = dyn._W[-1] @ dh
    if dyn._L is not None:
        o = o + dyn._L @ a
        do = do + dyn._L @ da
    eye = np.eye(n + 1)
    # Increments of T and z, scaled by 1 + d_alpha when d_alpha scales time.
    inc_T, dinc_T = nm.dT_scale_C * o[0], nm.dT_scale_C * do[0]
    inc_z, dinc_z = nm.z_scale * o[1:-1], nm.z_scale * do[1:-1]
    if arch.time_scaled:
        sa, e_a = 1.0 + x[s.d_alpha], eye[s.d_alpha]
        dinc_T = sa * dinc_T + inc_T * e_a
        dinc_z = sa * dinc_z + inc_z[:, None] * e_a
        inc_T, inc_z = sa * inc_T, sa * inc_z
    T_next = x[0] + inc_T
    dT_next = dinc_T + eye[0]
    lr, dlr = nm.lograte_std * o[-1], nm.lograte_std * do[-1]
    if dyn._log_R is not None:
        Tm, dTm = 0.5 * (x[0] + T_next), 0.5 * (np.eye(n + 1)[0] + dT_next)
        above = Tm >= arch.dose_breakpoint_C
        logR = dyn._log_R[1] if above else dyn._log_R[0]
        if above and s.d_R is not None:  # R_high (1 + d_R)
            logR = logR + np.log1p(x[s.d_R])
            dlr = dlr + (arch.dose_breakpoint_C - Tm) / (1.0 + x[s.d_R]) * np.eye(n + 1)[s.d_R]
        lr, dlr = lr + (arch.dose_breakpoint_C - Tm) * logR, dlr - logR * dTm
    else:
        lr = lr + nm.lograte_mean
    inc = dyn.dt_s / 60.0 * np.exp(lr)
    m, p = arch.n_latent, s.parameters
    f = np.concatenate([[T_next, x[1] + inc], x[s.latent] + inc_z, x[p]])
    J = np.vstack([dT_next, eye[1] + inc * dlr, eye[2 : 2 + m] + dinc_z, eye[p.start : p.stop]])
    return f, J[:, :n], J[:, n:]


def _random_states(dyn: NSSDynamics, N: int, rng: np.random.Generator):
    X = np.column_stack(
        [rng.uniform(37, 65, N), 10.0 ** rng.uniform(-4, 3, N), rng.normal(size=(N, dyn.dim - 2))]
    )
    p = dyn.arch.slices.parameters
    X[:, p] = rng.uniform(-0.4, 0.4, (N, p.stop - p.start))
    X[:3, 0] = 43.0  # on the dose breakpoint
    X[3, 1] = 0.0
    return X, rng.uniform(37, 70, N)


def _close(a: np.ndarray, b: np.ndarray, rtol: float = 1e-12) -> None:
    """Equal to ``rtol`` relative to the largest entry of ``b`` (one state's f, F or G)."""
    assert a.shape == b.shape
    np.testing.assert_array_less(np.abs(a - b), rtol * np.abs(b).max() + 1e-300)


def test_fast_paths_equal_plain_reference_batch_equals_loop() -> None:
    from nss import load_dynamics
    from nss.dynamics import BLOCK

    rng = np.random.default_rng(3)
    dyns = [*DYNS.values(), load_dynamics("default"), load_dynamics("paper")]
    for dyn in dyns:
        N = BLOCK + 37  # several chunks of the batched kernels, the last one partial
        X, U = _random_states(dyn, N, rng)
        xb, Fb, Gb = dyn.f_and_jacobian(X, U)
        Qb = dyn.process_noise(X, U)
        np.testing.assert_array_equal(dyn.f(X, U), xb)
        Fj, Gj = dyn.jacobian(X, U)
        np.testing.assert_array_equal(Fj, Fb)
        np.testing.assert_array_equal(Gj, Gb)
        for i in [*range(12), *rng.choice(N, 20, replace=False)]:
            fr, Fr, Gr = _reference(dyn, X[i], U[i])
            for u in (U[i], np.array([U[i]]), float(U[i])):
                x1, F1, G1 = dyn.f_and_jacobian(X[i], u)
                assert x1.shape == (dyn.dim,) and F1.shape == (dyn.dim, dyn.dim)
                assert G1.shape == (dyn.dim, 1)
                _close(x1, fr)
                _close(F1, Fr)
                _close(G1, Gr)
                np.testing.assert_array_equal(dyn.f(X[i], u), x1)
            # one state (compiled loops) == the same state inside a batch (BLAS products):
            # two summation orders, so the tolerance of the reference comparison.
            _close(xb[i], x1)
            _close(Fb[i], F1)
            _close(Gb[i], G1)
            # process noise: ProcessNoise.matrix of the predicted increment
            Qr = dyn.noise.matrix(np.float64(fr[1]) - X[i, 1])
            Q1 = dyn.process_noise(X[i], U[i])
            np.testing.assert_allclose(Q1, Qr, rtol=1e-9)
            np.testing.assert_allclose(Qb[i], Q1, rtol=1e-9)
            assert Q1.shape == (dyn.dim, dyn.dim)


def test_fast_paths_fresh_outputs_pickle_and_threads() -> None:
    import pickle
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(4)
    dyn = DYNS["latent"]
    X, U = _random_states(dyn, 64, rng)
    x0, F0, G0 = dyn.f_and_jacobian(X[0], U[0])
    keep = (x0.copy(), F0.copy(), G0.copy())
    dyn.f_and_jacobian(X[1], U[1])  # must not overwrite earlier results
    for a, b in zip((x0, F0, G0), keep, strict=True):
        np.testing.assert_array_equal(a, b)
    x_in = X[0].copy()
    dyn.f(X[0], U[0])
    np.testing.assert_array_equal(X[0], x_in)  # inputs untouched
    clone = pickle.loads(pickle.dumps(dyn))
    np.testing.assert_array_equal(clone.f(X, U), dyn.f(X, U))
    with ThreadPoolExecutor(4) as ex:
        got = list(ex.map(lambda i: dyn.f_and_jacobian(X[i], U[i]), range(64)))
    for i, (xi, Fi, Gi) in enumerate(got):
        np.testing.assert_array_equal(Gi, dyn.jacobian(X[i], U[i])[1])
        np.testing.assert_array_equal(xi, dyn.f(X[i], U[i]))
        np.testing.assert_array_equal(Fi, dyn.jacobian(X[i], U[i])[0])
    # a non-finite dose does not leak into the temperature when the dose is not an input
    x = X[0].copy()
    x[1] = np.inf
    assert np.isfinite(dyn.f(x, U[0])[[0, 2, 3]]).all()


def test_process_noise_after_f_reuses_the_pass_exactly() -> None:
    """A particle filter asks for Q right after f at the same states: same values, cheaper."""
    import nss

    dyn = nss.load_dynamics("default")
    rng = np.random.default_rng(7)
    X = np.tile(dyn.rest_state(), (600, 1))
    X[:, 0] += rng.normal(0.0, 2.0, 600)
    X[:, 1] = rng.uniform(0.0, 5.0, 600)
    u = np.array([60.0])
    cold = dyn.process_noise(X, u)
    out = dyn.f(X, u)
    out += 1.0  # the caller owns f's output; the remembered pass must not change
    np.testing.assert_array_equal(dyn.process_noise(X, u), cold)
    X2 = X.copy()
    X2[3, 0] += 0.5  # different states: a fresh pass, matching a one-state evaluation
    np.testing.assert_allclose(
        dyn.process_noise(X2, u)[3], dyn.process_noise(X2[3], u), rtol=1e-12, atol=0
    )


def test_one_state_process_noise_after_f_is_unchanged() -> None:
    """The one-state memo of the dose step gives exactly the cold value."""
    import nss

    warm, cold = nss.load_dynamics("default"), nss.load_dynamics("default")
    rng = np.random.default_rng(11)
    for _ in range(50):
        x = warm.rest_state()
        x[0], x[1] = rng.uniform(37.0, 60.0), rng.uniform(0.0, 50.0)
        x[2:] = rng.normal(0.0, 1.0, warm.dim - 2)
        u = np.array([rng.uniform(37.0, 70.0)])
        warm.f_and_jacobian(x, u)
        np.testing.assert_array_equal(warm.process_noise(x, u), cold.process_noise(x, u))
        warm.f(x + 1e-3, u)  # a different state in between: no stale reuse
        np.testing.assert_array_equal(warm.process_noise(x, u), cold.process_noise(x, u))


def test_batches_are_bitwise_the_same_on_any_number_of_threads() -> None:
    import pickle

    import pytest

    from nss import load_dynamics
    from nss.dynamics import PARALLEL_MIN_STATES

    dyn = load_dynamics("default")
    rng = np.random.default_rng(9)
    X, U = _random_states(dyn, PARALLEL_MIN_STATES + 13, rng)
    dyn.threads = 1
    one = dyn.f_and_jacobian(X, U)
    for threads in (2, 3, None):
        dyn.threads = threads
        for a, b in zip(dyn.f_and_jacobian(X, U), one, strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(dyn.f(X, U), one[0])
    dyn.threads = 2
    assert pickle.loads(pickle.dumps(dyn)).threads == 2
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises((ValueError, TypeError)):
            dyn.threads = bad  # type: ignore[assignment]


def test_one_pass_methods_equal_the_plain_methods() -> None:
    """f_and_jacobian / linearize (and CemMeasurement.linearize) pass check_models, for
    every architecture, one state and a batch, and through the studies' noise wrapper;
    so does linearized_rollout, for one state."""
    from estimators.testing import check_models
    from plant.sensors import CemMeasurement
    from studies.wiring import InflatedNoise

    meas = CemMeasurement.for_sensor(0.2)
    rng = np.random.default_rng(4)
    for dyn in DYNS.values():
        X, U = _random_states(dyn, 40, rng)
        U = U[:, None]
        for model in (dyn, InflatedNoise(dyn, 1.5, 0.01)):
            for x, u in ((X[0], U[0]), (X[1], float(U[1, 0])), (X, U)):
                checked = check_models(model, meas, x, u)
                path = (
                    ["Dynamics.linearized_rollout", "Dynamics.rollout"] if np.ndim(x) == 1 else []
                )
                assert checked == [
                    "Dynamics.f_and_jacobian",
                    "Dynamics.linearize",
                    "Measurement.linearize",
                    "Dynamics.process_noise_diagonal",
                    *path,
                ]
        # one state through the packed kernel equals the same state in a batch
        fb, Fb, Qb = dyn.linearize(X, U)
        f1, F1, Q1 = dyn.linearize(X[7], U[7])
        np.testing.assert_allclose(f1, fb[7], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(F1, Fb[7], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Q1, Qb[7], rtol=1e-12, atol=1e-18)


def test_batched_process_noise_is_the_noise_models_matrix_bitwise() -> None:
    rng = np.random.default_rng(12)
    for dyn in DYNS.values():
        X, U = _random_states(dyn, 300, rng)
        d = dyn.f(X, U)[:, 1] - X[:, 1]
        np.testing.assert_array_equal(dyn.process_noise(X, U), dyn.noise.matrix(d))
        np.testing.assert_array_equal(dyn.linearize(X, U)[2], dyn.noise.matrix(d))
