"""``necrotherm simulate``: run the FEM plant on a protocol, write T, CEM and sensed CEM."""

from __future__ import annotations

import argparse

HELP = "simulate the FEM plant on a protocol; write t_s,u_C,T_C,CEM_min,y_CEM_min as CSV"

_REPORT_TIMES_S = (0, 25, 50, 75, 100, 125, 150, 200, 300, 400, 500)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    from studies.commands._common import (
        add_plant_arguments,
        count,
        dose_error,
        fraction,
        nonnegative,
        positive,
        relative_error,
        seed,
    )
    from studies.commands._common import finite as finite_number

    parser.add_argument(
        "--protocol",
        default="step-off:100",
        help="input protocol, e.g. step-off:100, constant:55, pulses:40,40,3, "
        "ramp:37,70,150 (default step-off:100)",
    )
    parser.add_argument(
        "--steps",
        type=count(1, 1_000_000),
        default=500,
        help="number of 1 s steps (default 500)",
    )
    parser.add_argument(
        "--depth-mm", type=positive, default=5.0, help="target depth in mm (default 5)"
    )
    parser.add_argument(
        "--alpha-error",
        type=relative_error,
        default=0.0,
        metavar="D",
        help="relative diffusivity error of the plant, > -1, e.g. 0.2",
    )
    parser.add_argument(
        "--r-error",
        type=dose_error,
        default=0.0,
        metavar="D",
        help="relative error of R_high in the plant's CEM43, in (-1, 1), e.g. -0.2",
    )
    parser.add_argument(
        "--random",
        type=nonnegative,
        default=0.0,
        metavar="R",
        help="sensor random error half-width, e.g. 0.2 for +-20%% (below 1 + shift, so that "
        "sensed doses stay positive)",
    )
    parser.add_argument(
        "--shift", type=finite_number, default=0.0, help="sensor constant relative shift"
    )
    parser.add_argument(
        "--noise",
        choices=("uniform", "gaussian"),
        default="uniform",
        help="distribution of the sensor's random error",
    )
    parser.add_argument(
        "--dropout",
        type=fraction,
        default=0.0,
        metavar="P",
        help="probability of a missing measurement, in [0, 1)",
    )
    parser.add_argument("--seed", type=seed, default=0, help="seed of the sensor noise (>= 0)")
    parser.add_argument(
        "--body-temperature",
        type=finite_number,
        default=37.0,
        metavar="C",
        help="the body's temperature at rest, in [30, 42] C (default 37: the blood's)",
    )
    add_plant_arguments(parser)
    parser.add_argument(
        "--out", required=True, help="output CSV file ('-': standard output, summary on stderr)"
    )


def run(args: argparse.Namespace) -> int:
    """Simulate and write the CSV; prints a short table."""
    import sys

    import numpy as np

    from plant import CemSensor, parse_protocol, simulate_at_depth
    from plant.io import write_csv_columns
    from plant.output_paths import check_output
    from plant.protocols import validate_inputs
    from plant.validation import check_body_temperature
    from studies.commands._common import check_sensor_options, plant_from_args

    check_sensor_options(args.random, args.shift, args.noise)
    body_C = check_body_temperature("--body-temperature", args.body_temperature)
    plant = plant_from_args(args, d_alpha=args.alpha_error, d_R=args.r_error)
    sensor = CemSensor(
        random_halfwidth=args.random, shift=args.shift, noise=args.noise, dropout_prob=args.dropout
    )
    u_rows = validate_inputs(
        parse_protocol(args.protocol).values(args.steps + 1, plant.scheme.dt_s)
    )
    out = check_output(args.out, allow_stdout=True, make_parents=True)
    offset_C = body_C - plant.tissue.T_blood_C
    T, cem = simulate_at_depth(u_rows[:-1], args.depth_mm / 1000.0, plant, body_offset_C=offset_C)
    y = sensor.sample(cem, np.random.default_rng(args.seed))
    t = np.arange(args.steps + 1) * plant.scheme.dt_s
    write_csv_columns(out, {"t_s": t, "u_C": u_rows, "T_C": T, "CEM_min": cem, "y_CEM_min": y})

    # With the CSV on standard output, the human summary goes to stderr.
    report = sys.stderr if out.mode == "stdout" else sys.stdout
    print(
        f"{args.protocol} at {args.depth_mm:g} mm ({plant.domain.dim}D FEM, "
        f"{plant.domain.n_nodes} nodes, dt {plant.scheme.dt_s:g} s)",
        file=report,
    )
    print(f"{'t_s':>6} {'u_C':>6} {'T_C':>8} {'CEM_min':>10} {'y_CEM_min':>10}", file=report)
    for ts in _REPORT_TIMES_S:
        k = round(ts / plant.scheme.dt_s)
        if k <= args.steps:
            print(
                f"{t[k]:6.0f} {u_rows[k]:6.1f} {T[k]:8.3f} {cem[k]:10.4g} {y[k]:10.4g}",
                file=report,
            )
    k_peak = int(np.argmax(T))
    print(
        f"peak T {T[k_peak]:.3f} C at {t[k_peak]:.0f} s; final CEM {cem[-1]:.4g} min", file=report
    )
    print(f"wrote {'standard output' if out.mode == 'stdout' else out.path}", file=report)
    return 0
