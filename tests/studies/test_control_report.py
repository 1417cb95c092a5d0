"""The report's and the terminal table's ablation figures, from known per-run metrics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from studies.aggregate import StudyResults, summarise
from studies.config import Condition, ControllerSpec, EstimatorSpec, StopRule, StudyConfig
from studies.report import render_report
from studies.runs import ORACLE, RunResult
from studies.tables import summary_table

K = 6
PAIRS = {
    ORACLE: ("", ORACLE),
    "bound": ("", "bound"),
    "ekf/mpc": ("ekf", "mpc"),
    "ekf/paper": ("ekf", "paper"),
}
#: Per run: time to ablation of each row (NaN: not ablated), and the mpc's solve times.
TIMES = {ORACLE: [math.nan] * 3, "bound": [400.0, 380.0, 390.0], "ekf/paper": [math.nan] * 3}
MPC_TIMES = [520.0, math.nan, 480.0]


def _study() -> StudyConfig:
    return StudyConfig(
        name="control",
        kind="closed_loop",
        conditions=(Condition(name="table2", runs=3),),
        estimators=(EstimatorSpec(name="ekf"),),
        controllers=(
            ControllerSpec(name="governor", label="bound"),
            ControllerSpec(name="mpc"),
            ControllerSpec(name="paper"),
        ),
        runs=1,
        steps=K - 1,
        stop=StopRule(rules=("paper",)),
        plant=dataclasses.replace(StudyConfig(name="x").plant, dim=1, cells_x=100),
    )


def _run(run: int) -> RunResult:
    t = np.arange(K, dtype=np.float64)
    series, metrics = {}, {}
    for label, (est, _) in PAIRS.items():
        std = np.full(K, 0.5 if est else 0.0)
        series[label] = {
            "u_C": np.full(K, 70.0),
            "T_true_C": 37.0 + t,
            "cem_true_min": t / 10,
            "y_cem_min": t / 10,
            "T_mean_C": 37.0 + t,
            "T_std_C": std,
            "cem_mean_min": t / 10,
            "cem_std_min": std / 10,
            "cov": np.stack([np.diag([s**2 + 1e-12, (s / 10) ** 2 + 1e-12]) for s in std]),
            "nis": np.full(K, 1.0),
        }
        time = MPC_TIMES[run] if label == "ekf/mpc" else TIMES[label][run]
        planner = label == "ekf/mpc"
        metrics[label] = {
            "max_err_before_stop_C": 0.2,
            "stop_time_s": math.nan,
            "peak_T_after_stop_C": 45.0,
            "peak_T_C": 45.5 + 0.1 * run,
            "exceeded_limit": 0.0,
            "time_above_limit_s": 0.0,
            "cem_delivered_min": 80.0 if math.isfinite(time) else 5.0,
            "ablated": float(math.isfinite(time)),
            "time_to_ablation_s": time,
            "median_solve_ms": 30.0 + run if planner else math.nan,
            "worst_solve_ms": 100.0 * (run + 1) if planner else math.nan,
            "stop_reason": "dose" if planner else "temperature",
        }
    return RunResult("table2", run, series, metrics, t, dict(PAIRS))


def _results(tmp_path) -> StudyResults:
    study = _study()
    runs = [_run(r) for r in range(3)]
    return StudyResults(study, tmp_path, runs, summarise(study, runs))


def test_report_counts_ablations_and_compares_with_the_governor(tmp_path) -> None:
    text = render_report(_results(tmp_path))
    assert "closed loop; 3 runs per condition" in text
    # the bound's median is 390 s; the mpc's over its two ablating runs 500 s
    assert "| bound | 3 / 3 | 390 | 1.00x | 0 / 3 | 45.70 | - |" in text
    assert "| ekf/mpc | 2 / 3 | 500 | 1.28x | 0 / 3 | 45.70 | 31.0 / 300.0 |" in text
    assert "Ablated in none of the runs: oracle, ekf/paper." in text
    # a planning controller is not called a stop rule
    assert "With the **mpc** controller, **ekf/mpc** did best" in text
    assert "With the **paper** stop rule, **ekf/paper** did best" in text


def test_terminal_table_gives_ablations_and_the_median_time(tmp_path) -> None:
    lines = summary_table(_results(tmp_path)).splitlines()
    assert lines[0].split()[-2:] == ["ablated", "t_abl_s"]
    mpc = next(line for line in lines if " ekf/mpc " in line)
    assert mpc.split()[-2:] == ["2/3", "500"]
    oracle = next(line for line in lines[2:] if line.split()[1] == ORACLE)
    assert oracle.split()[-2:] == ["0/3", "-"]
