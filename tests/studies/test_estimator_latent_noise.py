"""An estimator's own latent process noise (``[[estimators]] latent_std``)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from estimators import StateLayout
from plant.errors import ConfigError
from studies.config import EstimatorSpec, study_from_dict
from studies.runs import RunSpec, execute_run, run_dynamics
from studies.study_toml import study_toml

STUDY = {
    "name": "latent",
    "runs": 1,
    "steps": 120,
    "seed": 5,
    "model": "paper",
    "latent_std": 0.004,
    "plant": {"dim": 1, "cells_x": 30},
    "conditions": [{"d_alpha": 0.2, "random_halfwidth": 0.2}],
    "estimators": [
        {"name": "ekf"},
        {"name": "ekf", "label": "ekf-same", "latent_std": 0.004},
        {"name": "ekf", "label": "ekf-wide", "latent_std": 0.03},
    ],
    "bayes": False,
}


def _latent_variances(dynamics) -> np.ndarray:
    layout = StateLayout.of(dynamics)
    Q = dynamics.process_noise(np.r_[40.0, 0.1, np.zeros(dynamics.dim - 2)], 60.0)
    return np.diag(Q)[[layout.index(n) for n in layout.group("latent")]]


def test_the_rows_model_carries_its_own_latent_noise() -> None:
    study = study_from_dict(STUDY)
    base = run_dynamics(study)
    wide = run_dynamics(study, 0.03)
    assert StateLayout.of(wide).names == StateLayout.of(base).names
    # the learned Q's latent part plus the tuning: the difference is the tunings'
    np.testing.assert_allclose(
        _latent_variances(wide) - _latent_variances(base), 0.03**2 - 0.004**2, rtol=1e-9
    )


def test_an_estimator_with_the_studys_value_gives_the_studys_numbers() -> None:
    res = execute_run(RunSpec(study_from_dict(STUDY), 0, 0))
    plain, same, wide = (res.series[k] for k in ("ekf", "ekf-same", "ekf-wide"))
    np.testing.assert_array_equal(same["T_mean_C"], plain["T_mean_C"])
    np.testing.assert_array_equal(same["cov"], plain["cov"])
    # more latent noise: a wider band once the dynamics have spread it
    ratio = wide["cov"][20:, 0, 0] / plain["cov"][20:, 0, 0]
    assert np.median(ratio) > 4.0 and not np.array_equal(wide["T_mean_C"], plain["T_mean_C"])


def test_the_setting_round_trips_and_is_fingerprinted_only_where_given() -> None:
    study = study_from_dict(STUDY)
    again = study_from_dict(tomllib.loads(study_toml(study)))
    assert [e.latent_std for e in again.estimators] == [None, 0.004, 0.03]
    assert again.fingerprint() == study.fingerprint()
    records = study.to_dict()["estimators"]
    assert "latent_std" not in records[0] and records[2]["latent_std"] == 0.03
    without = {**STUDY, "estimators": [{"name": "ekf"}]}
    assert "latent_std" not in study_from_dict(without).to_dict()["estimators"][0]
    other = {
        **STUDY,
        "estimators": [*STUDY["estimators"][:2], {**STUDY["estimators"][2], "latent_std": 0.02}],
    }
    assert study_from_dict(other).fingerprint() != study.fingerprint()


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"name": "ekf", "latent_std": -0.01}, "estimator 'ekf' latent_std"),
        ({"name": "ekf", "latent_std": "wide"}, "estimator 'ekf' latent_std"),
        ({"name": "ekf", "latent_std": float("inf")}, "estimator 'ekf' latent_std"),
        ({"name": "ekf", "label": "x", "latent_std": True}, "estimator 'x' latent_std"),
        ({"name": "ekf", "latent": 0.01}, "unknown key 'latent'"),
    ],
)
def test_a_bad_latent_std_is_one_error(entry, message) -> None:
    with pytest.raises(ConfigError) as info:
        study_from_dict({**STUDY, "estimators": [entry]})
    assert message in str(info.value) and "\n" not in str(info.value)


def test_controllers_take_no_latent_std() -> None:
    closed = {
        **STUDY,
        "kind": "closed_loop",
        "controllers": [{"name": "paper", "latent_std": 0.01}],
    }
    with pytest.raises(ConfigError, match="unknown key 'latent_std' in controllers"):
        study_from_dict(closed)


def test_a_script_may_give_it_too() -> None:
    assert EstimatorSpec(name="pf", latent_std=0.01).latent_std == 0.01
    with pytest.raises(ConfigError, match="latent_std"):
        EstimatorSpec(name="pf", latent_std=-1.0)


def test_the_report_says_which_rows_assume_another_latent_noise() -> None:
    from studies.report import _latent_noise_text

    assert _latent_noise_text(study_from_dict(STUDY)) == (
        "Latent process noise (sd per step): 0.004 (ekf-wide: 0.03)."
    )
    plain = study_from_dict({**STUDY, "estimators": ["ekf"]})
    assert _latent_noise_text(plain) == "Latent process noise (sd per step): 0.004."
