"""A study whose estimators estimate the sensor's shift jointly: wiring, prior, outputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import StateLayout
from nss import load_dynamics
from plant.errors import ConfigError
from studies.config import study_from_dict
from studies.outputs import runs_csv
from studies.runs import RunSpec, _measurement, _prior, execute_run, run_dynamics

STUDY = {
    "name": "joint",
    "kind": "closed_loop",
    "runs": 1,
    "steps": 200,
    "seed": 3,
    "model": "paper",
    "plant": {"dim": 1, "cells_x": 30},
    "measurement": {"estimate_shift": True, "shift_walk_std": 1e-3},
    "prior": {"sensor_shift_halfwidth": 0.45, "d_alpha_halfwidth": 0.15},
    "stop": {"rules": ["paper"]},
    "conditions": [{"shift": 0.3, "random_halfwidth": 0.2, "protocol": "constant:70"}],
    "estimators": ["ekf"],
}


def test_the_shift_is_a_state_with_the_priors_spread_and_the_sensor_uses_it() -> None:
    study = study_from_dict(STUDY)
    dyn = run_dynamics(study)
    layout = StateLayout.of(dyn)
    assert layout.names[-1] == "sensor_shift" and layout.group("parameters") == ("sensor_shift",)
    prior = _prior(study, layout)
    i = layout.index("sensor_shift")
    assert prior.mean[i] == 0.0 and prior.cov[i, i] == pytest.approx(0.45**2 / 3, rel=1e-15)
    assert _measurement(study, layout).shift_index == i
    Q = dyn.process_noise(prior.mean, 50.0)
    assert Q[i, i] == pytest.approx(1e-6, rel=1e-12) and not Q[i, :i].any()
    plain = study_from_dict({**STUDY, "measurement": {}})
    assert "sensor_shift" not in StateLayout.of(run_dynamics(plain)).names
    assert _measurement(plain, StateLayout.of(run_dynamics(plain))).shift_index is None


def test_runs_report_the_parameter_posterior_at_the_stop_and_the_end() -> None:
    study = study_from_dict(STUDY)
    res = execute_run(RunSpec(study, 0, 0))
    m = res.metrics["ekf/paper"]
    x_mean, x_std = res.series["ekf/paper"]["x_mean"], res.series["ekf/paper"]["x_std"]
    k = int(m["stop_time_s"])  # dt = 1 s
    assert 0 < k < 200
    assert (
        m["sensor_shift_mean_stop"] == x_mean[k, -1] and m["sensor_shift_std_end"] == x_std[-1, -1]
    )
    # the dose alone confounds a shift with temperature: the sd shrinks, but stays wide
    assert m["sensor_shift_std_end"] < math.sqrt(0.45**2 / 3)
    assert math.isnan(res.metrics["oracle"]["sensor_shift_mean_end"])
    header = runs_csv([res]).splitlines()[0].split(",")
    for col in ("sensor_shift_mean_stop", "sensor_shift_std_stop", "sensor_shift_mean_end"):
        assert col in header
    assert np.isfinite(x_mean).all()


@pytest.mark.parametrize(
    ("section", "values", "message"),
    [
        ("prior", {"d_R_halfwidth": 1.0}, "[prior] d_R_halfwidth must be < 1"),
        ("prior", {"sensor_shift_halfwidth": -0.1}, "sensor_shift_halfwidth"),
        ("measurement", {"estimate_shift": "yes"}, "estimate_shift must be true or false"),
        ("measurement", {"shift_walk_std": -1.0}, "shift_walk_std"),
        ("prior", {"estimate_body_offset": 1}, "estimate_body_offset must be true or false"),
        ("prior", {"body_walk_std_C": float("nan")}, "body_walk_std_C"),
    ],
)
def test_bad_joint_settings_are_one_error(section, values, message) -> None:
    with pytest.raises(ConfigError) as info:
        study_from_dict({**STUDY, section: values})
    assert message in str(info.value) and "\n" not in str(info.value)


def test_new_settings_change_the_fingerprint_only_once_used() -> None:
    base = {k: v for k, v in STUDY.items() if k not in ("measurement", "prior")}
    plain = study_from_dict(base).fingerprint()
    defaults = {"estimate_shift": False, "shift_walk_std": 1e-4}
    assert study_from_dict({**base, "measurement": defaults}).fingerprint() == plain
    assert study_from_dict({**base, "prior": {"d_R_halfwidth": 0.3}}).fingerprint() == plain
    body_defaults = {"estimate_body_offset": False, "body_walk_std_C": 1e-4}
    assert study_from_dict({**base, "prior": body_defaults}).fingerprint() == plain
    body = study_from_dict({**base, "prior": {"estimate_body_offset": True}})
    assert body.fingerprint() != plain
    assert study_from_dict(STUDY).fingerprint() != plain


def test_the_body_offset_is_a_state_whose_prior_is_the_initial_temperatures() -> None:
    study = study_from_dict(
        {**STUDY, "prior": {"estimate_body_offset": True, "T_std_C": 0.4, "body_walk_std_C": 2e-3}}
    )
    layout = StateLayout.of(run_dynamics(study))
    assert layout.group("parameters") == ("body_offset_C", "sensor_shift")
    prior = _prior(study, layout)
    iT, iB = layout.index("T_C"), layout.index("body_offset_C")
    assert prior.mean[iB] == 0.0 and prior.mean[iT] == 37.0
    assert prior.cov[iB, iB] == pytest.approx(0.16) and prior.cov[iT, iB] == pytest.approx(0.16)
    # T and the offset move together: corr 1 up to the small own variance of T
    assert prior.cov[iT, iB] / math.sqrt(prior.cov[iT, iT] * prior.cov[iB, iB]) > 0.9999
    np.linalg.cholesky(prior.cov)
    Q = run_dynamics(study).process_noise(prior.mean, 50.0)
    assert Q[iB, iB] == pytest.approx(4e-6, rel=1e-12)

    res = execute_run(RunSpec(study, 0, 0))
    m = res.metrics["ekf/paper"]
    assert res.truth["body_offset_C"] == pytest.approx(res.truth["T0_C"] - 37.0, abs=1e-12)
    assert m["body_offset_C_std_end"] < 0.4
    header = runs_csv([res]).splitlines()[0].split(",")
    assert {"body_offset_C_mean_end", "true_body_offset_C"} <= set(header)


def test_every_estimator_runs_over_the_body_offset_and_the_shift() -> None:
    """The five filters over parametric + body offset + shift: finite, the offset learned."""
    study = study_from_dict(
        {
            **STUDY,
            "kind": "open_loop",
            "bayes": False,
            "model": "parametric",
            "steps": 150,
            "stop": {},
            "prior": {"estimate_body_offset": True},
            "conditions": [{"d_alpha": 0.1, "random_halfwidth": 0.2}],
            "estimators": [
                "ekf",
                "ukf",
                {"name": "pf", "settings": {"n_particles": 300}},
                {"name": "fls", "settings": {"lag_steps": 5}},
                {"name": "mm", "settings": {"points": 3, "grid_states": ["d_R", "sensor_shift"]}},
            ],
        }
    )
    res = execute_run(RunSpec(study, 0, 1))
    for label in ("ekf", "ukf", "pf", "fls", "mm"):
        x_mean = res.series[label]["x_mean"]
        # the parametric model's states, the shift and the body offset
        assert x_mean.shape[1] == load_dynamics("parametric").dim + 2, label
        assert np.isfinite(x_mean).all(), label
        m = res.metrics[label]
        assert m["body_offset_C_std_end"] < 0.5, label  # the prior's sd, narrowed
        assert m["max_err_after_stop_C"] < 1.0, label
