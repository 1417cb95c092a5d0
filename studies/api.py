"""The scripting API: run a Monte Carlo study from Python and read its results back.

What ``necrotherm study`` does, as two functions a script calls: :func:`run_study`
runs a study (a :class:`~studies.config.StudyConfig`, a preset name or a TOML file)
and writes its directory, and :func:`load_results` reads a finished directory back.
Both return a :class:`~studies.aggregate.StudyResults`, whose ``runs_frame()``,
``series_frame()`` and ``summary_frame()`` are pandas data frames.

Examples
--------
>>> from studies import Condition, EstimatorSpec, Study, run_study
>>> study = Study(
...     name="alpha-sweep",
...     runs=5,
...     steps=150,
...     conditions=[Condition(d_alpha=a, random_halfwidth=0.2) for a in (-0.2, 0.0, 0.2)],
...     estimators=[EstimatorSpec("ekf"), EstimatorSpec("ukf")],
... )
>>> results = run_study(study, "results/alpha-sweep", executor="process")
>>> results.runs_frame().groupby(["condition", "estimator"])["max_err_C"].mean()
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from plant.errors import ConfigError, DataError
from studies.aggregate import StudyResults
from studies.aggregate import load_results as _load_finished
from studies.config import StudyConfig, load_study, study_from_dict
from studies.executors import make_executor

__all__ = ["load_results", "run_study"]


def _one_study(study: StudyConfig | str | Path) -> StudyConfig:
    if isinstance(study, StudyConfig):
        return study
    if not isinstance(study, str | Path):
        raise ConfigError(
            f"a study is a Study, a preset name or a .toml file, got {type(study).__name__}"
        )
    studies = load_study(study)
    if len(studies) > 1:
        names = ", ".join(s.name for s in studies)
        raise ConfigError(
            f"{study} holds {len(studies)} studies ({names}): "
            f"run each of load_study({str(study)!r})"
        )
    return studies[0]


def run_study(
    study: StudyConfig | str | Path,
    out_dir: str | Path,
    *,
    executor: str | Any = "local",
    workers: int | None = None,
    resume: bool = False,
    runs: int | None = None,
    figures: bool = True,
    on_run: Callable[[int, int], None] | None = None,
) -> StudyResults:
    """Run a Monte Carlo study and write its directory, as ``necrotherm study`` does.

    Parameters
    ----------
    study
        A :class:`~studies.config.StudyConfig` (``studies.Study``), or a preset
        name (``"fig6"``) or ``.toml`` file holding one study.
    out_dir
        The study directory: study.json, the run files, runs.csv, summary.json,
        report.md and (with ``figures``) the figures and ``recording.rrd``.
    executor
        ``"local"`` (one process), ``"process"`` (a pool over the cores), ``"ray"``,
        or an executor of :func:`studies.executors.make_executor`.
    workers
        Processes or ray workers (default: one per core).
    resume
        Continue the study already in ``out_dir`` (the same configuration).
    runs
        Runs of every condition, overriding the study's (as ``--runs``).
    figures
        Also write the figures and the rerun recording (the slow part of a short
        study).
    on_run
        Called as ``on_run(done, total)`` after each run is saved.

    Returns
    -------
    StudyResults
        Every run and the summary; ``.runs_frame()`` and friends give data frames.

    Raises
    ------
    ConfigError
        A bad study or setting, or ``out_dir`` holding another study.

    Examples
    --------
    >>> results = run_study("fig6", "results/fig6", runs=10, executor="process")
    >>> results.summary_frame().query("metric == 'coverage95'")
    """
    from studies.montecarlo import run_study as run_all
    from studies.outputs import finish_study

    config = _one_study(study)
    if runs is not None:
        config = config.with_runs(runs)
    pool = make_executor(executor, workers) if isinstance(executor, str) else executor
    results = run_all(config, out_dir, executor=pool, resume=resume, on_run=on_run, write=False)
    finish_study(results, recording=figures)
    return results


def load_results(out_dir: str | Path) -> StudyResults:
    """Read a finished (or interrupted) study directory back, without running anything.

    Parameters
    ----------
    out_dir
        A directory ``necrotherm study`` or :func:`run_study` wrote (its
        ``study.json`` says which study it holds).

    Returns
    -------
    StudyResults
        The runs found on disk and their summary.

    Raises
    ------
    DataError
        No readable ``study.json`` in ``out_dir``, or a run file that cannot be read.

    Examples
    --------
    >>> results = load_results("results/fig6")
    >>> errors = results.runs_frame()
    >>> errors.pivot_table(index="condition", columns="estimator", values="max_err_C")
    """
    out = Path(out_dir)
    path = out / "study.json"
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
        config = record["config"]
    except FileNotFoundError:
        raise DataError(f"{out} holds no study (no study.json)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise DataError(f"cannot read {path}: {exc}") from None
    try:
        study = study_from_dict(config)
    except ConfigError as exc:
        raise DataError(f"{path} holds a study this version cannot read: {exc}") from None
    return _load_finished(study, out)
