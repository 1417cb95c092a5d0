"""``necrotherm study``: run a Monte Carlo study (a preset or a TOML file)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

HELP = "run a Monte Carlo study: a preset (paper, joint, safety, mpc, ...) or a TOML file"


def _preset_names() -> str:
    """The shipped presets, from their directory (``studies.config.preset_names`` without
    importing the studies, which the help of every command would wait for)."""
    presets = Path(__file__).resolve().parent.parent / "presets"
    return ", ".join(sorted(p.stem for p in presets.glob("*.toml")))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    from studies.commands._common import add_executor_arguments, count

    parser.add_argument(
        "study",
        metavar="NAME|FILE.toml",
        help=f"preset name ({_preset_names()}) or a file",
    )
    parser.add_argument(
        "--runs", type=count(1, 1_000_000), default=None, help="runs per condition (override)"
    )
    add_executor_arguments(parser)
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue a study already in --out (same configuration)",
    )
    parser.add_argument(
        "--no-recording", action="store_true", help="skip recording.rrd and figures"
    )
    parser.add_argument(
        "--no-bayes",
        action="store_true",
        help="skip the exact Bayesian reference row (bayes) of open-loop studies",
    )
    parser.add_argument("--out", required=True, help="output directory")


def run(args: argparse.Namespace) -> int:
    """Run every study of the preset/file and print a summary per study."""
    import sys

    from plant.errors import ConfigError
    from plant.output_paths import check_output_directory, write_output_text
    from studies.config import load_study
    from studies.interrupts import Terminated, exit_code
    from studies.montecarlo import check_study_tree
    from studies.outputs import check_study_json

    studies = load_study(args.study)
    if args.runs is not None:
        studies = [s.with_runs(args.runs) for s in studies]
    if args.no_bayes:
        studies = [dataclasses.replace(s, bayes=False) for s in studies]
    check_estimators(studies)
    names = [s.name for s in studies]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(
            f"{args.study} holds two studies named {twice[0]}: each needs its own name "
            "(its own directory under --out)"
        )
    out = check_output_directory(args.out)
    for study in studies:  # found before any progress bar or run, not after a study
        target = out / study.name if len(studies) > 1 else out
        check_study_tree(target, study)
        check_study_json(target, study, args.resume)
    counts = _RunCounts(sum(s.total_runs for s in studies))
    try:
        index = _run_studies(args, studies, out, counts)
    except (KeyboardInterrupt, Terminated) as exc:
        # The run being saved was discarded whole (output_paths.output_file); the rest are saved.
        print(
            f"necrotherm study: interrupted after {counts.done} of {counts.total} runs; "
            "--resume continues",
            file=sys.stderr,
        )
        return exit_code(exc)
    if len(studies) > 1:
        write_output_text(
            out / "report.md", "\n".join([f"# Studies of `{args.study}`", "", *index, ""])
        )
        print(f"wrote {out}/report.md (an index of the {len(studies)} studies)")
    return 0


class _RunCounts:
    """Runs finished over all the studies of one command (for the interrupt message)."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.done = 0
        self._before = 0  # runs of the studies already finished

    def study_progress(self, done: int) -> None:
        self.done = self._before + done

    def study_finished(self, runs: int) -> None:
        self._before += runs
        self.done = self._before


def _run_studies(args, studies, out, counts: _RunCounts) -> list[str]:
    from studies.executors import make_executor

    index: list[str] = []
    # one pool of workers for every study: their imports, compiled kernels and
    # memoised plant responses serve them all
    with make_executor(args.executor, args.workers, args.address) as executor:
        for study in studies:
            target = out / study.name if len(studies) > 1 else out
            index.append(_run_one(args, study, target, counts, executor))
    return index


def _run_one(args, study, target, counts: _RunCounts, executor) -> str:
    """Run one study into ``target`` and write its outputs; its line of the index."""
    from tqdm import tqdm

    from studies.montecarlo import run_study
    from studies.outputs import finish_study
    from studies.tables import summary_table

    with tqdm(
        total=study.total_runs,
        desc=study.name,
        unit="run",
        dynamic_ncols=True,
        leave=True,
    ) as bar:

        def progress(done: int, total: int, bar=bar) -> None:
            counts.study_progress(done)
            bar.total = total
            bar.n = done
            bar.refresh()

        results = run_study(study, target, executor=executor, resume=args.resume, on_run=progress)
    counts.study_finished(study.total_runs)
    finish_study(results, recording=not args.no_recording)
    print(summary_table(results))
    print(f"wrote {target}/summary.json, runs.csv, report.md")
    return (
        f"- [{study.name}]({study.name}/report.md): {len(study.conditions)} "
        f"condition(s), {study.total_runs} run(s), {study.kind.replace('_', ' ')}"
    )


def check_estimators(studies) -> None:
    """Refuse, before anything runs, an unknown estimator or bad settings in any study."""
    from estimators import available, get, make_config
    from plant.errors import ConfigError
    from studies.runs import check_estimators_on_model

    names = available()
    for study in studies:
        for e in study.estimators:
            if e.name not in names:
                raise ConfigError(
                    f"unknown estimator {e.name!r} in study {study.name}; "
                    f"available: {', '.join(sorted(names))}"
                )
            make_config(get(e.name).config_type, e.settings_dict, name=e.name)
        check_estimators_on_model(study)  # settings that name the model's states
