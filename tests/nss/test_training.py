"""Training recovers a known linear system; it is deterministic for a seed."""

from __future__ import annotations

import numpy as np
import pytest

from nss.architecture import NSSArchitecture
from nss.checkpoint import NSSCheckpoint
from nss.training import EpochInfo, TrainingConfig, Trajectories, train
from nss.windows import chunk_bounds, sliding_windows
from plant.errors import ConfigError, DataError

ARCH = NSSArchitecture(hidden=(8, 8), n_latent=1)
FAST = TrainingConfig(warmup_epochs=1, epochs=3, eval_every=1, val_fraction=0.25, batch_episodes=8)


def test_recovers_known_linear_system(linear_data: Trajectories) -> None:
    seen: list[EpochInfo] = []
    res = train(linear_data, ARCH, FAST, on_epoch=seen.append)
    assert [i.phase for i in seen] == ["warmup", "rollout", "rollout", "rollout"]
    # The identified linear start is already essentially exact (order 2 system).
    assert res.metrics["linear_max_abs_T_err_C"] < 1e-3
    dyn = NSSCheckpoint.from_training(res).dynamics()
    x = dyn.rollout(np.broadcast_to(dyn.rest_state(), (16, dyn.dim)), linear_data.u_C)
    assert np.abs(x[..., 0] - linear_data.T_C).max() < 0.02
    rel = np.abs(x[..., 1] - linear_data.cem_min) / (linear_data.cem_min + 1.0)
    assert rel.max() < 0.02
    assert res.noise.T_std_C < 0.01


def test_deterministic_for_a_seed(linear_data: Trajectories) -> None:
    cfg = TrainingConfig(
        warmup_epochs=1, epochs=1, eval_every=1, val_fraction=0.25, batch_episodes=8, seed=3
    )
    a, b = train(linear_data, ARCH, cfg), train(linear_data, ARCH, cfg)
    for (k, va), vb in zip(a.net.state_dict().items(), b.net.state_dict().values(), strict=True):
        assert va.equal(vb), k
    np.testing.assert_array_equal(a.val_idx, b.val_idx)


def test_config_validation_and_round_trip() -> None:
    cfg = TrainingConfig(restarts=(2, 1))
    assert TrainingConfig.from_dict(cfg.to_dict()) == cfg and cfg.total_epochs == 3
    with pytest.raises(ConfigError):
        TrainingConfig(val_fraction=1.5)
    with pytest.raises(ConfigError):
        TrainingConfig.from_dict({"learning_rate": 1.0})
    assert NSSArchitecture.from_dict(ARCH.to_dict()) == ARCH
    with pytest.raises(ConfigError):
        NSSArchitecture(activation="relu")


def test_bad_data_rejected() -> None:
    u = np.full((3, 4), 50.0)
    T = np.full((3, 5), 40.0)
    with pytest.raises(DataError):
        Trajectories(u, T[:, :4], T, 1.0)
    c = np.zeros((3, 5))
    c[0, 2] = -1.0
    with pytest.raises(DataError, match="non-decreasing"):
        Trajectories(u, T, c, 1.0)


def test_windows_are_views() -> None:
    assert list(chunk_bounds(5, 2)) == [(0, 2), (2, 4), (4, 5)]
    a = np.arange(24.0).reshape(2, 6, 2)
    w = sliding_windows(a, 3, stride=2)
    assert w.shape == (2, 2, 3, 2) and np.shares_memory(w, a)
    np.testing.assert_array_equal(w[1, 1], a[1, 2:5])


def test_trains_a_parametric_model_on_parametric_data() -> None:
    from nss.noise import DEFAULT_PARAMETER_STD
    from plant import Domain, PlantConfig
    from plant.dataset import make_parametric_dataset

    small = PlantConfig(domain=Domain(dim=1, cells_x=60))
    ds = make_parametric_dataset(small, n_extended=8, steps=40, seed=1, n_alpha=3)
    data = Trajectories.from_dataset(ds)
    assert data.param_names == ("d_alpha", "d_R") and data.params.shape == (48, 2)
    np.testing.assert_array_equal(data.params[:, 1], ds.parameters["d_R"])
    np.testing.assert_array_equal(data.subset(np.array([3, 5])).params, data.params[[3, 5]])
    np.testing.assert_array_equal(data.parameter_columns(("d_R", "d_alpha")), data.params[:, ::-1])
    arch = NSSArchitecture(hidden=(8, 8), n_latent=1, parameters=("d_alpha", "d_R"))
    res = train(data, arch, FAST)
    assert res.noise.n_parameters == 2 and res.noise.parameter_std == DEFAULT_PARAMETER_STD
    dyn = NSSCheckpoint.from_training(res).dynamics()
    assert dyn.state_names == ("T_C", "CEM_min", "z1", "d_alpha", "d_R")
    assert np.isfinite(res.metrics["val_max_abs_T_err_C"])
    # The model's parameters must be the data's.
    with pytest.raises(DataError, match="parameter states"):
        train(data, ARCH, FAST)
    nominal = Trajectories(data.u_C, data.T_C, data.cem_min, data.dt_s)
    with pytest.raises(DataError, match="parameter states"):
        train(nominal, arch, FAST)
    with pytest.raises(DataError, match="params"):
        Trajectories(data.u_C, data.T_C, data.cem_min, 1.0, params=data.params)
