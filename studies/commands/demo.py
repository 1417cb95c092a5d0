"""``necrotherm demo``: the safety demonstration (Table II) on the shipped model.

Builds on the ``fig9`` preset (alpha +20 %, R -20 %, random +-20 %, T_limit 46 C,
buffer 1.5 C): every shipped estimator under both stop rules plus the oracle, a
few Monte Carlo runs, shortened so it finishes in well under a minute. It writes
the usual study directory (summary, report, figures, recording) and prints how to
open it. An earlier demo directory at ``--out`` is replaced only once the new one
is complete.

``--control`` runs the control demonstration instead (the ``mpc-default`` preset's
Table II, shortened): the EKF's model-predictive control beside the oracle governor
and the paper's and the predictive stop rules, long enough to ablate the target.
"""

from __future__ import annotations

import argparse

HELP = "run the safety demonstration (Table II) on the shipped model and write its outputs"

DEFAULT_OUT = "necrotherm-demo"
DEMO_NAME = "demo"
CONTROL_OUT = "necrotherm-demo-control"
CONTROL_NAME = "demo-control"
#: Steps of the control demo: the governor ablates Table II's target near 390 s, mpc later.
CONTROL_STEPS = 1000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    from studies.commands._common import add_executor_arguments, count

    parser.add_argument(
        "--out",
        default=None,
        help=f"output directory (default: ./{DEFAULT_OUT}, with --control ./{CONTROL_OUT})",
    )
    parser.add_argument(
        "--runs",
        type=count(1, 1_000_000),
        default=None,
        help="Monte Carlo runs (default 5; with --control 3)",
    )
    parser.add_argument(
        "--steps",
        type=count(2, 1_000_000),
        default=None,
        help="steps of 1 s per run (default 150: the stop comes near 60 s, the peak ~15 s "
        f"later; with --control {CONTROL_STEPS})",
    )
    parser.add_argument(
        "--control",
        action="store_true",
        help="the control demo: mpc over the EKF beside the governor and the stop rules",
    )
    parser.add_argument(
        "--particles",
        type=count(1, 10_000_000),
        default=500,
        help="particles of the particle filter (default 500; the fig9 study uses 1000)",
    )
    parser.add_argument(
        "--estimators",
        default=None,
        metavar="A,B,...",
        help="only these estimators of the preset (default: all of them)",
    )
    add_executor_arguments(parser)
    parser.add_argument("--model", default=None, help="NSS model (default: the shipped model)")


def demo_study(
    runs: int = 5,
    steps: int = 150,
    particles: int = 500,
    estimators: list[str] | None = None,
    model: str | None = None,
):
    """The demo's :class:`studies.config.StudyConfig` (the fig9 preset, shortened)."""
    import dataclasses

    from plant.errors import ConfigError
    from studies.config import load_study

    if runs < 1 or steps < 2 or particles < 1:
        raise ConfigError("--runs and --particles must be >= 1 and --steps >= 2")
    (base,) = load_study("fig9")
    specs = []
    for e in base.estimators:
        if estimators is not None and e.name not in estimators:
            continue
        if "n_particles" in e.settings_dict:
            settings = {**e.settings_dict, "n_particles": particles}
            e = dataclasses.replace(e, settings=tuple(sorted(settings.items())))
        specs.append(e)
    if not specs:
        names = ", ".join(e.name for e in base.estimators)
        raise ConfigError(f"--estimators matches none of the demo's estimators ({names})")
    return dataclasses.replace(
        base,
        name=DEMO_NAME,
        runs=runs,
        steps=steps,
        estimators=tuple(specs),
        representative_runs=min(runs, 3),
        model=model or base.model,
    )


def control_study(runs: int = 3, steps: int = CONTROL_STEPS, model: str | None = None):
    """The control demo's study: ``mpc-default``'s Table II, the EKF only, shortened."""
    import dataclasses

    from plant.errors import ConfigError
    from studies.config import EstimatorSpec, load_study

    if runs < 1 or steps < 2:
        raise ConfigError("--runs must be >= 1 and --steps >= 2")
    (base,) = load_study("mpc-default")
    return dataclasses.replace(
        base,
        name=CONTROL_NAME,
        runs=runs,
        steps=steps,
        conditions=tuple(dataclasses.replace(c, runs=0) for c in base.conditions[:1]),
        estimators=(EstimatorSpec(name="ekf"),),
        representative_runs=min(runs, 3),
        model=model or base.model,
    )


def _check_replaceable(out) -> None:
    """An existing --out may be replaced only if an earlier demo wrote it."""
    import json

    from plant.errors import ConfigError, DataError

    try:
        if not out.exists():
            return
    except OSError as exc:  # a name too long, a loop of links
        raise DataError(f"cannot use {out}: {exc.strerror or exc}") from None
    marker = out / "study.json"
    try:
        name = json.loads(marker.read_text())["config"]["name"]
    except (OSError, ValueError, KeyError, TypeError):
        name = None
    if not out.is_dir() or name not in (DEMO_NAME, CONTROL_NAME):
        raise ConfigError(
            f"{out} exists and is not an earlier demo's directory; choose another --out"
        )


def run(args: argparse.Namespace) -> int:
    """Run the demo, write its outputs, print the table and how to open them."""
    import os
    import shutil
    import time
    import uuid
    from pathlib import Path

    from tqdm import tqdm

    from plant.errors import DataError
    from plant.output_paths import check_output_directory
    from studies.commands.study import check_estimators
    from studies.executors import make_executor
    from studies.montecarlo import run_study
    from studies.outputs import finish_study
    from studies.tables import summary_table

    wanted = [s.strip() for s in args.estimators.split(",")] if args.estimators else None
    if args.control:
        if wanted is not None:
            from plant.errors import ConfigError

            raise ConfigError("--estimators does not apply to --control (it runs the EKF)")
        study = control_study(args.runs or 3, args.steps or CONTROL_STEPS, args.model)
    else:
        study = demo_study(args.runs or 5, args.steps or 150, args.particles, wanted, args.model)
    check_estimators([study])
    if args.out == "":
        raise DataError("the output directory is empty")
    out = Path(args.out or (CONTROL_OUT if args.control else DEFAULT_OUT))
    _check_replaceable(out)
    if out.is_symlink():  # the output-path policy: the link's target is replaced, the link kept
        out = Path(os.path.realpath(out))
    check_output_directory(out.parent)
    tag = uuid.uuid4().hex[:8]
    tmp = out.parent / f".{out.name}.new-{tag}"
    if len(os.fsencode(f"{out.name}.old-{tag}.")) > 255:  # what the replacement needs
        raise DataError(f"cannot use {out}: its name is too long to be replaced safely")
    start = time.perf_counter()
    executor = make_executor(args.executor, args.workers, args.address)
    labels = ", ".join(e.label for e in study.estimators)
    if args.control:
        print(
            f"Control demo (Table II: alpha +20 %, R -20 %, random +-20 %, T_limit "
            f"{study.stop.T_limit_C:g} C, margin {study.stop.margin_C:g} C, target CEM43 "
            f"{study.stop.cem_target_min:g} min): {labels} x "
            f"{', '.join(c.label for c in study.controller_specs())} + governor and oracle, "
            f"{study.runs} runs of {study.steps} s"
        )
    else:
        print(
            f"Safety demo (Table II: alpha +20 %, R -20 %, random +-20 %, T_limit "
            f"{study.stop.T_limit_C:g} C, buffer {study.stop.buffer_C:g} C): {labels} x "
            f"stop rules {', '.join(study.stop.rules)} + oracle, {study.runs} runs of "
            f"{study.steps} s"
        )
    try:
        with tqdm(total=study.runs, desc="demo", unit="run", dynamic_ncols=True) as bar:

            def progress(done: int, total: int) -> None:
                bar.total = total
                bar.n = done
                bar.refresh()

            results = run_study(study, tmp, executor=executor, on_run=progress, write=False)
        finish_study(results, recording=True)
        if out.exists():
            old = out.parent / f".{out.name}.old-{tag}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    print(summary_table(results))
    print(f"\nDone in {time.perf_counter() - start:.0f} s. Wrote {out}/:")
    print(f"  report     {out / 'report.md'}")
    print(f"  figures    {out / 'figures'}/")
    print(f"  recording  {out / 'recording.rrd'}   open it with:  necrotherm view {out}")
    return 0
