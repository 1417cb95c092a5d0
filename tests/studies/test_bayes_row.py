"""The ``bayes`` row of open-loop studies: the exact posterior on each run's own rollout."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.errors import ConfigError
from studies.bayes import BayesGrid, condition_posterior
from studies.cli import main
from studies.config import study_from_dict
from studies.runs import RunSpec, execute_run, run_truth

STUDY = {
    "name": "b",
    "runs": 1,
    "steps": 60,
    "seed": 2,
    "model": "paper",
    "eval_until_s": 40.0,
    "plant": {"dim": 1, "cells_x": 40},
    "conditions": [{"d_alpha": 0.2, "random_halfwidth": 0.2, "protocol": "constant:70"}],
    "estimators": ["ekf"],
}


def test_the_bayes_row_is_the_grid_posterior_of_the_runs_measurements() -> None:
    study = study_from_dict(STUDY)
    res = execute_run(RunSpec(study, 0, 0))
    assert list(res.series) == ["ekf", "bayes"] and res.pairs["bayes"] == ("bayes", "protocol")
    ekf, bayes = res.series["ekf"], res.series["bayes"]
    for key in ("u_C", "T_true_C", "cem_true_min", "y_cem_min"):
        np.testing.assert_array_equal(bayes[key], ekf[key])
    cond, _ = run_truth(RunSpec(study, 0, 0))
    post = condition_posterior(
        study, cond, ekf["u_C"], ekf["y_cem_min"], BayesGrid.for_study(study)
    )
    np.testing.assert_array_equal(bayes["T_mean_C"], post.T_mean_C)
    np.testing.assert_array_equal(bayes["T_std_C"], post.T_std_C)
    np.testing.assert_array_equal(bayes["cov"][:, 0, 0], post.T_std_C**2)
    m = res.metrics["bayes"]
    err = np.abs(post.T_mean_C - ekf["T_true_C"])[1:41]
    assert m["max_err_before_stop_C"] == pytest.approx(err.max(), rel=1e-12)
    assert math.isnan(m["mean_nis"]) and m["stop_reason"] == "none"
    assert set(m) == set(res.metrics["ekf"])


def test_bayes_off_and_in_closed_loop_there_is_no_row(tmp_path, capsys) -> None:
    assert (
        "bayes" not in execute_run(RunSpec(study_from_dict({**STUDY, "bayes": False}), 0, 0)).series
    )
    closed = study_from_dict({**STUDY, "kind": "closed_loop"})
    assert not closed.has_bayes and "bayes" not in execute_run(RunSpec(closed, 0, 0)).series
    with pytest.raises(ConfigError, match="'bayes' is the exact reference's row"):
        study_from_dict({**STUDY, "estimators": [{"name": "ekf", "label": "bayes"}]})
    study_from_dict({**STUDY, "bayes": False, "estimators": [{"name": "ekf", "label": "bayes"}]})
    toml = tmp_path / "s.toml"
    toml.write_text(
        'name = "b"\nruns = 1\nsteps = 20\nmodel = "paper"\n[plant]\ndim = 1\ncells_x = 30\n'
        '[[estimators]]\nname = "ekf"\n'
    )
    out = tmp_path / "o"
    argv = ["study", str(toml), "--executor", "local", "--no-recording", "--no-bayes"]
    assert main([*argv, "--out", str(out)]) == 0
    _, *rows = (out / "runs.csv").read_text().splitlines()
    assert [r.split(",")[2] for r in rows] == ["ekf"]


def test_the_reference_takes_the_studys_prior_ranges() -> None:
    study = study_from_dict(
        {**STUDY, "prior": {"d_alpha_halfwidth": 0.2, "d_R_halfwidth": 0.0, "T_std_C": 0.3}}
    )
    grid = BayesGrid.for_study(study)
    assert grid.d_alpha_range == (-0.2, 0.2) and grid.shift_range == (-0.6, 0.6)
    assert grid.d_R_range == (0.0, 0.0) and grid.d_R_count == 1 and grid.T_std_C == 0.3


def test_the_report_shows_each_estimator_beside_bayes(tmp_path) -> None:
    from studies.executors import make_executor
    from studies.montecarlo import run_study

    study = study_from_dict({**STUDY, "runs": 2, "estimators": ["openloop", "ekf"]})
    res = run_study(study, tmp_path, executor=make_executor("local"))
    report = (tmp_path / "report.md").read_text()
    (rec,) = [r for r in res.summary if r["estimator"] == "ekf"]
    (ref,) = [r for r in res.summary if r["estimator"] == "bayes"]
    err, ref_err = (r["metrics"]["max_err_before_stop_C"]["mean"] for r in (rec, ref))
    assert f"| ekf | {err:.2f} | {err / ref_err:.2f} |" in report
    assert f"| bayes | {ref_err:.2f} | 1.00 |" in report
    after = rec["metrics"]["max_err_after_stop_C"]["mean"]
    assert f"after the stop {after:.2f} C against bayes's" in report
