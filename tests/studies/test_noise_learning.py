"""The sensor's noise level learned by a study's estimators (``[measurement] estimate_noise``)."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.io import read_csv_columns
from studies.cli import main
from studies.config import EstimatorSpec, load_study, study_from_dict
from studies.report import _noise_learning_text
from studies.runs import RunSpec, execute_run
from studies.study_toml import study_toml

STUDY = {
    "name": "noise",
    "runs": 1,
    "steps": 120,
    "seed": 5,
    "model": "paper",
    "plant": {"dim": 1, "cells_x": 30},
    # a sensor twice as noisy (in sd) as the estimators assume
    "conditions": [{"random_halfwidth": 0.4}],
    "measurement": {"estimate_noise": True},
    "estimators": [
        {"name": "openloop"},
        {"name": "ekf"},
        {"name": "ekf", "label": "ekf-assumed", "estimate_noise": False},
    ],
    "bayes": False,
}


def test_the_learning_row_widens_to_the_sensor_and_the_others_are_unchanged() -> None:
    study = study_from_dict(STUDY)
    res = execute_run(RunSpec(study, 0, 0))
    learned = res.metrics["ekf"]["noise_scale_end"]
    assert 2.5 < learned < 6.0  # the truth: 4 times the assumed variance
    scale = res.series["ekf"]["noise_scale"]  # after every step, from the prior's 1
    assert scale.shape == (121,) and scale[0] == 1.0 and scale[-1] == learned
    assert "noise_scale" not in res.series["ekf-assumed"]
    assert "noise_scale_end" not in res.metrics["ekf-assumed"]
    assert "noise_scale_end" not in res.metrics["openloop"]
    # the row that does not learn is the one of a study without the setting, bit for bit
    plain = study_from_dict({**STUDY, "measurement": {}})
    before = execute_run(RunSpec(plain, 0, 0)).series["ekf-assumed"]
    np.testing.assert_array_equal(res.series["ekf-assumed"]["cov"], before["cov"])
    np.testing.assert_array_equal(res.series["ekf-assumed"]["T_mean_C"], before["T_mean_C"])
    # while the dose is ~0 there is nothing to learn: the same filter to the first dose
    wide, narrow = res.series["ekf"]["cov"][:, 0, 0], before["cov"][:, 0, 0]
    first = int(np.argmax(res.series["ekf"]["y_cem_min"] > 1e-3))
    np.testing.assert_allclose(wide[: first - 5], narrow[: first - 5], rtol=1e-6)
    assert np.mean(wide[first + 20 :]) > 1.2 * np.mean(narrow[first + 20 :])


def test_a_bank_over_noise_scales_learns_the_sensors_noise_as_its_weights() -> None:
    # ``mm`` learns no scale by the variational wrapper but by its own members, one per
    # scale (the paper model has no parameter states: a bank over the scales alone).
    rows = [
        {"name": "openloop"},
        {"name": "mm", "estimate_noise": False},
        {
            "name": "mm",
            "label": "mm-scales",
            "estimate_noise": False,
            "settings": {"noise_scales": [0.25, 1.0, 4.0, 16.0]},
        },
    ]
    res = execute_run(RunSpec(study_from_dict({**STUDY, "estimators": rows}), 0, 0))
    scale = res.series["mm-scales"]["noise_scale"]
    assert scale[0] == pytest.approx((0.25 + 1 + 4 + 16) / 4)  # equal prior weights
    assert res.metrics["mm-scales"]["noise_scale_end"] == pytest.approx(4.0, rel=0.02)
    assert "noise_scale" not in res.series["mm"]  # one scale: it learns none
    mm_cov, one = res.series["mm-scales"]["cov"][-1, 0, 0], res.series["mm"]["cov"][-1, 0, 0]
    assert mm_cov > 1.2 * one  # it trusts the noisy readings less


def test_the_recording_holds_the_learned_scale(tmp_path) -> None:
    import rerun as rr

    from studies.api import run_study
    from studies.executors import make_executor
    from studies.recording import entity_path, write_recording

    study = study_from_dict({**STUDY, "runs": 2, "representative_runs": 1})
    results = run_study(study, tmp_path / "out", executor=make_executor("local", 1), figures=False)
    path = write_recording(results)
    chunks = rr.chunk.RrdReader(str(path)).stream().to_chunks()
    seen = {str(c.entity_path) for c in chunks}
    cond = study.conditions[0].name
    assert entity_path(cond, "est", "ekf", "noise_scale", run=0) in seen
    assert entity_path(cond, "est", "ekf-assumed", "noise_scale", run=0) not in seen


def test_bad_values_are_one_line_errors() -> None:
    cases = [
        ({"measurement": {"estimate_noise": 1}}, "estimate_noise must be true or false"),
        ({"measurement": {"noise_prior_readings": 0}}, "noise_prior_readings must be > 0"),
        ({"estimators": [{"name": "ekf", "estimate_noise": "yes"}]}, "must be true or false"),
    ]
    for change, message in cases:
        with pytest.raises(ConfigError) as info:
            study_from_dict({**STUDY, **change})
        assert message in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="estimate_noise"):
        EstimatorSpec(name="ekf", estimate_noise=0)  # type: ignore[arg-type]


def test_the_settings_round_trip_and_old_studies_keep_their_fingerprint() -> None:
    study = study_from_dict(STUDY)
    again = study_from_dict(tomllib.loads(study_toml(study)))
    assert again.measurement.estimate_noise is True
    assert [e.estimate_noise for e in again.estimators] == [None, None, False]
    assert again.fingerprint() == study.fingerprint()
    plain = {**STUDY, "measurement": {}, "estimators": [{"name": "ekf"}]}
    explicit = {**plain, "measurement": {"estimate_noise": False, "noise_prior_readings": 10.0}}
    assert study_from_dict(explicit).fingerprint() == study_from_dict(plain).fingerprint()
    learning = study_from_dict({**plain, "measurement": {"estimate_noise": True}})
    assert learning.fingerprint() != study_from_dict(plain).fingerprint()
    assert "estimate_noise" not in study_from_dict(plain).to_dict()["estimators"][0]


def test_the_report_names_the_learning_rows_and_their_scales() -> None:
    study = study_from_dict(STUDY)
    scales = {"openloop": [math.nan] * 3, "ekf": [2.0, math.nan, 3.5], "ekf-assumed": []}
    assert _noise_learning_text(study, scales) == (
        "Sensor noise level learned from the readings by ekf (prior worth 10 readings); "
        "scale of the assumed noise variance at the end, over all runs: ekf 2.00-3.50."
    )
    assert _noise_learning_text(study, {"ekf": [math.nan]}) is None
    # a row that learns it by its own members (estimate_noise false, mm's noise_scales)
    assert _noise_learning_text(study, {"ekf": [2.0], "ekf-assumed": [1.0, 4.0]}) == (
        "Sensor noise level learned from the readings by ekf (prior worth 10 readings) and "
        "ekf-assumed (its members' weights over their noise scales); scale of the assumed "
        "noise variance at the end, over all runs: ekf 2.00-2.00, ekf-assumed 1.00-4.00."
    )


def test_the_joint_preset_learns_it_for_every_filter_mm_by_its_members() -> None:
    study = load_study("joint")[0]
    assert study.measurement.estimate_noise
    own = {e.label: e.estimate_noise for e in study.estimators}
    assert own == {"openloop": None, "ekf": None, "ukf": None, "pf": None, "fls": None, "mm": False}
    mm = dict(next(e for e in study.estimators if e.label == "mm").settings)
    assert mm["noise_scales"] == [0.25, 0.5, 1.0, 2.0, 4.0]


def test_the_estimate_command_learns_it(tmp_path, capsys) -> None:
    sim = tmp_path / "sim.csv"
    argv = ["simulate", "--dim", "1", "--cells-x", "30", "--protocol", "step-off:60"]
    assert main([*argv, "--steps", "120", "--random", "0.4", "--out", str(sim)]) == 0
    outs = {}
    for flag in ("", "--estimate-noise"):
        outs[flag] = tmp_path / f"est{flag}.csv"
        cmd = ["estimate", str(sim), "--model", "paper", *([flag] if flag else [])]
        capsys.readouterr()
        assert main([*cmd, "--out", str(outs[flag])]) == 0
        summary = capsys.readouterr().out
        assert ("sensor noise variance" in summary) == bool(flag)
    sd = {k: read_csv_columns(p, ("T_std_C",))["T_std_C"] for k, p in outs.items()}
    assert np.mean(sd["--estimate-noise"][80:]) > np.mean(sd[""][80:])
    bad = tmp_path / "bad.csv"
    assert main(["estimate", str(sim), "--noise-prior-readings", "0", "--out", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--noise-prior-readings" in err and len(err.splitlines()) <= 2
    assert not bad.exists()
