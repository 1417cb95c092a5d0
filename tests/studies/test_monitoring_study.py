"""A study under the errors of real monitoring: what reaches the truth, the sensor and bayes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from studies.config import study_from_dict
from studies.runs import execute_run, make_specs

STEPS = 80


def _study(**measurement):
    return study_from_dict(
        {
            "name": "monitoring",
            "runs": 1,
            "steps": STEPS,
            "plant": {"dim": 1, "cells_x": 60},
            "prior": {"truth_from_prior": False},
            "measurement": measurement,
            "conditions": [
                {"name": "nominal"},
                {
                    "name": "perfused",
                    "errors": [{"model": "perfusion", "perfusion_kg_per_m3_s": 8}],
                },
                {
                    "name": "imaging",
                    "errors": [{"model": "timing", "frame_interval_s": 4, "latency_s": 3}],
                },
                {
                    "name": "faint",
                    "errors": [
                        {"model": "detection_floor", "floor_min": 0.5, "noise_std_min": 0.01}
                    ],
                },
            ],
            "estimators": ["ekf", "ukf"],
        }
    )


@pytest.fixture(scope="module")
def runs():
    return {spec.condition.name: execute_run(spec) for spec in make_specs(_study())}


def test_perfusion_cools_the_truth_and_leaves_the_sensor_alone(runs) -> None:
    nominal, perfused = runs["nominal"].series["ekf"], runs["perfused"].series["ekf"]
    assert nominal["T_true_C"][0] == perfused["T_true_C"][0]
    assert np.max(nominal["T_true_C"]) - np.max(perfused["T_true_C"]) > 1.0
    # the estimators' model knows no perfusion: it over-predicts what the tissue does
    assert runs["perfused"].metrics["ekf"]["bias_before_stop_C"] > 0.0


def test_an_imaging_sensor_delivers_a_frame_every_4_s_3_s_late(runs) -> None:
    y = runs["imaging"].series["ekf"]["y_cem_min"]
    arrived = np.flatnonzero(np.isfinite(y))
    assert list(arrived) == list(range(3, STEPS + 1, 4))
    cem = runs["imaging"].series["ekf"]["cem_true_min"]
    np.testing.assert_array_equal(y[arrived] == 0.0, cem[arrived - 3] == 0.0)
    # bayes, and both filters, run on the sparse late readings
    for label in ("ekf", "ukf", "bayes"):
        assert np.isfinite(runs["imaging"].series[label]["T_mean_C"]).all()


def test_a_detection_floor_hides_the_dose_until_it_is_visible(runs) -> None:
    s = runs["faint"].series["ekf"]
    seen = np.isfinite(s["y_cem_min"])
    assert not seen[s["cem_true_min"] < 0.4].any()
    assert seen[s["cem_true_min"] > 0.6].all()


def test_late_readings_on_arrival_change_the_estimates_not_the_truth(runs) -> None:
    study = _study(late="on_arrival")
    spec = next(s for s in make_specs(study) if s.condition.name == "imaging")
    late = execute_run(spec)
    own = runs["imaging"]
    for key in ("T_true_C", "y_cem_min"):
        np.testing.assert_array_equal(late.series["ekf"][key], own.series["ekf"][key])
    assert np.max(np.abs(late.series["ekf"]["T_mean_C"] - own.series["ekf"]["T_mean_C"])) > 1e-3
    assert dataclasses.replace(study.measurement, late="own_time") == _study().measurement
