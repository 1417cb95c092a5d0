"""Categorical metrics (``stop_reason``) are names in runs.csv and counts in summary.json."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from studies.config import Condition, EstimatorSpec, StopRule, StudyConfig
from studies.executors import make_executor
from studies.metrics import aggregate
from studies.montecarlo import run_study
from studies.runs import STOP_REASONS
from studies.storage import named_stop_reasons


def _closed(steps: int, cem_target_min: float) -> StudyConfig:
    return StudyConfig(
        name="reasons",
        kind="closed_loop",
        conditions=(Condition(name="table2", d_alpha=0.2, d_R=-0.2, random_halfwidth=0.2),),
        estimators=(EstimatorSpec(name="ekf"),),
        runs=2,
        seed=9,
        steps=steps,
        stop=StopRule(rules=("paper",), cem_target_min=cem_target_min),
        plant=dataclasses.replace(StudyConfig(name="x").plant, dim=1, cells_x=100),
    )


@pytest.mark.parametrize(
    ("steps", "cem_target_min", "reason"),
    [
        (5, 0.0, "none"),  # 5 s at 70 C: the target is still below any rule's threshold
        (90, 0.0, "temperature"),  # the paper's rule stops near 60 s
        (90, 1e-3, "necrosis"),  # the measured dose passes 0.001 min long before
    ],
)
def test_stop_reason_is_a_name_in_runs_csv_and_counted_in_summary(
    tmp_path, steps, cem_target_min, reason
) -> None:
    """Every controller of every run gets the reason by name; the summary counts it."""
    study = _closed(steps, cem_target_min)
    results = run_study(study, tmp_path, executor=make_executor("local"))
    rows = list(csv.DictReader((tmp_path / "runs.csv").open()))
    assert {r["estimator"] for r in rows} == {"oracle", "ekf/paper"}
    ekf_reasons = [r["stop_reason"] for r in rows if r["estimator"] == "ekf/paper"]
    assert ekf_reasons == [reason, reason]
    summary = json.loads((tmp_path / "summary.json").read_text())
    for rec in summary["records"]:
        counted = rec["metrics"]["stop_reason"]
        assert set(counted) == {"counts", "n"}  # no mean, std, min or max of a name
        assert counted["n"] == 2 and sum(counted["counts"].values()) == 2
        assert set(counted["counts"]) <= set(STOP_REASONS)
    ekf = next(r for r in results.summary if r["estimator"] == "ekf/paper")
    assert ekf["metrics"]["stop_reason"]["counts"] == {reason: 2}


def test_aggregate_counts_names_and_averages_numbers() -> None:
    """Mixed runs: each name counted, sorted; numbers still get mean and friends."""
    runs = [
        {"stop_reason": "temperature", "peak_T_C": 45.0},
        {"stop_reason": "necrosis", "peak_T_C": 47.0},
        {"stop_reason": "temperature", "peak_T_C": np.nan},
    ]
    agg = aggregate(runs)
    assert agg["stop_reason"] == {"counts": {"necrosis": 1, "temperature": 2}, "n": 3}
    assert list(agg["stop_reason"]["counts"]) == ["necrosis", "temperature"]
    assert agg["peak_T_C"]["mean"] == 46.0 and agg["peak_T_C"]["n"] == 2


def test_run_files_with_numeric_codes_read_as_names() -> None:
    """Run files written before the names (0 none, 1 temperature, 2 necrosis) still load."""
    old = {"a": {"stop_reason": 0.0}, "b": {"stop_reason": 1.0}, "c": {"stop_reason": 2}}
    assert {k: v["stop_reason"] for k, v in named_stop_reasons(old).items()} == {
        "a": "none",
        "b": "temperature",
        "c": "necrosis",
    }
