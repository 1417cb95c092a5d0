"""Training on groups of episodes of different lengths (short step-offs beside long holds)."""

from __future__ import annotations

import numpy as np
import pytest

from nss.architecture import NSSArchitecture
from nss.checkpoint import NSSCheckpoint
from nss.noise import estimate_process_noise
from nss.normalization import Normalizer
from nss.training import TrainingConfig, Trajectories, evaluate, train
from plant.errors import DataError
from tests.nss.conftest import linear_trajectories, make_net

ARCH = NSSArchitecture(hidden=(8, 8), n_latent=1)
FAST = TrainingConfig(warmup_epochs=1, epochs=3, eval_every=1, val_fraction=0.25, batch_episodes=8)


def _halves(data: Trajectories) -> tuple[Trajectories, Trajectories]:
    n = data.n_episodes // 2
    return data.subset(np.arange(n)), data.subset(np.arange(n, data.n_episodes))


def test_normalizer_of_groups_is_that_of_all_their_steps() -> None:
    data = linear_trajectories(n_episodes=10, steps=60)
    a, b = _halves(data)
    one = Normalizer.from_data(data.T_C, data.cem_min, data.u_C, 1.0)
    two = Normalizer.from_data([a.T_C, b.T_C], [a.cem_min, b.cem_min], [a.u_C, b.u_C], 1.0)
    for k, v in one.to_dict().items():
        assert two.to_dict()[k] == pytest.approx(v, rel=1e-12), k
    # Of different lengths: the statistics of the pooled steps, not of a padded array.
    short = linear_trajectories(n_episodes=4, steps=30, seed=1)
    mixed = Normalizer.from_data([data.T_C, short.T_C], [data.cem_min, short.cem_min],
                                 [data.u_C, short.u_C], 1.0)  # fmt: skip
    pooled_u = np.concatenate([data.u_C.ravel(), short.u_C.ravel()])
    dT = np.concatenate([np.diff(data.T_C).ravel(), np.diff(short.T_C).ravel()])
    assert mixed.u_mean_C == pytest.approx(pooled_u.mean(), rel=1e-12)
    assert mixed.dT_scale_C == pytest.approx(dT.std(), rel=1e-12)


def test_evaluate_and_noise_pool_the_groups() -> None:
    net = make_net(ARCH)
    data = linear_trajectories(n_episodes=10, steps=60)
    a, b = _halves(data)
    one, two = evaluate(net, data), evaluate(net, [a, b])
    assert two.keys() == one.keys()
    for k, v in one.items():
        assert two[k] == pytest.approx(v, rel=1e-6), k
    na, nb = estimate_process_noise(net, data), estimate_process_noise(net, [a, b])
    assert nb.T_std_C == pytest.approx(na.T_std_C, rel=1e-9)
    assert nb.cem_rel_std == pytest.approx(na.cem_rel_std, rel=1e-9)
    # Groups of different lengths: the worst error is the worse group's.
    long = linear_trajectories(n_episodes=6, steps=150, seed=2)
    both = evaluate(net, [data, long])
    assert both["max_abs_T_err_C"] == max(
        evaluate(net, data)["max_abs_T_err_C"], evaluate(net, long)["max_abs_T_err_C"]
    )


def test_trains_on_groups_of_different_lengths() -> None:
    short = linear_trajectories(n_episodes=12, steps=60, seed=0)
    long = linear_trajectories(n_episodes=8, steps=200, seed=1)
    res = train([short, long], ARCH, FAST)
    # Each group is split on its own; the indices count both groups' episodes in order.
    assert sorted(np.r_[res.train_idx, res.val_idx]) == list(range(20))
    assert (
        np.isin(res.val_idx, np.arange(12)).any() and np.isin(res.val_idx, np.arange(12, 20)).any()
    )
    # The linear start comes from the long group: the known order-2 system, nearly exactly.
    assert res.metrics["linear_max_abs_T_err_C"] < 3e-3
    dyn = NSSCheckpoint.from_training(res).dynamics()
    for d in (short, long):
        x = dyn.rollout(np.broadcast_to(dyn.rest_state(), (d.n_episodes, dyn.dim)), d.u_C)
        assert np.abs(x[..., 0] - d.T_C).max() < 0.02
    a = train([short, long], ARCH, FAST)
    for va, vb in zip(res.net.state_dict().values(), a.net.state_dict().values(), strict=True):
        assert va.equal(vb)


def test_groups_must_agree() -> None:
    short = linear_trajectories(n_episodes=6, steps=40)
    other_dt = Trajectories(short.u_C, short.T_C, short.cem_min, 2.0)
    with pytest.raises(DataError, match="dt_s"):
        train([short, other_dt], ARCH, FAST)
    with pytest.raises(DataError, match="non-empty"):
        train([], ARCH, FAST)
    one = short.subset(np.array([0]))
    with pytest.raises(DataError, match="2 episodes per group"):
        train([short, one], ARCH, FAST)


def test_perturbation_figures_are_those_of_four_separate_rollouts() -> None:
    """``evaluate`` runs its four perturbed starts as one batch; each must behave as alone."""
    import torch

    net = make_net(ARCH)
    data = linear_trajectories(n_episodes=5, steps=80)
    cfg = TrainingConfig()
    got = evaluate(net, data, cfg)
    u = torch.as_tensor(data.u_C, dtype=torch.float32)
    iT, iC = net.arch.slices.T, net.arch.slices.CEM
    with torch.no_grad():
        states, _ = net.rollout(net.rest_state(data.n_episodes), u)
        k0 = data.u_C.shape[1] // 4
        grow = final = 0.0
        d_T, fac = cfg.perturb_T_C, cfg.perturb_cem_factor
        for sT, sc in ((d_T, fac), (-d_T, 1 / fac), (d_T, 1 / fac), (-d_T, fac)):
            xp = states[:, k0].clone()
            xp[:, iT] += sT
            xp[:, iC] *= sc
            sp, _ = net.rollout(xp, u[:, k0:])
            dev = (sp[:, :, iT] - states[:, k0:, iT]).abs().double().numpy() / d_T
            grow, final = max(grow, dev.max()), max(final, dev[:, -1].max())
    assert grow > 0.01  # the random net reacts to the perturbations
    assert got["perturb_T_growth"] == grow
    assert got["perturb_T_final"] == final
