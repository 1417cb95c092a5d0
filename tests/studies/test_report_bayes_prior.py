"""The report says when a run's truth lies outside the prior the exact posterior assumes."""

from __future__ import annotations

from studies.config import study_from_dict
from studies.executors import make_executor
from studies.montecarlo import run_study
from studies.report import _f

STUDY = {
    "name": "outside",
    "runs": 2,
    "steps": 40,
    "seed": 4,
    "model": "paper",
    "eval_until_s": 30.0,
    "plant": {"dim": 1, "cells_x": 40},
    "prior": {"d_alpha_halfwidth": 0.2},
    "conditions": [
        {"name": "inside", "d_alpha": 0.15, "protocol": "constant:70"},
        {"name": "beyond", "d_alpha": 0.25, "d_R": -0.1, "protocol": "constant:70"},
        {"name": "drawn", "d_alpha": {"mean": 0.2, "sd": 0.05}, "protocol": "constant:70"},
    ],
    "estimators": ["ekf"],
}


def _section(report: str, name: str) -> str:
    start = report.index(f"## {name}\n")
    end = report.find("\n## ", start + 1)
    return report[start : end if end >= 0 else None]


def test_runs_outside_the_bayes_prior_are_counted_per_condition(tmp_path) -> None:
    res = run_study(study_from_dict(STUDY), tmp_path, executor=make_executor("local"))
    report = (tmp_path / "report.md").read_text()
    assert "outside the prior of `bayes`" not in _section(report, "inside")
    assert (
        "2 of 2 runs drew a truth outside the prior of `bayes` (d_alpha +-0.2, d_R +-0.3, "
        "shift +-0.6; outside: d_alpha in 2)" in _section(report, "beyond")
    )
    drawn = [r.truth["d_alpha"] for r in res.runs_of("drawn")]
    n_out = sum(abs(v) > 0.2 for v in drawn)  # the truths the runs drew, as applied
    if n_out:
        assert f"{n_out} of 2 runs drew a truth outside" in _section(report, "drawn")
    else:
        assert "outside the prior of `bayes`" not in _section(report, "drawn")


def test_figures_too_large_for_a_cell_are_printed_in_scientific_notation() -> None:
    assert _f(26298969739787.28) == "2.63e+13"
    assert _f(-123456.0, 3) == "-1.235e+05"
    assert _f(99999.0) == "99999.00"
    assert _f(float("inf")) == "-"
