"""The row order of runs.csv: by condition, then run, then estimator in study order.

Only the first three columns (condition, run, estimator) are compared: the metric
columns are checked elsewhere.
"""

from __future__ import annotations

import csv
import io

import numpy as np

from studies.config import study_from_dict
from studies.executors import make_executor
from studies.montecarlo import run_study
from studies.outputs import runs_csv
from studies.runs import RunResult

SMALL = {
    "name": "order",
    "runs": 2,
    "steps": 20,
    "seed": 5,
    "model": "paper",
    "eval_until_s": 15.0,
    "plant": {"dim": 1, "cells_x": 100},
    # names in alphabetical order = study order, so either reading of "by condition" agrees
    "conditions": [
        {"name": "a_alpha", "d_alpha": 0.2},
        {"name": "b_random", "random_halfwidth": 0.2},
    ],
    "estimators": [{"name": "openloop"}, {"name": "ekf"}],
    "bayes": False,  # the reference row's place is tested in test_bayes_row.py
}

EXPECTED = [
    ["a_alpha", "0", "openloop"],
    ["a_alpha", "0", "ekf"],
    ["a_alpha", "1", "openloop"],
    ["a_alpha", "1", "ekf"],
    ["b_random", "0", "openloop"],
    ["b_random", "0", "ekf"],
    ["b_random", "1", "openloop"],
    ["b_random", "1", "ekf"],
]


def _first_columns(text: str) -> list[list[str]]:
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0][:3] == ["condition", "run", "estimator"]
    return [r[:3] for r in rows[1:]]


def test_study_runs_csv_rows_are_condition_major(tmp_path) -> None:
    """Guards runs.csv rows being sorted by (run, condition) instead of (condition, run)."""
    run_study(study_from_dict(SMALL), tmp_path, executor=make_executor("local"))
    assert _first_columns((tmp_path / "runs.csv").read_text()) == EXPECTED


def test_runs_csv_sorts_shuffled_results() -> None:
    """Guards runs_csv's sort key when results arrive in any order (e.g. from a pool)."""
    rng = np.random.default_rng(8)
    runs = [
        RunResult(cond, run, {}, {"openloop": {"rmse_C": 1.0}, "ekf": {"rmse_C": 0.5}})
        for cond in ("a_alpha", "b_random")
        for run in (0, 1)
    ]
    # runs 0..11 exercise a numeric, not lexicographic, sort of the run index
    runs += [RunResult("a_alpha", r, {}, {"openloop": {"rmse_C": 1.0}}) for r in range(2, 12)]
    order = rng.permutation(len(runs))
    rows = _first_columns(runs_csv([runs[i] for i in order]))
    expected = EXPECTED[:4] + [["a_alpha", str(r), "openloop"] for r in range(2, 12)] + EXPECTED[4:]
    assert rows == expected
