"""What an epoch of NSS training costs, with the groups' gradients in threads and without.

Run with ``make bench`` (or ``pytest -s -m bench tests/bench/bench_training.py``).
The shipped ``parametric`` model's training data (its README commands: 1000 paper
and extended step-offs of 500 s, 300 regulated treatments of 1500 s, each under its
own d_alpha and d_R; 90 % of each group trains, as in ``train``): one rollout-phase
gradient computed group after group (``loss.backward()`` each) and with each group
in a thread of its own (:func:`nss.training._full_episode_gradients`), interleaved,
median of rounds; and one validation over the other 10 %. The two gradients are
checked equal bit for bit. Issue 13's target is the whole training of ``parametric``
in 5 minutes (the README gives the time of its command). Nothing here asserts a time.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

from nss import checkpoint
from nss.training import (
    TrainingConfig,
    Trajectories,
    _full_episode_gradients,
    _Group,
    _loss,
    evaluate,
)
from plant.dataset import PlantConfig, make_parametric_dataset, make_regulated_dataset

pytestmark = pytest.mark.bench


def test_bench_rollout_epoch() -> None:
    torch.set_num_threads(1)
    plant = PlantConfig()
    short = Trajectories.from_dataset(make_parametric_dataset(plant))
    long = Trajectories.from_dataset(make_regulated_dataset(plant, halfwidth=0.35))
    val = [short.subset(np.arange(900, 1000)), long.subset(np.arange(270, 300))]
    short, long = short.subset(np.arange(900)), long.subset(np.arange(270))
    net = checkpoint.load("nss/pretrained/parametric.safetensors").net()
    cfg = TrainingConfig()
    n_steps = short.u_C.size + long.u_C.size
    tg = [_Group.of(net, d, d.u_C.size / n_steps) for d in (short, long)]
    starts = [g.start(net, slice(None), 37.0) for g in tg]

    def in_turn() -> list[torch.Tensor]:
        net.zero_grad(set_to_none=True)
        for g, x0 in zip(tg, starts, strict=True):
            states, lograte = net.rollout(x0, g.u)
            loss = _loss(net, cfg, states[:, 1:], lograte, g.T[:, 1:], g.c[:, 1:], g.r)
            (g.weight * loss).backward()
        return [p.grad.clone() for p in net.parameters()]

    def threaded(pool: ThreadPoolExecutor) -> list[torch.Tensor]:
        net.zero_grad(set_to_none=True)
        _full_episode_gradients(net, cfg, tg, starts, pool)
        return [p.grad.clone() for p in net.parameters()]

    times: dict[str, list[float]] = {"in turn": [], "threads": [], "validation": []}
    with ThreadPoolExecutor(len(tg)) as pool:
        for _ in range(3):
            t0 = time.perf_counter()
            a = in_turn()
            t1 = time.perf_counter()
            b = threaded(pool)
            t2 = time.perf_counter()
            evaluate(net, val, cfg)
            t3 = time.perf_counter()
            times["in turn"].append(t1 - t0)
            times["threads"].append(t2 - t1)
            times["validation"].append(t3 - t2)
            assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    med = {k: float(np.median(v)) for k, v in times.items()}
    print(
        f"\nrollout-phase gradient over {short.n_episodes} x {short.u_C.shape[1]} and "
        f"{long.n_episodes} x {long.u_C.shape[1]} steps (median of 3): "
        f"group after group {med['in turn']:.2f} s, each group in its thread "
        f"{med['threads']:.2f} s ({med['in turn'] / med['threads']:.2f}x, equal bit for bit); "
        f"one validation (100 and 30 other episodes) {med['validation']:.2f} s"
    )
