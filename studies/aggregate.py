"""A finished study in memory and its summary over runs (with :mod:`studies.metrics`).

:func:`summarise` gives one record per condition x row label: the aggregated metrics
of :func:`studies.metrics.aggregate` and the run-averaged NEES/NIS per step against
their chi-square bands. :func:`load_results` reads a study directory's run files
(:mod:`studies.storage`) into a :class:`StudyResults`.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from studies.config import StudyConfig
from studies.frames import runs_frame, series_frame, summary_frame
from studies.metrics import aggregate, nees, nees_T, per_step_consistency
from studies.runs import RunResult, make_specs
from studies.storage import finished_specs, load_run, pairs_of, run_path

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd

__all__ = ["StudyResults", "consistency", "load_results", "summarise"]


@dataclass(frozen=True)
class StudyResults:
    """A finished study: its config, every run, and the aggregated summary."""

    study: StudyConfig
    out_dir: Path
    runs: list[RunResult]
    summary: list[dict[str, Any]]

    def labels(self) -> list[str]:
        """Controller labels in the order of the first run."""
        return list(self.runs[0].series) if self.runs else []

    def pairs(self) -> dict[str, tuple[str, str]]:
        """Per row label: its (estimator label, controller name), in the order of the runs.

        The estimator is ``""`` for a row without one (the closed-loop oracle).
        """
        out: dict[str, tuple[str, str]] = {}
        for r in self.runs:
            for label, pair in pairs_of(r).items():
                out.setdefault(label, pair)
        return out

    def runs_of(self, condition: str) -> list[RunResult]:
        """Runs of one condition, by run index."""
        return sorted((r for r in self.runs if r.condition == condition), key=lambda r: r.run)

    def runs_frame(self) -> pd.DataFrame:
        """One row per (condition, run, row label): every metric and the run's truth.

        The columns of ``runs.csv`` (:func:`studies.frames.runs_frame`).

        Examples
        --------
        >>> runs = results.runs_frame()
        >>> runs.groupby(["condition", "estimator"])["max_err_after_stop_C"].mean()
        """
        return runs_frame(self.runs)

    def series_frame(
        self, *, labels: Iterable[str] | None = None, states: bool = False
    ) -> pd.DataFrame:
        """One row per (condition, run, row label, step) (:func:`studies.frames.series_frame`).

        Examples
        --------
        >>> s = results.series_frame(labels=["ekf"])
        >>> s[s.run == 0].plot(x="t_s", y=["T_true_C", "T_mean_C"])
        """
        return series_frame(self.runs, labels=labels, states=states)

    def summary_frame(self) -> pd.DataFrame:
        """One row per (condition, row label, metric) (:func:`studies.frames.summary_frame`).

        Examples
        --------
        >>> s = results.summary_frame()
        >>> cover = s[s.metric == "coverage95"]
        >>> cover.pivot(index="estimator", columns="condition", values="mean")
        """
        return summary_frame(self.summary, self.pairs())


def consistency(runs: list[RunResult], label: str) -> dict[str, dict[str, float]]:
    """Run-averaged NEES and NIS of one row against their bands.

    ``nees_T`` is the NEES of the temperature alone (1 dof), the headline: the dose
    is measured, so a joint NEES is dominated by it under dose-model errors.
    ``nees`` is that of (T, CEM) together (2 dof), ``nis`` that of the
    measurements (1 dof). A run whose covariance cannot be factored has no joint
    NEES; it is left out and counted in ``nees["unfactored_runs"]``, never dropped
    silently.
    """
    K = runs[0].series[label]["T_mean_C"].size
    nees_runs = np.full((len(runs), K - 1), np.nan)
    nees_T_runs = np.full((len(runs), K - 1), np.nan)
    nis_runs = np.full((len(runs), K - 1), np.nan)
    unfactored = 0
    for i, r in enumerate(runs):
        s = r.series[label]
        err_T = s["T_mean_C"] - s["T_true_C"]
        err = np.stack([err_T, s["cem_mean_min"] - s["cem_true_min"]], -1)
        try:
            nees_runs[i] = nees(err[1:], s["cov"][1:])
        except np.linalg.LinAlgError:
            unfactored += 1
        nees_T_runs[i] = nees_T(err_T[1:], s["cov"][1:, 0, 0])
        nis_runs[i] = s["nis"][1:]
    return {
        "nees_T": per_step_consistency(nees_T_runs, dof=1),
        "nees": {**per_step_consistency(nees_runs, dof=2), "unfactored_runs": unfactored},
        "nis": per_step_consistency(nis_runs, dof=1),
    }


def summarise(study: StudyConfig, runs: Sequence[RunResult]) -> list[dict[str, Any]]:
    """Per condition x controller: aggregated metrics and consistency."""
    records = []
    for cond in study.conditions:
        cruns = sorted((r for r in runs if r.condition == cond.name), key=lambda r: r.run)
        if not cruns:
            continue
        for label in cruns[0].series:
            metrics = aggregate([r.metrics[label] for r in cruns])
            records.append(
                {
                    "condition": cond.name,
                    "estimator": label,
                    "kind": study.kind,
                    "n_runs": len(cruns),
                    "metrics": metrics,
                    "consistency": consistency(cruns, label),
                }
            )
    return records


def load_results(
    study: StudyConfig,
    out_dir: Path,
    known: Mapping[tuple[str, int], RunResult] | None = None,
) -> StudyResults:
    """Read every finished run of a study directory and summarise it.

    ``known`` holds runs already in memory as :func:`studies.storage.save_run` returned
    them, by ``(condition, run)``; they are not read again.
    """
    known = known or {}
    runs = []
    for s in finished_specs(out_dir, make_specs(study)):
        run = known.get((s.condition.name, s.run_index))
        runs.append(
            run if run is not None else load_run(run_path(out_dir, s.condition.name, s.run_index))
        )
    return StudyResults(study, out_dir, runs, summarise(study, runs))
