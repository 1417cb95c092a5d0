"""``necrotherm estimate``: run a registered estimator over a recorded CSV.

Input columns ``t_s,u_C,y_CEM_min`` (an empty ``y`` is a missing sample); output
columns ``t_s,T_mean_C,T_std_C,CEM_mean_min,CEM_std_min``, one row per input row.
Row ``k``'s ``u_C`` is the surface temperature during ``t_k -> t_{k+1}``; row 0 is the
prior (``--prior-T``, ``--prior-T-std``, CEM 0 with ``--prior-CEM-std``), and row
``k + 1`` is ``step(u[k], y[k+1])``. ``y`` on row 0 is not used (the prior is given),
and ``u`` on the last row is not used.

A model with parameter states (its layout's ``parameters`` group: ``d_alpha``,
``d_R`` of a parametric model; ``sensor_shift`` with ``--estimate-shift``;
``body_offset_C``, the body temperature less 37 C, with ``--estimate-body-offset``) adds
``NAME_mean`` and ``NAME_std`` per parameter, with priors from ``--prior-*-halfwidth``
as in a study's ``[prior]`` table.
"""

from __future__ import annotations

import argparse

HELP = "estimate T and CEM from a CSV of t_s,u_C,y_CEM_min with a registered estimator"

INPUT_COLUMNS = ("t_s", "u_C", "y_CEM_min")
#: A prior mean of the target's temperature outside living tissue's range is a typo.
_PRIOR_T_RANGE_C = (30.0, 70.0)
OUTPUT_COLUMNS = ("t_s", "T_mean_C", "T_std_C", "CEM_mean_min", "CEM_std_min")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    from studies.commands._common import finite, nonnegative, positive, seed, std

    parser.add_argument("csv", help="input CSV with columns t_s,u_C,y_CEM_min")
    parser.add_argument(
        "--estimator", default="ekf", help="registered name (see `necrotherm estimators`)"
    )
    parser.add_argument(
        "--model",
        default="default",
        metavar="PATH_OR_NAME",
        help="dynamics: a checkpoint path or a shipped model name (default: the shipped model)",
    )
    parser.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="estimator setting, repeatable (e.g. --config n_particles=5000)",
    )
    parser.add_argument("--seed", type=seed, default=0, help="seed of stochastic estimators")
    parser.add_argument(
        "--random-halfwidth",
        type=nonnegative,
        default=0.2,
        metavar="R",
        help="assumed sensor random error half-width, e.g. 0.2 for +-20%% (default 0.2)",
    )
    parser.add_argument(
        "--noise",
        choices=("uniform", "gaussian"),
        default="uniform",
        help="assumed distribution of the sensor's random error",
    )
    parser.add_argument(
        "--prior-T", type=finite, default=37.0, metavar="C", help="prior mean of T (default 37)"
    )
    parser.add_argument(
        "--prior-T-std",
        type=std,
        default=0.5,
        metavar="C",
        help="prior std of T (default 0.5)",
    )
    parser.add_argument(
        "--prior-CEM-std",
        type=std,
        default=1e-3,
        metavar="MIN",
        help="prior std of CEM around 0 (default 1e-3)",
    )
    for name, default, what in (
        ("d-alpha", 0.3, "diffusivity error"),
        ("d-R", 0.3, "R_high error"),
        ("sensor-shift", 0.6, "sensor's relative shift"),
    ):
        parser.add_argument(
            f"--prior-{name}-halfwidth",
            type=std,
            default=default,
            metavar="H",
            help=f"a model's {what} state: uniform prior within +-H (default {default:g}; "
            "the Gaussian estimators take sd H/sqrt 3)",
        )
    parser.add_argument(
        "--prior-parameter-std",
        type=std,
        default=0.1,
        metavar="S",
        help="prior std of any other parameter state of the model (default 0.1)",
    )
    parser.add_argument(
        "--estimate-shift",
        action="store_true",
        help="make the sensor's relative shift a state sensor_shift, estimated with the rest",
    )
    parser.add_argument(
        "--shift-walk-std",
        type=std,
        default=1e-4,
        metavar="S",
        help="random walk of sensor_shift per step (default 1e-4)",
    )
    parser.add_argument(
        "--estimate-noise",
        action="store_true",
        help="learn the level of the sensor's random error from the readings (a scale of "
        "the variance --random-halfwidth implies; mm learns it by its members instead: "
        "--config 'noise_scales=[0.25,0.5,1,2,4]', see docs/design.md)",
    )
    parser.add_argument(
        "--noise-prior-readings",
        type=positive,
        default=10.0,
        metavar="N",
        help="weight of the assumed noise level, in readings, with --estimate-noise (default 10)",
    )
    parser.add_argument(
        "--estimate-body-offset",
        action="store_true",
        help="make the body temperature's offset from 37 C a state body_offset_C (prior: "
        "--prior-T less 37 +- --prior-T-std, the initial T being the body's)",
    )
    parser.add_argument(
        "--body-walk-std",
        type=std,
        default=1e-4,
        metavar="C",
        help="random walk of body_offset_C per step (C, default 1e-4)",
    )
    parser.add_argument(
        "--q-scale",
        type=positive,
        default=1.0,
        help="factor on the model's process noise (filter tuning; default 1)",
    )
    parser.add_argument(
        "--latent-std",
        type=std,
        default=0.01,
        help="process-noise std of the model's latent states (default 0.01; 0 keeps the "
        "model's own, which leaves filters unable to absorb modelling errors)",
    )
    parser.add_argument(
        "--latent-drive",
        choices=("constant", "heating"),
        default="constant",
        help="how that noise follows the input: at every step (default), or scaled by the "
        "device's heating drive (u - 37) / 33, none with the device off",
    )
    parser.add_argument(
        "--allow-raw-doses",
        action="store_true",
        help="pass negative or implausibly large measured doses to the estimator unchanged "
        "(by default they are an error naming the row)",
    )
    parser.add_argument(
        "--out", required=True, help="output CSV file ('-': standard output, summary on stderr)"
    )


def _parse_config(items: list[str]) -> dict[str, str]:
    from plant.errors import ConfigError

    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--config expects KEY=VALUE, got {item!r}")
        if key.strip() in out:
            raise ConfigError(f"--config {key.strip()} given twice")
        out[key.strip()] = value
    return out


def max_plausible_dose_min(duration_s: float) -> float:
    """Twice the CEM43 that 70 C (the device's maximum) delivers over ``duration_s``.

    No tissue under the probe is hotter than its surface, so a measured dose
    above what the hottest input gives over the whole record is a unit or
    transcription error; the factor 2 leaves room for a sensor's relative error.
    """
    from plant.dose import CemParameters, cem43_rate_per_min
    from plant.protocols import DEVICE_MAX_C

    return 2.0 * float(cem43_rate_per_min(DEVICE_MAX_C, CemParameters())) * duration_s / 60.0


def _check_doses(t, y, path: str) -> None:
    import numpy as np

    from plant.errors import DataError

    negative = np.flatnonzero(y < 0)
    if negative.size:
        k = int(negative[0])
        raise DataError(
            f"{path}:{k + 2}: y_CEM_min {y[k]:g} is negative (a dose is >= 0; "
            "--allow-raw-doses passes it through)"
        )
    limit = max_plausible_dose_min(float(t[-1] - t[0]))
    absurd = np.flatnonzero(y > limit)
    if absurd.size:
        k = int(absurd[0])
        raise DataError(
            f"{path}:{k + 2}: y_CEM_min {y[k]:g} exceeds {limit:.4g} min, twice what 70 C "
            "delivers over the whole record (--allow-raw-doses passes it through)"
        )


def _check_inputs(cols: dict, path: str, dt_s: float, *, allow_raw_doses: bool = False):
    import numpy as np

    from plant.errors import DataError
    from plant.protocols import validate_inputs

    t, u, y = (np.asarray(cols[c], dtype=float) for c in INPUT_COLUMNS)
    if len(t) < 2:
        raise DataError(f"{path}: need at least two rows")
    if not np.all(np.isfinite(t)):
        raise DataError(f"{path}: t_s has empty or non-finite values")
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0)) + 1
        raise DataError(f"{path}:{k + 2}: t_s is not increasing (t_s = {t[k]:g})")
    if np.any(np.abs(dt - dt[0]) > 1e-6 * max(abs(dt[0]), 1.0)):
        k = int(np.argmax(np.abs(dt - dt[0]) > 1e-6 * max(abs(dt[0]), 1.0))) + 1
        raise DataError(
            f"{path}:{k + 2}: t_s is not uniform (step {dt[k - 1]:g} s, not {dt[0]:g} s)"
        )
    if abs(dt[0] - dt_s) > 1e-6 * dt_s:
        raise DataError(f"{path}: time step {dt[0]:g} s differs from the model's dt_s {dt_s:g} s")
    if np.any(np.isnan(u)):
        k = int(np.argmax(np.isnan(u)))
        raise DataError(f"{path}:{k + 2}: u_C is empty or NaN")
    try:
        u = validate_inputs(u)
    except ValueError as exc:
        raise DataError(f"{path}: {exc}") from None
    if np.any(np.isinf(y)):
        k = int(np.argmax(np.isinf(y)))
        raise DataError(f"{path}:{k + 2}: y_CEM_min is infinite")
    if not allow_raw_doses:
        _check_doses(t, y, path)
    return t, u, y


def _load_model(
    name: str,
    q_scale: float,
    latent_std: float,
    body_walk_std_C: float | None,
    latent_drive: str = "constant",
):
    from plant.errors import ConfigError
    from studies.config import MAX_Q_SCALE
    from studies.wiring import build_dynamics

    if not 0 < q_scale <= MAX_Q_SCALE or latent_std < 0:
        raise ConfigError(f"--q-scale must lie in (0, {MAX_Q_SCALE:g}] and --latent-std >= 0")
    return build_dynamics(name, q_scale, latent_std, body_walk_std_C, latent_drive)


def run(args: argparse.Namespace) -> int:
    """Estimate and write the CSV; prints a one-line summary."""
    import sys

    import numpy as np

    from estimators import (
        PARAMETERS,
        EstimatorError,
        NoiseAdaptive,
        NoiseScaleConfig,
        StateLayout,
        create,
    )
    from plant.errors import ConfigError, DataError
    from plant.io import read_csv_columns, write_csv_columns
    from plant.output_paths import check_output
    from plant.sensors import CemMeasurement
    from studies.wiring import SENSOR_SHIFT, prior_belief, with_sensor_shift

    config = _parse_config(args.config)
    if not 0 <= args.random_halfwidth < 1:
        raise ConfigError(f"--random-halfwidth must be in [0, 1), got {args.random_halfwidth}")
    if not _PRIOR_T_RANGE_C[0] <= args.prior_T <= _PRIOR_T_RANGE_C[1]:
        raise ConfigError(
            f"--prior-T must lie in [{_PRIOR_T_RANGE_C[0]:g}, {_PRIOR_T_RANGE_C[1]:g}] C, "
            f"got {args.prior_T:g}"
        )
    out = check_output(args.out, allow_stdout=True, make_parents=True)
    cols = read_csv_columns(args.csv, INPUT_COLUMNS)
    body_walk = args.body_walk_std if args.estimate_body_offset else None
    dynamics = _load_model(args.model, args.q_scale, args.latent_std, body_walk, args.latent_drive)
    if args.estimate_shift:
        dynamics = with_sensor_shift(dynamics, args.shift_walk_std)
    names = tuple(dynamics.state_names)
    try:
        i_T, i_cem = names.index("T_C"), names.index("CEM_min")
    except ValueError:
        raise ConfigError(f"model states {names} lack T_C and CEM_min") from None
    t, u, y = _check_inputs(
        cols, args.csv, float(dynamics.dt_s), allow_raw_doses=args.allow_raw_doses
    )
    layout = StateLayout.of(dynamics)
    measurement = CemMeasurement.for_sensor(
        args.random_halfwidth,
        noise=args.noise,
        dose_index=i_cem,
        shift_index=layout.index(SENSOR_SHIFT) if SENSOR_SHIFT in names else None,
    )
    halfwidths = {
        "d_alpha": args.prior_d_alpha_halfwidth,
        "d_R": args.prior_d_R_halfwidth,
        "sensor_shift": args.prior_sensor_shift_halfwidth,
    }
    for name, h in halfwidths.items():
        if h >= 1.0:
            raise ConfigError(f"--prior-{name.replace('_', '-')}-halfwidth must be < 1, got {h:g}")
    prior = prior_belief(
        layout,
        T_mean_C=args.prior_T,
        T_std_C=args.prior_T_std,
        cem_std_min=args.prior_CEM_std,
        parameter_stds={k: h / np.sqrt(3.0) for k, h in halfwidths.items()},
        parameter_std=args.prior_parameter_std,
        latent_var=0.0,
    )
    rng = np.random.default_rng(np.random.SeedSequence(args.seed))
    try:
        est = create(args.estimator, dynamics, measurement, config, rng)
        if args.estimate_noise:
            est = NoiseAdaptive(est, NoiseScaleConfig(prior_readings=args.noise_prior_readings))
        est.reset(prior)
        traj = est.run(u[:-1], y[1:])
    except EstimatorError as exc:
        msg = str(exc)
        if not msg.startswith(args.estimator):
            msg = f"{args.estimator}: {msg}"
        raise ConfigError(msg) from None
    except (ArithmeticError, np.linalg.LinAlgError) as exc:
        raise DataError(f"{args.estimator} failed on {args.csv}: {exc}") from None
    stds = traj.stds
    columns = {
        "t_s": t,
        "T_mean_C": traj.means[:, i_T],
        "T_std_C": stds[:, i_T],
        "CEM_mean_min": traj.means[:, i_cem],
        "CEM_std_min": stds[:, i_cem],
    }
    for name in layout.group(PARAMETERS):
        columns[f"{name}_mean"] = traj.means[:, layout.index(name)]
        columns[f"{name}_std"] = stds[:, layout.index(name)]
    write_csv_columns(out, columns)
    n_missing = int(np.count_nonzero(np.isnan(y[1:])))
    # With the CSV on standard output, the human summary goes to stderr.
    report = sys.stderr if out.mode == "stdout" else sys.stdout
    print(
        f"{args.estimator} over {len(t)} rows ({n_missing} missing y): final T "
        f"{traj.means[-1, i_T]:.3f} +- {stds[-1, i_T]:.3f} C, CEM {traj.means[-1, i_cem]:.4g} min"
        + (
            f", sensor noise variance {learned:.3g} x the assumed"
            if (learned := getattr(est, "noise_scale", None)) is not None
            else ""
        ),
        file=report,
    )
    print(f"wrote {'standard output' if out.mode == 'stdout' else out.path}", file=report)
    return 0
