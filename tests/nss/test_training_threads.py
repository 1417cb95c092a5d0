"""What training runs in threads: each group's gradient, and the validations."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

from nss.architecture import NSSArchitecture
from nss.training import TrainingConfig, _full_episode_gradients, _Group, _loss
from nss.validation_queue import ValidationQueue
from tests.nss.conftest import linear_trajectories, make_net

ARCH = NSSArchitecture(hidden=(8, 8), n_latent=1)


def test_group_gradients_are_those_of_backward_group_after_group() -> None:
    net = make_net(ARCH)
    cfg = TrainingConfig()
    data = [linear_trajectories(12, 60, seed=0), linear_trajectories(8, 200, seed=1)]
    n_steps = sum(d.u_C.size for d in data)
    tg = [_Group.of(net, d, d.u_C.size / n_steps) for d in data]
    starts = [g.start(net, slice(None), 37.0) for g in tg]
    loss_ref = 0.0
    for g, x0 in zip(tg, starts, strict=True):
        states, lograte = net.rollout(x0, g.u)
        loss = g.weight * _loss(net, cfg, states[:, 1:], lograte, g.T[:, 1:], g.c[:, 1:], g.r)
        loss.backward()
        loss_ref += float(loss.detach())
    ref = [p.grad.clone() for p in net.parameters()]
    net.zero_grad(set_to_none=True)
    with ThreadPoolExecutor(2) as pool:
        loss_f = _full_episode_gradients(net, cfg, tg, starts, pool)
    assert loss_f == loss_ref
    for p, r in zip(net.parameters(), ref, strict=True):
        assert r.abs().max() > 0
        assert torch.equal(p.grad, r)


def _weight_sum(net: torch.nn.Module) -> dict[str, float]:
    return {"score": float(sum(p.detach().sum() for p in net.parameters()))}


def test_a_validation_sees_the_net_as_it_was_when_asked_for() -> None:
    net = torch.nn.Linear(3, 1)
    before = _weight_sum(net)["score"]
    state = {k: v.clone() for k, v in net.state_dict().items()}
    with ValidationQueue(_weight_sum, 0.0) as queue:
        queue.submit(net, "warmup", 2, 0.5)
        with torch.no_grad():  # the training goes on while the validation may be running
            for p in net.parameters():
                p.add_(1.0)
        got = queue.collect(wait=True)
    assert got == {"score": before} and queue.latest == got
    assert queue.best_state is not None
    for k, v in queue.best_state.items():
        assert torch.equal(v, state[k]), k
    (row,) = queue.history
    assert (row["phase_rollout"], row["epoch"], row["loss"], row["score"]) == (0.0, 2, 0.5, before)


def test_validations_are_taken_in_order_and_the_earliest_best_is_kept() -> None:
    scores = iter([3.0, 1.0, 2.0, 1.0, math.inf])
    nets = [torch.nn.Linear(1, 1) for _ in range(5)]
    with ValidationQueue(lambda n: {"score": next(scores)}, 0.0) as queue:
        for epoch, net in enumerate(nets):
            queue.submit(net, "rollout", epoch, float(epoch))
        queue.collect(wait=True)
    assert [r["epoch"] for r in queue.history] == [0, 1, 2, 3, 4]
    assert [r["score"] for r in queue.history] == [3.0, 1.0, 2.0, 1.0, math.inf]
    assert queue.best_score == 1.0 and queue.since_best == 3
    assert queue.best_state is not None
    assert torch.equal(queue.best_state["weight"], nets[1].weight.detach())
    assert queue.latest == {"score": math.inf}
    assert queue.collect(wait=True) is None  # nothing left to take


def test_a_failed_validation_raises_where_it_is_taken() -> None:
    def broken(net: torch.nn.Module) -> dict[str, float]:
        raise ValueError("diverged")

    with ValidationQueue(broken, 0.0) as queue:
        queue.submit(torch.nn.Linear(1, 1), "init", 0, math.nan)
        with pytest.raises(ValueError, match="diverged"):
            queue.collect(wait=True)
