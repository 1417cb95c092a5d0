"""``necrotherm dataset``: build a learning dataset (.npz) from the FEM plant."""

from __future__ import annotations

import argparse

HELP = "build the paper's 500-episode dataset (or an extended, parametric or regulated one), .npz"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    from studies.commands._common import add_plant_arguments, count, fraction, positive, seed

    parser.add_argument(
        "--kind",
        choices=("paper", "extended", "both", "parametric", "regulated", "parametric-regulated"),
        default="paper",
        help="paper: 70 C switched off at k_drop = 1..500; extended: random "
        "levels, ramps, pulses in [37, 70] C; both: concatenated; parametric: both, "
        "each episode under its own diffusivity and R_high errors (d_alpha, d_R); "
        "regulated: long treatments under a safety governor holding the target at "
        "42-50 C (use --steps 1500); parametric-regulated: regulated, each episode under "
        "its own d_alpha and d_R",
    )
    parser.add_argument(
        "--episodes",
        type=count(1, 1_000_000),
        default=500,
        help="episodes of the extended or regulated dataset, or of the parametric one's "
        "extended part (default 500)",
    )
    parser.add_argument(
        "--steps", type=count(1, 1_000_000), default=500, help="steps per episode (default 500)"
    )
    parser.add_argument(
        "--seed", type=seed, default=0, help="seed of the extended or regulated dataset"
    )
    parser.add_argument("--depth-mm", type=positive, default=5.0, help="target depth in mm")
    parser.add_argument(
        "--halfwidth",
        type=fraction,
        default=0.35,
        help="parametric kinds: d_alpha and d_R within +-halfwidth (default 0.35)",
    )
    parser.add_argument(
        "--alpha-values",
        type=count(1, 1000),
        default=11,
        help="parametric kinds: evenly spaced d_alpha values, one FEM solve each (default 11)",
    )
    parser.add_argument(
        "--method",
        choices=("superposition", "direct"),
        default="superposition",
        help="build episodes from step responses (exact, fast) or simulate each",
    )
    add_plant_arguments(parser)
    parser.add_argument("--out", required=True, help="output .npz file")


def run(args: argparse.Namespace) -> int:
    """Build and save the dataset."""
    import time

    from plant import make_extended_dataset, make_paper_dataset, save_dataset
    from plant.dataset import make_parametric_dataset, make_regulated_dataset
    from plant.errors import ConfigError
    from plant.output_paths import check_output
    from studies.commands._common import plant_from_args

    plant = plant_from_args(args)
    out = check_output(args.out, make_parents=True)
    start = time.perf_counter()
    common = {"steps": args.steps, "depth_m": args.depth_mm / 1000.0, "method": args.method}
    parts = []
    if args.kind in ("paper", "both"):
        parts.append(make_paper_dataset(plant, **common))
    if args.kind in ("extended", "both"):
        parts.append(
            make_extended_dataset(plant, n_episodes=args.episodes, seed=args.seed, **common)
        )
    if args.kind == "parametric":
        parts.append(
            make_parametric_dataset(
                plant,
                n_extended=args.episodes,
                seed=args.seed,
                halfwidth=args.halfwidth,
                n_alpha=args.alpha_values,
                **common,
            )
        )
    if args.kind in ("regulated", "parametric-regulated"):
        errors = (
            {"halfwidth": args.halfwidth, "n_alpha": args.alpha_values}
            if args.kind == "parametric-regulated"
            else {}
        )
        parts.append(
            make_regulated_dataset(
                plant, n_episodes=args.episodes, seed=args.seed, **errors, **common
            )
        )
    if not parts:  # argparse lets `--kind=--` through with no value
        raise ConfigError(
            "--kind must be paper, extended, both, parametric, regulated or "
            f"parametric-regulated, got {args.kind!r}"
        )
    ds = parts[0] if len(parts) == 1 else parts[0].concat(parts[1], name="paper+extended")
    save_dataset(out.path, ds)
    elapsed = time.perf_counter() - start
    print(
        f"{ds.name}: {ds.n_episodes} episodes x {ds.n_steps} steps at {ds.depth_m * 1000:g} mm "
        f"({plant.domain.n_nodes}-node {plant.domain.dim}D FEM, {args.method}) in {elapsed:.2f} s"
    )
    print(f"T range [{ds.T_C.min():.2f}, {ds.T_C.max():.2f}] C, CEM max {ds.cem_min.max():.4g} min")
    print(f"content hash {ds.content_hash[:16]}; wrote {out.path}")
    return 0
