"""A controller over some of the study's estimators (``[[controllers]] estimators``)."""

from __future__ import annotations

import tomllib

import pytest

from plant.errors import ConfigError
from studies.config import ControllerSpec, study_from_dict
from studies.runs import RunSpec, execute_run
from studies.study_toml import study_toml

STUDY = {
    "name": "pairs",
    "kind": "closed_loop",
    "runs": 1,
    "steps": 60,
    "seed": 3,
    "model": "paper",
    "plant": {"dim": 1, "cells_x": 30},
    "conditions": [{"random_halfwidth": 0.2}],
    "estimators": [{"name": "ekf"}, {"name": "ukf"}, {"name": "openloop", "label": "ol"}],
    "controllers": [
        {"name": "paper", "estimators": ["ekf"]},
        {"name": "predictive", "estimators": ["ekf", "ol"]},
        {"name": "necrosis"},
    ],
}


def test_a_controller_runs_over_the_estimators_it_names_and_no_other() -> None:
    study = study_from_dict(STUDY)
    assert [r.label for r in study.rows()] == [
        "oracle",
        "ekf/paper",
        "ekf/predictive",
        "ekf/necrosis",
        "ukf/necrosis",
        "ol/predictive",
        "ol/necrosis",
    ]
    res = execute_run(RunSpec(study, 0, 0))
    assert sorted(res.series) == sorted(r.label for r in study.rows())
    # a row is the same whichever other rows run beside it (common random numbers)
    alone = study_from_dict(
        {**STUDY, "estimators": STUDY["estimators"][:1], "controllers": STUDY["controllers"][:1]}
    )
    same = execute_run(RunSpec(alone, 0, 0)).series["ekf/paper"]
    for key in ("T_mean_C", "u_C", "T_true_C"):
        assert (same[key] == res.series["ekf/paper"][key]).all()


def test_the_setting_round_trips_and_is_recorded_only_where_given() -> None:
    study = study_from_dict(STUDY)
    again = study_from_dict(tomllib.loads(study_toml(study)))
    assert [c.estimators for c in again.controllers] == [("ekf",), ("ekf", "ol"), ()]
    assert again.fingerprint() == study.fingerprint()
    records = study.to_dict()["controllers"]
    assert records[0]["estimators"] == ["ekf"] and "estimators" not in records[2]
    everywhere = {**STUDY, "controllers": [{"name": "paper"}]}
    listed = {**STUDY, "controllers": [{"name": "paper", "estimators": ["ekf", "ukf", "ol"]}]}
    # the same rows, but a different request: a directory of one does not resume the other
    labels = [r.label for r in study_from_dict(everywhere).rows()]
    assert labels == [r.label for r in study_from_dict(listed).rows()]
    assert study_from_dict(everywhere).fingerprint() != study_from_dict(listed).fingerprint()


def test_one_label_may_be_given_as_text() -> None:
    assert ControllerSpec(name="paper", estimators="ekf").estimators == ("ekf",)


@pytest.mark.parametrize(
    ("controller", "message"),
    [
        ({"name": "paper", "estimators": ["pf"]}, "names estimator 'pf', which the study"),
        ({"name": "governor", "estimators": ["ekf"]}, "acts on no estimator"),
        ({"name": "paper", "estimators": [1]}, "list of estimator labels"),
        ({"name": "paper", "estimators": [""]}, "list of estimator labels"),
        ({"name": "paper", "estimators": {"ekf": True}}, "list of estimator labels"),
        ({"name": "paper", "estimator": ["ekf"]}, "unknown key 'estimator'"),
    ],
)
def test_a_bad_list_is_one_error(controller, message) -> None:
    with pytest.raises(ConfigError) as info:
        study_from_dict({**STUDY, "controllers": [controller]})
    assert message in str(info.value) and "\n" not in str(info.value)


def test_an_estimator_no_controller_runs_over_is_an_error() -> None:
    only_ekf = [{"name": "paper", "estimators": ["ekf"]}, {"name": "governor"}]
    with pytest.raises(ConfigError, match="estimator 'ukf' runs with no controller"):
        study_from_dict({**STUDY, "controllers": only_ekf})


def test_estimators_take_no_estimators_key() -> None:
    entry = {"name": "ekf", "estimators": ["ukf"]}
    with pytest.raises(ConfigError, match="unknown key 'estimators' in estimators"):
        study_from_dict({**STUDY, "estimators": [entry]})
