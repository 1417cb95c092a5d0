"""``necrotherm study``: run a Monte Carlo study (a preset or a TOML file)."""

from __future__ import annotations

import argparse

HELP = "run a Monte Carlo study: a preset (fig5..fig9, paper, sweep) or a TOML file"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    from studies.commands._common import add_executor_arguments

    parser.add_argument(
        "study",
        metavar="NAME|FILE.toml",
        help="preset name (fig5, fig6, fig7, fig8, fig9, paper, sweep) or a file",
    )
    parser.add_argument("--runs", type=int, default=None, help="runs per condition (override)")
    add_executor_arguments(parser)
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue a study already in --out (same configuration)",
    )
    parser.add_argument(
        "--no-recording", action="store_true", help="skip recording.rrd and figures"
    )
    parser.add_argument("--out", required=True, help="output directory")


def run(args: argparse.Namespace) -> int:
    """Run every study of the preset/file and print a summary per study."""
    from pathlib import Path

    from tqdm import tqdm

    from plant.errors import ConfigError
    from plant.io import write_output_text
    from studies.config import load_study
    from studies.executors import make_executor
    from studies.montecarlo import run_study
    from studies.outputs import finish_study
    from studies.tables import summary_table

    studies = load_study(args.study)
    if args.runs is not None:
        if args.runs < 1:
            raise ConfigError(f"--runs must be >= 1, got {args.runs}")
        studies = [s.with_runs(args.runs) for s in studies]
    _check_estimators(studies)
    executor = make_executor(args.executor, args.workers, args.address)
    out = Path(args.out)
    index: list[str] = []
    for study in studies:
        target = out / study.name if len(studies) > 1 else out
        with tqdm(
            total=study.runs * len(study.conditions),
            desc=study.name,
            unit="run",
            dynamic_ncols=True,
            leave=True,
        ) as bar:

            def progress(done: int, total: int, bar=bar) -> None:
                bar.total = total
                bar.n = done
                bar.refresh()

            results = run_study(
                study, target, executor=executor, resume=args.resume, on_run=progress
            )
        finish_study(results, recording=not args.no_recording)
        print(summary_table(results))
        print(f"wrote {target}/summary.json, runs.csv, report.md")
        index.append(
            f"- [{study.name}]({study.name}/report.md): {len(study.conditions)} "
            f"condition(s), {study.runs} run(s), {study.kind.replace('_', ' ')}"
        )
    if len(studies) > 1:
        write_output_text(
            out / "report.md", "\n".join([f"# Studies of `{args.study}`", "", *index, ""])
        )
        print(f"wrote {out}/report.md (an index of the {len(studies)} studies)")
    return 0


def _check_estimators(studies) -> None:
    from estimators import available, get, make_config
    from plant.errors import ConfigError

    names = available()
    for study in studies:
        for e in study.estimators:
            if e.name not in names:
                raise ConfigError(
                    f"unknown estimator {e.name!r} in study {study.name}; "
                    f"available: {', '.join(sorted(names))}"
                )
            make_config(get(e.name).config_type, e.settings_dict, name=e.name)
