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
    "STUDY_FILES",
    "StudyResults",
    "check_study_tree",
    "load_results",
    "load_run",
    "run_path",
    "run_study",
    "save_run",
    "summarise",
    "write_outputs",
]


#: The files a study directory holds; each must be a file (or a link to one) if present.
STUDY_FILES = ("study.json", "summary.json", "runs.csv", "report.md", "recording.rrd")


def check_study_tree(out: Path, study: StudyConfig) -> None:
    """Refuse, before any run, a study directory whose outputs could not be written.

    A directory where a file goes (``recording.rrd``, ``runs.csv``, a run's ``.npz``)
    or a file where a directory goes (``runs``, a condition's run directory,
    ``figures``) would otherwise fail only once every run is computed.

    Raises
    ------
    DataError
        One line naming the path.
    """
    if out.exists() and not out.is_dir():
        raise DataError(f"output directory {out} exists and is not a directory")
    dirs = [out / "runs", out / "figures"]
    dirs += [out / "runs" / c.name for c in study.conditions]
    for d in dirs:
        if (d.exists() or d.is_symlink()) and not d.is_dir():
            raise DataError(f"{d} exists and is not a directory; move it away")
    files = [out / name for name in STUDY_FILES]
    files += [run_path(out, s.condition.name, s.run_index) for s in make_specs(study)]
    for f in files:
        if f.is_dir():
            raise DataError(f"{f} is a directory where the study writes a file; move it away")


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
    if not str(out_dir):
        raise DataError("the output directory is empty")
    out = Path(out_dir)
    check_estimators_on_model(study)
    check_study_tree(out, study)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create {out}: {exc.strerror}") from None
    new_study = not (out / "study.json").exists()
    write_study_json(out, study, resume)
    if resume:  # what a SIGKILL mid-write left behind
        remove_stale_temporaries(out)
    specs = make_specs(study)
    todo = [s for s in specs if not run_path(out, s.condition.name, s.run_index).exists()]
    done = len(specs) - len(todo)
    if on_run:
        on_run(done, len(specs))
    made: dict[tuple[str, int], RunResult] = {}  # the runs made now: not read again
    try:
        for _, result in executor.map(execute_run, todo):
            made[(result.condition, result.run)] = save_run(
                run_path(out, result.condition, result.run), result
            )
            done += 1
            if on_run:
                on_run(done, len(specs))
    except BaseException:
        if new_study and not made:
            # The study failed before its first run (a value only a run can check): the
            # study.json just written would make the corrected study "a different one".
            (out / "study.json").unlink(missing_ok=True)
        raise
    results = load_results(study, out, made)
    if write:
        write_outputs(results)
    return results
