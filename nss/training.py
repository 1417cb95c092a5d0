"""Training the NSS from trajectories: truncated rollouts, then full episodes.

Library code never prints: progress goes to the ``on_epoch`` callback.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from nss.architecture import NSSArchitecture
from nss.initialization import init_from_linear
from nss.layout import D_ALPHA, PARAMETER_STATES, check_parameters
from nss.model import NSSNet
from nss.noise import ProcessNoise, estimate_process_noise
from nss.normalization import Normalizer
from nss.validation_queue import ValidationQueue
from nss.windows import chunk_bounds
from plant.errors import ConfigError, DataError

__all__ = [
    "EpochInfo",
    "TrainResult",
    "TrainingConfig",
    "Trajectories",
    "evaluate",
    "start_parameters",
    "train",
]


@dataclass(frozen=True, slots=True)
class Trajectories:
    """Training data: ``u_C (E, K)``, ``T_C (E, K+1)``, ``cem_min (E, K+1)``, step ``dt_s``.

    ``params (E, p)`` are the values of the parameter states ``param_names`` (from
    :data:`nss.layout.PARAMETER_STATES`) under which each episode was simulated,
    constant over it; none (``(E, 0)``) for nominal data.
    """

    u_C: NDArray[np.float64]
    T_C: NDArray[np.float64]
    cem_min: NDArray[np.float64]
    dt_s: float
    content_hash: str = ""
    params: NDArray[np.float64] | None = None
    param_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        u, T, c = (np.asarray(a, dtype=np.float64) for a in (self.u_C, self.T_C, self.cem_min))
        if u.ndim != 2 or T.shape != (u.shape[0], u.shape[1] + 1) or c.shape != T.shape:
            raise DataError(
                f"need u (E, K), T and CEM (E, K+1); got {u.shape}, {T.shape}, {c.shape}"
            )
        if u.shape[0] < 1 or u.shape[1] < 2:
            raise DataError(f"need at least 1 episode of 2 steps, got {u.shape}")
        if not (np.isfinite(u).all() and np.isfinite(T).all() and np.isfinite(c).all()):
            raise DataError("training data contain NaN or inf")
        if (np.diff(c, axis=1) < 0).any() or (c < 0).any():
            raise DataError("thermal dose must be non-negative and non-decreasing")
        if not self.dt_s > 0:
            raise DataError(f"dt_s must be > 0, got {self.dt_s}")
        for name, a in (("u_C", u), ("T_C", T), ("cem_min", c)):
            object.__setattr__(self, name, a)
        names = check_parameters(self.param_names)
        p = np.zeros((u.shape[0], 0)) if self.params is None else self.params
        p = np.asarray(p, dtype=np.float64)
        if p.shape != (u.shape[0], len(names)):
            raise DataError(
                f"need params (E, {len(names)}) for the parameters {list(names)}, got {p.shape}"
            )
        if not np.isfinite(p).all():
            raise DataError("parameter values contain NaN or inf")
        object.__setattr__(self, "params", p)
        object.__setattr__(self, "param_names", names)

    @property
    def n_episodes(self) -> int:
        """Number of episodes ``E``."""
        return self.u_C.shape[0]

    def parameter_columns(self, names: tuple[str, ...]) -> NDArray[np.float64]:
        """``(E, len(names))``: the values of the parameters ``names``, in that order.

        Raises
        ------
        DataError
            One of ``names`` is not among the data's parameters.
        """
        missing = [n for n in names if n not in self.param_names]
        if missing:
            raise DataError(
                f"the data have no parameter {missing[0]!r} (they have {list(self.param_names)})"
            )
        assert self.params is not None  # set by __post_init__
        return self.params[:, [self.param_names.index(n) for n in names]]

    @classmethod
    def from_dataset(cls, *datasets: Any) -> Trajectories:
        """Concatenate ``plant.dataset.Dataset`` records (same ``dt_s``, length and
        per-episode parameters, if any)."""
        if not datasets:
            raise DataError("no dataset given")
        dts = {float(d.dt_s) for d in datasets}
        ks = {np.shape(d.u_C)[1] for d in datasets}
        if len(dts) != 1 or len(ks) != 1:
            raise DataError(f"datasets differ in dt_s {sorted(dts)} or length {sorted(ks)}")
        keys = {tuple(sorted(getattr(d, "parameters", {}))) for d in datasets}
        if len(keys) != 1:
            raise DataError(f"datasets differ in their per-episode parameters {sorted(keys)}")
        names = tuple(sorted(check_parameters(keys.pop()), key=PARAMETER_STATES.index))
        params = np.concatenate(
            [
                np.array([d.parameters[n] for n in names], dtype=np.float64)
                .reshape(len(names), np.shape(d.u_C)[0])
                .T
                for d in datasets
            ]
        )
        return cls(
            u_C=np.concatenate([d.u_C for d in datasets]),
            T_C=np.concatenate([d.T_C for d in datasets]),
            cem_min=np.concatenate([d.cem_min for d in datasets]),
            dt_s=dts.pop(),
            content_hash="+".join(str(d.content_hash) for d in datasets),
            params=params,
            param_names=names,
        )

    def subset(self, idx: NDArray[np.int64]) -> Trajectories:
        """Episodes ``idx``."""
        assert self.params is not None  # set by __post_init__
        return Trajectories(
            self.u_C[idx],
            self.T_C[idx],
            self.cem_min[idx],
            self.dt_s,
            params=self.params[idx],
            param_names=self.param_names,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class TrainingConfig:
    """How to train; every field is recorded in the checkpoint.

    Start (``linear_init``): the linear bypass is set from a linear model
    identified from the data (:mod:`nss.initialization`; for a model with the
    state ``d_alpha``, from the episodes nearest the nominal diffusivity). Then two
    phases.
    *Warm-up*: truncated back-propagation through time over
    mini-batches of episodes, chunks of ``chunk_steps`` steps, the state carried
    (detached) between chunks, one Adam step per chunk. *Rollout*: full-episode
    simulation loss over all training episodes, one Adam step per epoch, cosine
    learning-rate decay (or, with ``restarts``, the paper's schedule: Adam
    re-initialised at the start of each round of that many epochs).

    Early stopping keeps the model with the best validation score (largest
    open-loop ``|T error|`` plus largest log-dose error) among the models whose
    perturbed-start rollouts stay bounded.
    """

    seed: int = 0
    val_fraction: float = 0.1
    warmup_epochs: int = 4
    chunk_steps: int = 50
    batch_episodes: int = 64
    warmup_lr: float = 3e-4
    epochs: int = 30
    lr: float = 1e-4
    lr_final: float = 1e-5
    restarts: tuple[int, ...] = ()
    weight_T: float = 1.0
    weight_logcem: float = 0.05
    weight_rate: float = 0.05
    cem_loss_eps_min: float = 0.1
    grad_clip: float = 1.0
    eval_every: int = 2
    patience: int = 0
    perturb_T_C: float = 0.5
    perturb_cem_factor: float = 2.0
    max_growth: float = 1.0
    max_seconds: float = math.inf
    linear_init: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "restarts", tuple(int(r) for r in self.restarts))
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("warmup_epochs", "epochs", "patience"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("chunk_steps", "batch_episodes", "eval_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if any(r < 1 for r in self.restarts):
            raise ConfigError(f"restart rounds must be >= 1 epoch, got {self.restarts}")
        for name in ("warmup_lr", "lr", "lr_final", "cem_loss_eps_min", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.max_seconds > 0:
            raise ConfigError(f"max_seconds must be > 0, got {self.max_seconds}")

    @property
    def total_epochs(self) -> int:
        """Rollout-phase epochs (``sum(restarts)`` when a restart schedule is set)."""
        return sum(self.restarts) if self.restarts else self.epochs

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record (``inf`` as ``None``)."""
        d = asdict(self)
        d["restarts"] = list(self.restarts)
        if math.isinf(self.max_seconds):
            d["max_seconds"] = None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainingConfig:
        """Rebuild from :meth:`to_dict`; unknown keys are rejected."""
        names = set(cls.__dataclass_fields__)
        if set(d) - names:
            raise ConfigError(f"unknown training keys: {sorted(set(d) - names)}")
        d = dict(d)
        if d.get("max_seconds", 0) is None:
            d["max_seconds"] = math.inf
        if "restarts" in d:
            d["restarts"] = tuple(d["restarts"])
        return cls(**d)


@dataclass(frozen=True, slots=True)
class EpochInfo:
    """Progress record passed to ``on_epoch`` after every epoch.

    ``val`` holds the figures of the latest validation that finished since the last
    record (validations run beside the epochs after them), or None; ``best_score`` is
    the best score of those finished so far.
    """

    phase: str
    epoch: int
    n_epochs: int
    loss: float
    elapsed_s: float
    val: dict[str, float] | None = None
    best_score: float = math.inf


@dataclass(frozen=True, slots=True)
class TrainResult:
    """Outcome of :func:`train`: the selected net and what the checkpoint records."""

    net: NSSNet
    config: TrainingConfig
    metrics: dict[str, float]
    noise: ProcessNoise
    train_idx: NDArray[np.int64]
    val_idx: NDArray[np.int64]
    history: list[dict[str, float]] = field(default_factory=list)
    wall_time_s: float = 0.0
    dataset_hash: str = ""


def _split(n: int, fraction: float, gen: torch.Generator) -> tuple[NDArray, NDArray]:
    perm = torch.randperm(n, generator=gen).numpy()
    n_val = max(1, round(n * fraction))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _loss(
    net: NSSNet,
    cfg: TrainingConfig,
    states: torch.Tensor,
    lograte: torch.Tensor,
    T_true: torch.Tensor,
    c_true: torch.Tensor,
    r_true: torch.Tensor,
) -> torch.Tensor:
    nm, st = net.norm, net.arch.slices
    eps = cfg.cem_loss_eps_min
    l_T = (((states[:, :, st.T] - T_true) / nm.T_std_C) ** 2).mean()
    l_c = ((torch.log(states[:, :, st.CEM] + eps) - torch.log(c_true + eps)) ** 2).mean()
    l_r = ((lograte - r_true) ** 2).mean()
    return cfg.weight_T * l_T + cfg.weight_logcem * l_c + cfg.weight_rate * l_r


def start_parameters(net: NSSNet, data: Trajectories) -> torch.Tensor:
    """``(E, p)``: the parameter states of ``net`` for each episode of ``data``."""
    dtype = net.mlp[0].weight.dtype
    return torch.as_tensor(data.parameter_columns(net.arch.parameters), dtype=dtype)


def _nearest_nominal(data: Trajectories) -> Trajectories:
    """The episodes with the smallest ``|d_alpha|``: the linear start is the nominal model
    (the diffusivity's effect is the time scale, or the MLP's to learn)."""
    a = np.abs(data.parameter_columns((D_ALPHA,))[:, 0])
    return data.subset(np.flatnonzero(a == a.min()))


def _unit_lograte(data: Trajectories, nm: Normalizer) -> NDArray[np.float64]:
    rate = np.maximum(np.diff(data.cem_min, axis=1), 1e-300) / (data.dt_s / 60.0)
    return (np.log(rate) - nm.lograte_mean) / nm.lograte_std


def evaluate(
    net: NSSNet,
    data: Trajectories | Sequence[Trajectories],
    cfg: TrainingConfig | None = None,
) -> dict[str, float]:
    """Open-loop accuracy and perturbed-start robustness on ``data``.

    ``data`` may be groups of episodes of different lengths: the largest errors and
    growths are those over all groups, the rms error is over all their steps.

    Returns
    -------
    dict
        ``max_abs_T_err_C``, ``rms_T_err_C``, ``max_abs_cem_err_min``,
        ``max_abs_logcem_err`` (log of ``CEM + 1 min``), ``perturb_T_growth``
        (largest ``|T deviation|`` after a perturbation of the start of a rollout
        from a mid-episode state, over the perturbation size), ``perturb_T_final``
        (the deviation at the end of the episode over the perturbation size), and
        ``score`` (the selection score; ``inf`` when the model diverges).
    """
    cfg = cfg or TrainingConfig()
    parts = [_evaluate_group(net, g, cfg) for g in _as_groups(data)]
    n = sum(p["n_values"] for p in parts)
    out = {
        k: max(p[k] for p in parts)
        for k in (
            "max_abs_T_err_C",
            "max_abs_cem_err_min",
            "max_abs_logcem_err",
            "perturb_T_growth",
            "perturb_T_final",
        )
    }
    out["rms_T_err_C"] = math.sqrt(sum(p["sq_T_err"] for p in parts) / n)
    finite = all(math.isfinite(v) for v in out.values())
    grow, final = out["perturb_T_growth"], out["perturb_T_final"]
    robust = finite and grow <= 1.0 + cfg.max_growth and final <= 1.0
    out["score"] = out["max_abs_T_err_C"] + out["max_abs_logcem_err"] if robust else math.inf
    return {k: out[k] for k in _METRICS}


#: The keys of :func:`evaluate`'s record, in its order.
_METRICS = (
    "max_abs_T_err_C",
    "rms_T_err_C",
    "max_abs_cem_err_min",
    "max_abs_logcem_err",
    "perturb_T_growth",
    "perturb_T_final",
    "score",
)


@torch.no_grad()
def _evaluate_group(net: NSSNet, data: Trajectories, cfg: TrainingConfig) -> dict[str, float]:
    """:func:`evaluate`'s figures on one group, with the sum of squared T errors."""
    dtype = net.mlp[0].weight.dtype
    u = torch.as_tensor(data.u_C, dtype=dtype)
    E, K = u.shape
    x_rest = net.rest_state(E)
    x_rest[:, net.arch.slices.parameters] = start_parameters(net, data)
    states, _ = net.rollout(x_rest, u)
    s = states.double().numpy()
    iT, iC = net.arch.slices.T, net.arch.slices.CEM
    T_err = np.abs(s[:, :, iT] - data.T_C)
    c_err = np.abs(s[:, :, iC] - data.cem_min)
    logc_err = np.abs(np.log1p(s[:, :, iC]) - np.log1p(data.cem_min))
    # Perturbed starts from a quarter of the way in: T +- dT, CEM x/ factor. The four
    # perturbations are one rollout of 4 E episodes: each step's cost is mostly torch's
    # per-operation overhead, and every row comes out as it does alone (bit for bit).
    k0 = K // 4
    x0 = states[:, k0]
    d_T, fac = cfg.perturb_T_C, cfg.perturb_cem_factor
    starts = []
    for sT, sc in ((d_T, fac), (-d_T, 1.0 / fac), (d_T, 1.0 / fac), (-d_T, fac)):
        xp = x0.clone()
        xp[:, iT] += sT
        xp[:, iC] *= sc
        starts.append(xp)
    sp, _ = net.rollout(torch.cat(starts), u[:, k0:].repeat(len(starts), 1))
    dev = (sp[:, :, iT] - states[:, k0:, iT].repeat(len(starts), 1)).abs().double().numpy() / d_T
    if np.isfinite(dev).all():
        grow, final = float(dev.max()), float(dev[:, -1].max())
    else:
        grow = final = math.inf
    return {
        "max_abs_T_err_C": float(T_err.max()),
        "sq_T_err": float((T_err**2).sum()),
        "n_values": T_err.size,
        "max_abs_cem_err_min": float(c_err.max()),
        "max_abs_logcem_err": float(logc_err.max()),
        "perturb_T_growth": grow,
        "perturb_T_final": final,
    }


def _as_groups(data: Trajectories | Sequence[Trajectories]) -> list[Trajectories]:
    """``data`` as a non-empty list of groups with one step and one set of parameters."""
    groups = [data] if isinstance(data, Trajectories) else list(data)
    if not groups or not all(isinstance(g, Trajectories) for g in groups):
        raise DataError("need Trajectories or a non-empty sequence of them")
    if len({g.dt_s for g in groups}) != 1:
        raise DataError(f"groups differ in dt_s: {sorted({g.dt_s for g in groups})}")
    if len({g.param_names for g in groups}) != 1:
        raise DataError(
            f"groups differ in their parameters: {sorted({g.param_names for g in groups})}"
        )
    return groups


@dataclass(frozen=True, slots=True)
class _Group:
    """One group of training episodes as float32 tensors, with its share of the steps."""

    u: torch.Tensor
    T: torch.Tensor
    c: torch.Tensor
    p: torch.Tensor
    r: torch.Tensor
    weight: float

    @classmethod
    def of(cls, net: NSSNet, data: Trajectories, weight: float) -> _Group:
        f32 = torch.float32
        return cls(
            u=torch.as_tensor(data.u_C, dtype=f32),
            T=torch.as_tensor(data.T_C, dtype=f32),
            c=torch.as_tensor(data.cem_min, dtype=f32),
            p=start_parameters(net, data),
            r=torch.as_tensor(_unit_lograte(data, net.norm), dtype=f32),
            weight=weight,
        )

    def start(self, net: NSSNet, ib: torch.Tensor | slice, T0: float) -> torch.Tensor:
        """The states at the episodes' first step (latents at rest)."""
        st = net.arch.slices
        T = self.T[ib, 0]
        x = net.rest_state(T.shape[0], T0)
        x[:, st.T] = T
        x[:, st.CEM] = self.c[ib, 0]
        x[:, st.parameters] = self.p[ib]
        return x


def train(
    data: Trajectories | Sequence[Trajectories],
    arch: NSSArchitecture | None = None,
    config: TrainingConfig | None = None,
    on_epoch: Callable[[EpochInfo], None] | None = None,
) -> TrainResult:
    """Train an :class:`NSSNet` on ``data``.

    Parameters
    ----------
    data
        Episodes starting at rest (``T_C[:, 0]`` the rest temperature, zero dose);
        each under its own parameter values when the architecture has parameter
        states (``data.param_names`` must be ``arch.parameters``, in any order).
        Or groups of episodes of different lengths (the paper's 500 s step-offs
        beside 1500 s regulated treatments, say): each group is split into
        training and validation episodes on its own, every loss is the mean over
        all the groups' steps, and the linear start is identified from the group
        of the longest episodes (the slowest modes need the longest records).
    arch
        Architecture; default :class:`NSSArchitecture()`.
    config
        Training configuration; default :class:`TrainingConfig()`.
    on_epoch
        Called with an :class:`EpochInfo` after every epoch (progress bars).

    Returns
    -------
    TrainResult
        The best validated model, its validation metrics and process noise.
        ``train_idx`` and ``val_idx`` count the episodes of all groups in order.

    Notes
    -----
    Deterministic for ``config.seed``: weights, split and batches come from a
    private ``torch.Generator``; the global torch RNG is not used. Torch's thread
    count is left to the caller (``torch.set_num_threads``). Beside it, the
    validations run in a thread of their own, and in the rollout phase each group's
    rollout and gradient in one of its own (with two groups, two cores make an epoch
    about twice as fast; the results are the same, bit for bit, on any number).
    """
    arch = arch or NSSArchitecture()
    cfg = config or TrainingConfig()
    t_start = time.perf_counter()
    groups = _as_groups(data)
    if min(g.n_episodes for g in groups) < 2:
        raise DataError(
            f"need at least 2 episodes per group (train and validation), got "
            f"{[g.n_episodes for g in groups]}"
        )
    names = groups[0].param_names
    if set(arch.parameters) != set(names):
        raise DataError(
            f"the model's parameter states {list(arch.parameters)} are not those of the data "
            f"{list(names)}"
        )
    dt_s = groups[0].dt_s
    gen = torch.Generator().manual_seed(cfg.seed)
    splits = [_split(g.n_episodes, cfg.val_fraction, gen) for g in groups]
    offsets = np.cumsum([0] + [g.n_episodes for g in groups])
    train_idx = np.concatenate([o + t for o, (t, _) in zip(offsets, splits, strict=False)])
    val_idx = np.concatenate([o + v for o, (_, v) in zip(offsets, splits, strict=False)])
    tr = [g.subset(t) for g, (t, _) in zip(groups, splits, strict=True)]
    va = [g.subset(v) for g, (_, v) in zip(groups, splits, strict=True)]
    nm = Normalizer.from_data(
        [g.T_C for g in tr], [g.cem_min for g in tr], [g.u_C for g in tr], dt_s
    )
    net = NSSNet(arch, nm, dt_s, generator=gen)
    init_metrics: dict[str, float] = {}
    if cfg.linear_init and arch.linear_bypass:
        longest = max(tr, key=lambda g: g.u_C.shape[1])
        lin = _nearest_nominal(longest) if arch.alpha_feature else longest
        init_metrics = init_from_linear(net, lin.T_C, lin.cem_min, lin.u_C, float(lin.T_C[0, 0]))
    n_steps = sum(g.u_C.size for g in tr)
    tg = [_Group.of(net, g, g.u_C.size / n_steps) for g in tr]
    T0 = float(np.median(np.concatenate([g.T_C[:, 0] for g in tr])))

    with (
        ValidationQueue(lambda n: evaluate(n, va, cfg), t_start) as queue,
        ThreadPoolExecutor(len(tg), thread_name_prefix="nss-group") as group_pool,
    ):
        final = _optimise(net, cfg, tg, T0, gen, queue, group_pool, t_start, on_epoch)
    noise = estimate_process_noise(net, va)
    metrics = {**init_metrics, **{f"val_{k}": v for k, v in final.items()}}
    return TrainResult(
        net=net,
        config=cfg,
        metrics=metrics,
        noise=noise,
        train_idx=train_idx,
        val_idx=val_idx,
        history=queue.history,
        wall_time_s=time.perf_counter() - t_start,
        dataset_hash="+".join(g.content_hash for g in groups if g.content_hash),
    )


def _optimise(
    net: NSSNet,
    cfg: TrainingConfig,
    tg: list[_Group],
    T0: float,
    gen: torch.Generator,
    queue: ValidationQueue,
    group_pool: ThreadPoolExecutor,
    t_start: float,
    on_epoch: Callable[[EpochInfo], None] | None,
) -> dict[str, float]:
    """:func:`train`'s two phases on ``net``; leaves it the best validated net and
    returns that net's validation figures.

    Validations run in ``queue``'s thread, beside the epochs that follow them (in line
    when ``cfg.patience`` needs each result before the next epoch).
    """
    validated = True  # whether the net as it is now has been sent for validation

    def validate(phase: str, epoch: int, loss: float) -> dict[str, float] | None:
        """Send the net for validation; the figures of the latest validation finished."""
        nonlocal validated
        queue.submit(net, phase, epoch, loss)
        validated = True
        return queue.collect(wait=bool(cfg.patience))

    def out_of_time() -> bool:
        return time.perf_counter() - t_start > cfg.max_seconds

    def report(phase: str, epoch: int, n: int, loss: float, val: dict | None) -> None:
        if on_epoch is not None:
            elapsed = time.perf_counter() - t_start
            on_epoch(EpochInfo(phase, epoch, n, loss, elapsed, val, queue.best_score))

    def batches() -> list[tuple[_Group, torch.Tensor]]:
        out = []
        for g in tg:
            perm = torch.randperm(g.u.shape[0], generator=gen)
            for b0 in range(0, len(perm), cfg.batch_episodes):
                out.append((g, perm[b0 : b0 + cfg.batch_episodes]))
        if len(tg) > 1:  # interleave the groups' batches
            out = [out[i] for i in torch.randperm(len(out), generator=gen)]
        return out

    validate("init", 0, math.nan)
    # Phase 1: truncated rollouts over mini-batches of episodes.
    opt = torch.optim.Adam(net.parameters(), lr=cfg.warmup_lr)
    for epoch in range(1, cfg.warmup_epochs + 1):
        total, count = 0.0, 0
        for g, ib in batches():
            x = g.start(net, ib, T0)
            for k0, k1 in chunk_bounds(g.u.shape[1], cfg.chunk_steps):
                states, lograte = net.rollout(x.detach(), g.u[ib, k0:k1])
                loss = _loss(
                    net,
                    cfg,
                    states[:, 1:],
                    lograte,
                    g.T[ib, k0 + 1 : k1 + 1],
                    g.c[ib, k0 + 1 : k1 + 1],
                    g.r[ib, k0:k1],
                )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                opt.step()
                validated = False
                x = states[:, -1]
                total += float(loss.detach())
                count += 1
        loss_mean = total / max(count, 1)
        if epoch % cfg.eval_every == 0:
            val = validate("warmup", epoch, loss_mean)
        else:
            val = queue.collect()
        report("warmup", epoch, cfg.warmup_epochs, loss_mean, val)
        if out_of_time():
            break

    # Phase 2: full-episode rollouts over all training episodes, one Adam step per epoch
    # (the gradient of the mean over all groups' steps).
    rounds = list(cfg.restarts) if cfg.restarts else [cfg.epochs]
    n_total = sum(rounds)
    starts = [g.start(net, slice(None), T0) for g in tg]
    epoch = 0
    stop = out_of_time()
    for n_round in rounds:
        if stop:
            break
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        for i in range(n_round):
            frac = i / max(n_round - 1, 1) if not cfg.restarts else 0.0
            lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))
            for pg in opt.param_groups:
                pg["lr"] = lr
            opt.zero_grad(set_to_none=True)
            loss_f = _full_episode_gradients(net, cfg, tg, starts, group_pool)
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
            validated = False
            epoch += 1
            if epoch % cfg.eval_every == 0:
                val = validate("rollout", epoch, loss_f)
            else:
                val = queue.collect()
            report("rollout", epoch, n_total, loss_f, val)
            if out_of_time() or (cfg.patience and queue.since_best >= cfg.patience):
                stop = True
                break

    if not validated:  # the net as it ended
        queue.submit(net, "final", epoch, math.nan)
    queue.collect(wait=True)
    if queue.best_state is None:  # no model stayed bounded: keep the last
        assert queue.latest is not None
        return queue.latest
    net.load_state_dict(queue.best_state)
    assert queue.best_figures is not None
    return queue.best_figures


def _full_episode_gradients(
    net: NSSNet,
    cfg: TrainingConfig,
    tg: list[_Group],
    starts: list[torch.Tensor],
    pool: ThreadPoolExecutor,
) -> float:
    """Set the parameters' ``grad`` to that of the loss over all groups' full episodes;
    returns the loss.

    Each group's rollout and backward pass run in a thread of their own: torch
    releases the GIL in its operations, and a step's cost is mostly their overhead.
    The gradients are summed in group order, as ``loss.backward()`` group after group
    accumulates them (bit for bit).
    """
    params = list(net.parameters())

    def one(g: _Group, x0: torch.Tensor) -> tuple[tuple[torch.Tensor | None, ...], float]:
        states, lograte = net.rollout(x0, g.u)
        loss = _loss(net, cfg, states[:, 1:], lograte, g.T[:, 1:], g.c[:, 1:], g.r)
        if len(tg) > 1:
            loss = g.weight * loss
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        return grads, float(loss.detach())

    results = list(pool.map(one, tg, starts))
    for i, p in enumerate(params):
        total = None
        for grads, _ in results:
            gi = grads[i]
            if gi is not None:
                total = gi if total is None else total + gi
        p.grad = total
    loss_f = 0.0
    for _, loss in results:
        loss_f += loss
    return loss_f
