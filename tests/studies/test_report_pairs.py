"""The report and the figures read each row's (estimator, controller) pair, not its label."""

from __future__ import annotations

import dataclasses

import numpy as np

from studies.aggregate import StudyResults, summarise
from studies.config import Condition, EstimatorSpec, StopRule, StudyConfig
from studies.report import render_report
from studies.runs import ORACLE, RunResult

K = 6
# Labels that spell nothing: only the pairs say what each row is.
PAIRS = {"ref": ("", ORACLE), "A": ("openloop", "paper"), "B": ("ekf", "paper")}


def _study() -> StudyConfig:
    return StudyConfig(
        name="pairs",
        kind="closed_loop",
        conditions=(Condition(name="table2"),),
        estimators=(EstimatorSpec(name="openloop"), EstimatorSpec(name="ekf")),
        runs=2,
        steps=K - 1,
        stop=StopRule(rules=("paper",)),
        plant=dataclasses.replace(StudyConfig(name="x").plant, dim=1, cells_x=100),
    )


def _run(run: int) -> RunResult:
    t = np.arange(K, dtype=np.float64)
    rng = np.random.default_rng(run)
    series, metrics = {}, {}
    for label, (est, _) in PAIRS.items():
        truth = 37.0 + t
        std = np.zeros(K) if not est else np.full(K, 0.5)
        series[label] = {
            "u_C": np.full(K, 70.0),
            "T_true_C": truth,
            "cem_true_min": t / 10,
            "y_cem_min": t / 10,
            "T_mean_C": truth + (0 if not est else 0.1 * rng.standard_normal(K)),
            "T_std_C": std,
            "cem_mean_min": t / 10,
            "cem_std_min": std / 10,
            "cov": np.stack([np.diag([s**2 + 1e-12, (s / 10) ** 2 + 1e-12]) for s in std]),
            "nis": np.full(K, 1.0),
        }
        over = 1.0 if label == "A" else 0.0
        metrics[label] = {
            "max_err_before_stop_C": 0.2,
            "stop_time_s": 3.0,
            "peak_T_after_stop_C": 45.0 + over,
            "exceeded_limit": over,
            "time_above_limit_s": over,
            "cem_delivered_min": 0.5,
            "stop_reason": "temperature",
        }
    return RunResult("table2", run, series, metrics, t, dict(PAIRS))


def _results(tmp_path) -> StudyResults:
    study = _study()
    runs = [_run(0), _run(1)]
    return StudyResults(study, tmp_path, runs, summarise(study, runs))


def test_verdict_groups_rows_by_their_pair(tmp_path) -> None:
    results = _results(tmp_path)
    assert results.pairs() == PAIRS
    text = render_report(results)
    assert "With the **paper** stop rule, **B** did best" in text
    assert "It beats the open-loop baseline A (" in text


def test_figures_draw_rows_by_their_pair(tmp_path) -> None:
    from studies.figures import figure_names, write_figures

    results = _results(tmp_path)
    written = write_figures(results)
    assert [p.name for p in written] == figure_names(results.study)
