"""Parameter states (d_alpha, d_R): constant under f, identity rows, random walk in Q,
d_R as the plant's dose constant, records that old checkpoints still read.

The Jacobians' parameter columns are checked against autograd and central
differences with every other column (``test_dynamics``, the ``parametric``
architectures of ``conftest.ARCHS``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import nss
from estimators.layout import StateLayout
from nss.architecture import NSSArchitecture
from nss.checkpoint import CheckpointError, NSSCheckpoint, load, metadata_path, save
from nss.dynamics import BLOCK, NSSDynamics
from nss.noise import DEFAULT_PARAMETER_STD, ProcessNoise
from plant.dose import CemParameters, cem43_increment
from plant.errors import ConfigError
from tests.nss.conftest import ARCHS, make_net, noise_for, random_states

PARAMETRIC = ("parametric", "parametric_reversed")


def _dyn(name: str) -> NSSDynamics:
    arch = ARCHS[name]
    return NSSCheckpoint.from_net(make_net(arch), noise_for(arch)).dynamics()


DYNS = {name: _dyn(name) for name in PARAMETRIC}


def _states(dyn: NSSDynamics, N: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X = random_states(dyn.dim, dyn.arch, N, rng)
    X[:, 0] = rng.uniform(37.0, 65.0, N)
    return X, rng.uniform(37.0, 70.0, N)


@pytest.mark.parametrize("name", PARAMETRIC)
def test_groups_names_and_layout(name: str) -> None:
    dyn = DYNS[name]
    params = ARCHS[name].parameters
    assert dyn.state_groups["parameters"] == params
    assert dyn.state_names[-len(params) :] == params
    layout = StateLayout.of(dyn)
    assert layout.group("parameters") == params
    assert layout.slice("parameters") == dyn.arch.slices.parameters == slice(dyn.dim - 2, dyn.dim)
    s = dyn.arch.slices
    assert (dyn.state_names[s.d_alpha], dyn.state_names[s.d_R]) == ("d_alpha", "d_R")
    np.testing.assert_array_equal(dyn.rest_state()[s.parameters], 0.0)


@pytest.mark.parametrize("name", PARAMETRIC)
def test_parameters_are_constant_and_their_rows_the_identity(name: str) -> None:
    dyn = DYNS[name]
    p = dyn.arch.slices.parameters
    X, U = _states(dyn, BLOCK + 13, 1)
    xb, Fb, Gb = dyn.f_and_jacobian(X, U)
    np.testing.assert_array_equal(dyn.f(X, U)[:, p], X[:, p])
    np.testing.assert_array_equal(xb[:, p], X[:, p])
    eye = np.eye(dyn.dim)[p]
    np.testing.assert_array_equal(Fb[:, p], np.broadcast_to(eye, (len(X), *eye.shape)))
    np.testing.assert_array_equal(Gb[:, p], 0.0)
    for i in range(5):
        x1, F1, G1 = dyn.f_and_jacobian(X[i], U[i])
        np.testing.assert_array_equal(x1[p], X[i, p])
        np.testing.assert_array_equal(F1[p], eye)
        np.testing.assert_array_equal(G1[p], 0.0)
        f2, F2, _ = dyn.linearize(X[i], np.array([U[i]]))
        np.testing.assert_array_equal(f2[p], X[i, p])
        np.testing.assert_array_equal(F2[p], eye)
    traj = dyn.rollout(X[0], np.full(50, 60.0))
    np.testing.assert_array_equal(traj[:, p], np.broadcast_to(X[0, p], (51, 2)))


@pytest.mark.parametrize("name", PARAMETRIC)
def test_parameter_columns_are_exercised(name: str) -> None:
    """d_alpha moves the temperature, the latent states and the dose; d_R only the dose."""
    dyn = DYNS[name]
    s = dyn.arch.slices
    X, U = _states(dyn, 40, 2)
    X[:, 0] = 50.0  # above the breakpoint, so that d_R acts
    _, F, _ = dyn.f_and_jacobian(X, U)
    assert np.all(np.abs(F[:, s.T, s.d_alpha]) > 0)
    assert np.all(np.abs(F[:, s.latent, s.d_alpha]) > 0)
    assert np.all(np.abs(F[:, s.CEM, s.d_alpha]) > 0)
    assert np.all(F[:, s.CEM, s.d_R] < 0)  # R^(43 - Tm) falls as R grows, above 43 C
    # Nothing but the dose (and d_R itself) depends on d_R, not even by rounding.
    others = [i for i in range(dyn.dim) if i not in (s.CEM, s.d_R)]
    np.testing.assert_array_equal(F[:, others, s.d_R], 0.0)
    X2 = X.copy()
    X2[:, s.d_R] += 0.1
    np.testing.assert_array_equal(dyn.f(X2, U)[:, others], dyn.f(X, U)[:, others])
    np.testing.assert_array_equal(dyn.f(X2[0], U[0])[others], dyn.f(X[0], U[0])[others])


@pytest.mark.parametrize("name", PARAMETRIC)
def test_d_R_scales_R_high_as_the_plant_does(name: str) -> None:
    """The dose increment with d_R over that without is the plant's, above and below 43 C."""
    dyn = DYNS[name]
    s = dyn.arch.slices
    X, U = _states(dyn, 200, 3)
    X[:, 0] = np.linspace(38.0, 60.0, 200)
    nominal = X.copy()
    nominal[:, s.d_R] = 0.0
    T_next = dyn.f(X, U)[:, 0]
    Tm = 0.5 * (X[:, 0] + T_next)
    ratio = (dyn.f(X, U)[:, 1] - X[:, 1]) / (dyn.f(nominal, U)[:, 1] - X[:, 1])
    expected = np.array(
        [
            cem43_increment(t, 60.0, CemParameters().with_errors(float(d)))
            / cem43_increment(t, 60.0, CemParameters())
            for t, d in zip(Tm, X[:, s.d_R], strict=True)
        ]
    )
    assert (Tm < 43.0).any() and (Tm >= 43.0).any()
    np.testing.assert_allclose(ratio, expected, rtol=1e-10)
    np.testing.assert_array_equal(ratio[Tm < 43.0], 1.0)


@pytest.mark.parametrize("name", PARAMETRIC)
def test_random_walk_on_the_parameters_diagonal_of_Q(name: str) -> None:
    dyn = DYNS[name]
    p = dyn.arch.slices.parameters
    X, U = _states(dyn, BLOCK + 5, 4)
    walk = np.diag(np.full(2, dyn.noise.parameter_std**2))
    Qs = [
        dyn.process_noise(X, U),
        dyn.linearize(X, U)[2],
        *(dyn.process_noise(X[i], U[i])[None] for i in range(3)),
        *(dyn.linearize(X[i], np.array([U[i]]))[2][None] for i in range(3)),
    ]
    for Q in Qs:
        np.testing.assert_array_equal(Q[:, p, p], np.broadcast_to(walk, (len(Q), 2, 2)))
        np.testing.assert_array_equal(Q[:, p, : p.start], 0.0)
        np.testing.assert_array_equal(Q[:, : p.start, p], 0.0)
        assert np.all(np.linalg.eigvalsh(Q) > 0)
    assert noise_for(ARCHS[name]).parameter_std == 1e-3 == dyn.noise.parameter_std


def test_random_walk_default_and_override_when_loading(tmp_path: Path) -> None:
    arch = ARCHS["parametric"]
    noise = ProcessNoise(
        T_std_C=0.01, cem_rel_std=0.05, cem_abs_std_min=1e-9, latent_std=0.002,
        n_latent=arch.n_latent, n_parameters=2,
    )  # fmt: skip
    assert noise.parameter_std == DEFAULT_PARAMETER_STD == 1e-4
    path = save(tmp_path / "p.safetensors", NSSCheckpoint.from_net(make_net(arch), noise))
    x = np.zeros(arch.n_state)
    x[0] = 45.0
    Q = nss.load_dynamics(path).process_noise(x, 60.0)
    np.testing.assert_array_equal(np.diag(Q)[-2:], 1e-8)
    dyn = nss.load_dynamics(path, parameter_std=3e-3)
    assert dyn.noise.parameter_std == 3e-3
    np.testing.assert_array_equal(np.diag(dyn.linearize(x, np.array([60.0]))[2])[-2:], 9e-6)
    np.testing.assert_array_equal(dyn.f(x, 60.0), nss.load_dynamics(path).f(x, 60.0))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError):
            nss.load_dynamics(path, parameter_std=bad)
    with pytest.raises(ConfigError, match="parameter states"):
        nss.load_dynamics("default", parameter_std=1e-3)


def test_records_round_trip_and_nominal_records_are_unchanged(tmp_path: Path) -> None:
    arch = ARCHS["parametric"]
    assert NSSArchitecture.from_dict(arch.to_dict()) == arch
    assert arch.to_dict()["parameters"] == ["d_alpha", "d_R"]
    nominal = ARCHS["latent"]
    assert "parameters" not in nominal.to_dict() and "parameter_scale" not in nominal.to_dict()
    noise = noise_for(arch)
    assert ProcessNoise.from_dict(noise.to_dict()) == noise
    assert set(noise_for(nominal).to_dict()) == {
        "T_std_C", "cem_rel_std", "cem_abs_std_min", "latent_std", "n_latent",
    }  # fmt: skip
    # The shipped nominal models' records are what they were (written before parameters).
    for name in ("paper", "default"):
        meta = json.loads(metadata_path(nss.pretrained_path(name)).read_text())
        ck = load(nss.pretrained_path(name))
        assert ck.arch.to_dict() == meta["architecture"]
        assert ck.noise.to_dict() == meta["process_noise"]
        assert ck.arch.parameters == () and ck.noise.n_parameters == 0
    # A parametric checkpoint round-trips bit for bit.
    path = save(tmp_path / "p.safetensors", NSSCheckpoint.from_net(make_net(arch), noise))
    again = save(tmp_path / "again.safetensors", load(path))
    assert again.read_bytes() == path.read_bytes()
    assert metadata_path(again).read_bytes() == metadata_path(path).read_bytes()
    meta = json.loads(metadata_path(path).read_text())
    assert meta["format_version"] == 1
    assert meta["state_names"][-2:] == ["d_alpha", "d_R"]
    assert meta["state_units"][-2:] == ["1", "1"]
    assert meta["state_groups"][-1] == ["parameters", ["d_alpha", "d_R"]]
    assert meta["process_noise"]["n_parameters"] == 2


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: m["process_noise"].update(n_parameters=1), "another state size"),
        (lambda m: m["process_noise"].pop("n_parameters"), "another state size"),
        (lambda m: m["process_noise"].update(parameter_std=-1.0), "must be finite and > 0"),
        (lambda m: m["architecture"].update(parameters=["d_alpha", "d_x"]), "unknown parameter"),
        (lambda m: m["architecture"].update(parameters="d_R"), "list of names"),
        (lambda m: m["architecture"].update(parameter_scale=0.0), "must be > 0"),
    ],
)
def test_bad_parameter_metadata(tmp_path: Path, edit, match: str) -> None:
    arch = ARCHS["parametric"]
    path = save(tmp_path / "p.safetensors", NSSCheckpoint.from_net(make_net(arch), noise_for(arch)))
    meta = json.loads(metadata_path(path).read_text())
    edit(meta)
    metadata_path(path).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=match) as info:
        load(path)
    assert "\n" not in str(info.value)


def test_architecture_validation() -> None:
    with pytest.raises(ConfigError, match="unknown parameter state"):
        NSSArchitecture(parameters=("d_k",))
    with pytest.raises(ConfigError, match="distinct"):
        NSSArchitecture(parameters=("d_R", "d_R"))
    with pytest.raises(ConfigError, match="dose_structure"):
        NSSArchitecture(parameters=("d_R",), dose_structure=False)
    with pytest.raises(ConfigError, match="parameter_scale"):
        NSSArchitecture(parameters=("d_alpha",), parameter_scale=float("inf"))
    a = NSSArchitecture(n_latent=3, parameters=("d_alpha", "d_R"))
    assert (a.n_state, a.n_features, a.n_outputs) == (7, 6, 5)
    b = NSSArchitecture(n_latent=3, parameters=("d_R",))
    assert (b.n_state, b.n_features) == (6, 5)


def test_torch_model_carries_the_parameters() -> None:
    arch = ARCHS["parametric"]
    net = make_net(arch).double()
    s = arch.slices
    x = net.rest_state(4)
    x[:, s.T] = torch.tensor([40.0, 45.0, 50.0, 55.0], dtype=torch.float64)
    x[:, s.parameters] = torch.tensor([[0.1, -0.2]] * 4, dtype=torch.float64)
    with torch.no_grad():
        xn = net(x, torch.full((4,), 60.0, dtype=torch.float64))
    assert torch.equal(xn[:, s.parameters], x[:, s.parameters])


def test_d_alpha_scales_time_when_the_net_ignores_it() -> None:
    """With its feature's weights zero, d_alpha only scales the T and z increments by
    1 + d_alpha (time runs that much faster); without alpha_time_scale, not at all."""
    for name in PARAMETRIC:
        arch = ARCHS[name]
        net = make_net(arch)
        with torch.no_grad():
            net.mlp[0].weight[:, arch.n_features - 2] = 0.0  # the feature a = d_alpha / scale
            if net.bypass is not None:
                net.bypass.weight[:, arch.n_features - 2] = 0.0
        dyn = NSSCheckpoint.from_net(net, noise_for(arch)).dynamics()
        s = arch.slices
        X, U = _states(dyn, 30, 5)
        nominal = X.copy()
        nominal[:, s.d_alpha] = 0.0
        rows = [s.T, *range(s.latent.start, s.latent.stop)]
        got = dyn.f(X, U)[:, rows] - X[:, rows]
        ref = dyn.f(nominal, U)[:, rows] - X[:, rows]
        factor = (1.0 + X[:, s.d_alpha, None]) if arch.time_scaled else 1.0
        np.testing.assert_allclose(got, factor * ref, rtol=1e-9, atol=1e-13)
    assert ARCHS["parametric"].time_scaled and not ARCHS["parametric_reversed"].time_scaled
