"""Run a study: every run's result saved at once, resumable, then aggregated.

This module is the orchestration; the parts live in their own modules and are
re-exported here: the run-file format in :mod:`studies.storage`, the summary over
runs in :mod:`studies.aggregate`, and the writing of study.json, runs.csv,
summary.json and report.md in :mod:`studies.outputs`.

Output directory layout::

    study.json          the configuration and its fingerprint
    runs/COND/RRRR.npz  one file per run (written atomically as it finishes)
    runs.csv            a row per run and controller
    summary.json        per controller x condition: metrics (mean, std, min, max,
                        worst, n) and NEES/NIS consistency against chi-square bands
    report.md           tables and a verdict per condition

A killed study resumes with ``resume=True``: finished runs are read back, the
temporaries a killed write left are removed, the rest are run, and the numbers
equal those of an uninterrupted study. An interrupt (KeyboardInterrupt, or
:class:`studies.interrupts.Terminated` for SIGTERM) raised while a run is being
saved discards that run's temporary, so a run file is either whole or absent.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from plant.errors import DataError
from plant.output_paths import remove_stale_temporaries
from studies.aggregate import StudyResults, load_results, summarise
from studies.config import StudyConfig
from studies.outputs import write_outputs, write_study_json
from studies.runs import RunResult, check_estimators_on_model, execute_run, make_specs
from studies.storage import load_run, run_path, save_run

__all__ = [
    "StudyResults",
    "load_results",
    "load_run",
    "run_path",
    "run_study",
    "save_run",
    "summarise",
    "write_outputs",
]


def run_study(
    study: StudyConfig,
    out_dir: str | Path,
    *,
    executor: Any,
    resume: bool = False,
    on_run: Callable[[int, int], None] | None = None,
    write: bool = True,
) -> StudyResults:
    """Run (or finish) a study and write its outputs.

    Parameters
    ----------
    study
        The configuration.
    out_dir
        Output directory (created).
    executor
        From :func:`studies.executors.make_executor`.
    resume
        Continue a study already in ``out_dir`` (same configuration).
    on_run
        Called as ``on_run(done, total)`` after each run is saved (progress).
    write
        Also write summary.json, runs.csv and report.md.
    """
    out = Path(out_dir)
    check_estimators_on_model(study)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create {out}: {exc.strerror}") from None
    write_study_json(out, study, resume)
    if resume:  # what a SIGKILL mid-write left behind
        remove_stale_temporaries(out)
    specs = make_specs(study)
    todo = [s for s in specs if not run_path(out, s.condition.name, s.run_index).exists()]
    done = len(specs) - len(todo)
    if on_run:
        on_run(done, len(specs))
    made: dict[tuple[str, int], RunResult] = {}  # the runs made now: not read again
    for _, result in executor.map(execute_run, todo):
        made[(result.condition, result.run)] = save_run(
            run_path(out, result.condition, result.run), result
        )
        done += 1
        if on_run:
            on_run(done, len(specs))
    results = load_results(study, out, made)
    if write:
        write_outputs(results)
    return results
