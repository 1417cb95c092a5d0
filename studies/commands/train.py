"""``necrotherm train``: train an NSS model on a dataset and write a checkpoint."""

from __future__ import annotations

import argparse
import shlex
import sys

HELP = "train the neural state-space model on a dataset (.npz) and write a .safetensors checkpoint"

#: Training presets: ``default`` (fast, minutes), ``paper`` (the paper's Adam
#: restart schedule: 200 epochs, then 65 rounds of 100), ``fast`` (smoke tests).
PRESETS: dict[str, dict[str, object]] = {
    "default": {},
    "paper": {"warmup_epochs": 0, "restarts": (200, *([100] * 65)), "eval_every": 10},
    "fast": {"warmup_epochs": 1, "epochs": 2, "eval_every": 1},
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    from studies.commands._common import count, positive, seed

    parser.add_argument(
        "--data",
        required=True,
        action="append",
        metavar="DATA.npz",
        help="dataset from `necrotherm dataset` (repeat to concatenate)",
    )
    parser.add_argument(
        "--out",
        required=True,
        metavar="MODEL.safetensors",
        help="checkpoint to write (MODEL.json is written beside it)",
    )
    parser.add_argument(
        "--preset",
        choices=tuple(PRESETS),
        default="default",
        help="training schedule (default: default)",
    )
    parser.add_argument("--seed", type=seed, default=0, help="training seed (default 0)")
    parser.add_argument(
        "--epochs", type=count(0, 1_000_000), help="full-episode rollout epochs (override)"
    )
    parser.add_argument(
        "--warmup-epochs", type=count(0, 1_000_000), help="truncated-rollout epochs (override)"
    )
    parser.add_argument("--latent", type=count(0, 64), default=3, help="latent states (default 3)")
    parser.add_argument("--hidden", default="32,64,32", help="hidden widths (default 32,64,32)")
    parser.add_argument("--max-minutes", type=positive, help="stop training after this long")
    parser.add_argument(
        "--parameter-std",
        type=positive,
        help="random walk per step of the parameter states, for data with per-episode "
        "parameters (`dataset --kind parametric`; default 1e-4)",
    )
    parser.add_argument(
        "--threads", type=count(1, 1024), default=1, help="torch threads (default 1)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Train and save."""
    from dataclasses import replace
    from pathlib import Path

    import torch
    from tqdm import tqdm

    from nss.architecture import NSSArchitecture
    from nss.checkpoint import CheckpointError, NSSCheckpoint, metadata_path, save
    from nss.training import EpochInfo, TrainingConfig, Trajectories, train
    from plant.dataset import load_dataset
    from plant.errors import ConfigError
    from plant.output_paths import check_output

    out = Path(args.out)
    if out.suffix != ".safetensors":
        raise CheckpointError(f"--out must end in .safetensors, got {out.name}")
    try:
        hidden = tuple(int(h) for h in args.hidden.split(","))
    except ValueError:
        raise ConfigError(
            f"--hidden must be comma-separated integers, got {args.hidden!r}"
        ) from None
    cfg = replace(TrainingConfig(seed=args.seed), **PRESETS[args.preset])  # type: ignore[arg-type]
    if args.epochs is not None:
        cfg = replace(cfg, epochs=args.epochs, restarts=())
    if args.warmup_epochs is not None:
        cfg = replace(cfg, warmup_epochs=args.warmup_epochs)
    if args.max_minutes is not None:
        cfg = replace(cfg, max_seconds=args.max_minutes * 60.0)
    check_output(out, make_parents=True)
    check_output(metadata_path(out))
    datasets = [load_dataset(p) for p in args.data]
    # Datasets of one episode length are concatenated; each length is a group of its own.
    by_length: dict[int, list] = {}
    for d in datasets:
        by_length.setdefault(d.n_steps, []).append(d)
    groups = [Trajectories.from_dataset(*ds) for ds in by_length.values()]
    data = groups[0] if len(groups) == 1 else groups
    if len({g.param_names for g in groups}) > 1:
        raise ConfigError(
            "the datasets differ in their per-episode parameters: "
            f"{sorted({g.param_names for g in groups})}"
        )
    param_names = groups[0].param_names
    # Data under per-episode parameters make a model with those parameter states.
    if args.parameter_std is not None and not param_names:
        raise ConfigError("--parameter-std is for data with per-episode parameters")
    arch = NSSArchitecture(
        hidden=hidden,
        n_latent=args.latent,
        dose_input=args.latent == 0,
        parameters=param_names,
    )

    torch.set_num_threads(args.threads)
    bar = (
        None
        if args.quiet
        else tqdm(
            total=cfg.warmup_epochs + cfg.total_epochs,
            unit="epoch",
            file=sys.stderr,
            dynamic_ncols=True,
        )
    )

    def on_epoch(info: EpochInfo) -> None:
        if bar is None:
            return
        post = {"phase": info.phase, "loss": f"{info.loss:.3g}"}
        if info.val:
            post["val_T"] = f"{info.val['max_abs_T_err_C']:.3f}C"
        bar.set_postfix(post)
        bar.update(1)

    try:
        result = train(data, arch, cfg, on_epoch=on_epoch)
    finally:
        if bar is not None:
            bar.close()
    if args.parameter_std is not None:
        result = replace(result, noise=replace(result.noise, parameter_std=args.parameter_std))
    command = "necrotherm train " + " ".join(shlex.quote(a) for a in _argv_of(args))
    ckpt = NSSCheckpoint.from_training(
        result,
        {
            "train_command": command,
            "depth_m": float(datasets[0].depth_m),
            "n_episodes": sum(g.n_episodes for g in groups),
        },
    )
    save(out, ckpt)
    m = result.metrics
    print(
        f"trained in {result.wall_time_s:.1f} s: validation max |T err| "
        f"{m['val_max_abs_T_err_C']:.3f} C, max |CEM err| {m['val_max_abs_cem_err_min']:.3g} min "
        f"(log(CEM + 1 min) within {m['val_max_abs_logcem_err']:.3f}); wrote {out}"
    )
    return 0


def _argv_of(args: argparse.Namespace) -> list[str]:
    """The options that define the model, for the reproduction command."""
    argv: list[str] = []
    for p in args.data:
        argv += ["--data", p]
    argv += ["--out", args.out, "--preset", args.preset, "--seed", str(args.seed)]
    if args.latent != 3:
        argv += ["--latent", str(args.latent)]
    if args.hidden != "32,64,32":
        argv += ["--hidden", args.hidden]
    for name in ("epochs", "warmup_epochs", "max_minutes", "parameter_std"):
        v = getattr(args, name)
        if v is not None:
            argv += [f"--{name.replace('_', '-')}", str(v)]
    return argv
