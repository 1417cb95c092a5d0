"""The scripting API: the package's names, run_study, load_results and the data frames."""

from __future__ import annotations

import csv
import math
import subprocess
import sys

import numpy as np
import pytest

import studies
from plant.errors import ConfigError, DataError
from studies import (
    Condition,
    ControllerSpec,
    EstimatorSpec,
    PlantSpec,
    Study,
    StudyResults,
    load_results,
    run_study,
)


def _study(**changes) -> Study:
    base = dict(
        name="api",
        runs=2,
        steps=30,
        plant=PlantSpec(dim=1, cells_x=60),
        conditions=[Condition(d_alpha=0.2, random_halfwidth=0.2), Condition(shift=-0.2)],
        estimators=["openloop", EstimatorSpec(name="ekf")],
    )
    return Study(**{**base, **changes})


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[StudyResults, object]:
    out = tmp_path_factory.mktemp("api") / "study"
    return run_study(_study(), out, figures=False), out


def test_the_package_names_its_api_and_imports_it_on_use() -> None:
    assert set(studies.__all__) <= set(dir(studies))
    assert studies.Study.__name__ == "StudyConfig"
    with pytest.raises(AttributeError, match="no attribute 'Studdy'"):
        _ = studies.Studdy
    heavy = "{'pandas', 'torch', 'studies.config'}"
    code = f"import sys, studies; print(sorted({heavy} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_study_from_a_script_takes_lists_names_and_settings_tables() -> None:
    s = _study(estimators=["ekf", EstimatorSpec(name="pf", settings={"n_particles": 50})])
    assert s.estimators == (
        EstimatorSpec(name="ekf"),
        EstimatorSpec(name="pf", settings=(("n_particles", 50),)),
    )
    a = ControllerSpec(name="predictive", settings={"z": 3.0, "margin_C": 0.2})
    b = ControllerSpec(name="predictive", settings=(("margin_C", 0.2), ("z", 3.0)))
    assert a == b
    with pytest.raises(ConfigError, match="conditions must hold Conditions, got 'nominal'"):
        _study(conditions=["nominal"])
    with pytest.raises(ConfigError, match="estimator settings must be a table"):
        EstimatorSpec(name="pf", settings=500)


def test_run_study_writes_the_directory_and_returns_every_run(finished) -> None:
    results, out = finished
    assert len(results.runs) == 4
    assert {p.name for p in out.iterdir()} >= {
        "study.json",
        "runs.csv",
        "summary.json",
        "report.md",
    }
    assert not (out / "recording.rrd").exists()  # figures=False


def test_runs_frame_is_runs_csv_at_full_precision(finished) -> None:
    results, out = finished
    frame = results.runs_frame()
    # two conditions x two runs x (openloop, ekf, bayes)
    assert len(frame) == 12
    assert list(frame.columns[:5]) == [
        "condition",
        "run",
        "estimator",
        "estimator_label",
        "controller",
    ]
    with open(out / "runs.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(frame.columns)
    for row, (_, line) in zip(rows, frame.iterrows(), strict=True):
        assert (row["condition"], int(row["run"]), row["estimator"]) == (
            line["condition"],
            line["run"],
            line["estimator"],
        )
        want = float(row["max_err_C"])
        assert line["max_err_C"] == pytest.approx(want, rel=1e-5)
    assert set(frame["true_d_alpha"].round(6)) == {0.0, 0.2}
    ekf = frame[frame.estimator == "ekf"].groupby("condition")["max_err_C"].mean()
    cond = [r for r in results.runs if r.condition == ekf.index[0]]
    assert ekf.iloc[0] == pytest.approx(np.mean([r.metrics["ekf"]["max_err_C"] for r in cond]))


def test_series_frame_has_a_row_per_step_and_the_states_on_request(finished) -> None:
    results, _ = finished
    frame = results.series_frame(labels=["ekf"], states=True)
    assert len(frame) == 4 * 31
    run = results.runs[0]
    one = frame[(frame.condition == run.condition) & (frame.run == run.run)]
    np.testing.assert_array_equal(one["T_mean_C"], run.series["ekf"]["T_mean_C"])
    np.testing.assert_array_equal(one["t_s"], run.t_s)
    name = run.state_names[0]
    np.testing.assert_array_equal(one[f"std_{name}"], run.series["ekf"]["x_std"][:, 0])
    everything = results.series_frame()
    assert set(everything["estimator"]) == {"openloop", "ekf", "bayes"}
    assert not any(c.startswith("mean_") for c in everything.columns)
    with pytest.raises(ConfigError, match=r"no row labelled \['ukf'\]; the rows are bayes, ekf"):
        results.series_frame(labels=["ukf"])


def test_summary_frame_holds_each_statistic_and_the_consistency(finished) -> None:
    results, _ = finished
    frame = results.summary_frame()
    for rec in results.summary:
        mine = frame[(frame.condition == rec["condition"]) & (frame.estimator == rec["estimator"])]
        cover = mine[mine.metric == "coverage95"].iloc[0]
        for stat in ("mean", "std", "median", "worst", "n"):
            assert cover[stat] == pytest.approx(rec["metrics"]["coverage95"][stat], nan_ok=True)
        nees_T = mine[mine.metric == "nees_T"].iloc[0]
        c = rec["consistency"]["nees_T"]
        assert (nees_T["mean"], nees_T["inside"], nees_T["lo"]) == pytest.approx(
            (c["mean"], c["inside"], c["lo"])
        )
        # the open loop's run reason, counted
        reasons = mine[mine.metric.str.startswith("stop_reason=")]
        assert reasons["mean"].sum() == pytest.approx(1.0)
        assert math.isnan(cover["inside"])


def test_load_results_reads_a_finished_directory_back(finished, tmp_path) -> None:
    results, out = finished
    back = load_results(out)
    assert back.study == results.study
    assert back.runs_frame().equals(results.runs_frame())
    with pytest.raises(DataError, match="holds no study"):
        load_results(tmp_path)
    (tmp_path / "study.json").write_text("{not json")
    with pytest.raises(DataError, match=r"cannot read .*study\.json"):
        load_results(tmp_path)


def test_run_study_takes_a_preset_of_one_study_only(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"paper holds 5 studies \(fig5, fig6"):
        run_study("paper", tmp_path / "x")
    with pytest.raises(ConfigError, match=r"a study is a Study, a preset name or a \.toml file"):
        run_study(42, tmp_path / "x")
