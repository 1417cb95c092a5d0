"""Closed-loop runs checked against the plant itself, not against their own bookkeeping.

One closed-loop run (1-D plant, 90 steps, the EKF under the paper and the predictive
rule, plus the oracle) is replayed independently:

- the true temperature series equals a direct FEM simulation of the recorded input;
- the true dose equals :func:`plant.dose.cumulative_cem43` of that temperature
  (the step's mean temperature, not its end sample);
- the input goes off at the first index ``j`` where the rule held on the estimate
  of ``x[j]`` (recorded at ``j``, from ``y[j]``), and ``stop_time_s`` is ``t[j]``;
- the oracle's stop is the last safe one: the truth stays below the limit, and
  one more step at the level would have reached it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from control.forecast import paper_rule, predictive_rule
from estimators import Gaussian, create
from plant import BRAIN, CemMeasurement, CemParameters, Domain, PlantConfig, simulate_at_depth
from plant.dose import cumulative_cem43
from studies.config import Condition, EstimatorSpec, StopRule, StudyConfig
from studies.runs import ORACLE, RunSpec, execute_run
from studies.wiring import assumed_dynamics

OFF = 37.0
COND = Condition(name="table2", d_alpha=0.2, d_R=-0.2, random_halfwidth=0.2, protocol="constant:70")


def _study(stop: StopRule) -> StudyConfig:
    return StudyConfig(
        name="cl",
        kind="closed_loop",
        conditions=(COND,),
        estimators=(EstimatorSpec(name="ekf"),),
        runs=1,
        seed=9,
        steps=90,
        stop=stop,
        plant=dataclasses.replace(StudyConfig(name="x").plant, dim=1, cells_x=100),
    )


STUDIES = {
    # temperature stops (the dose target is out of reach in 90 s)
    "temperature": _study(StopRule(rules=("paper", "predictive"), margin_C=0.3)),
    # necrosis feedback: the measured dose reaches 0.2 min before any temperature stop
    "necrosis": _study(StopRule(rules=("paper",), cem_target_min=0.2)),
}


@pytest.fixture(scope="module", params=list(STUDIES))
def run(request):
    study = STUDIES[request.param]
    return study, execute_run(RunSpec(study, 0, 0))


def _plant(result) -> PlantConfig:
    """The truth of COND, built here from the condition's errors, with the run's body
    temperature (drawn from the prior): the FEM of a warmer or cooler body."""
    tissue = dataclasses.replace(BRAIN, T_blood_C=result.truth["T0_C"])
    return PlantConfig(
        domain=Domain(dim=1, cells_x=100),
        tissue=tissue.with_errors(COND.d_alpha),
        cem=CemParameters().with_errors(COND.d_R),
    )


def _first_off(u: np.ndarray, level: float) -> int:
    off = np.flatnonzero(u == OFF)
    assert off.size > 0, "the run never stopped"
    j = int(off[0])
    assert np.all(u[:j] == level) and np.all(u[j:] == OFF)
    return j


def test_true_temperature_is_the_plant_under_the_recorded_input(run) -> None:
    """Guards the closed-loop truth drifting from the input it records (e.g. a late stop)."""
    study, result = run
    depth = study.plant.depth_m
    for label, s in result.series.items():
        T_direct, _ = simulate_at_depth(s["u_C"][:-1], depth, _plant(result), method="direct")
        np.testing.assert_allclose(s["T_true_C"], T_direct, rtol=0, atol=1e-9, err_msg=label)


def test_true_dose_is_the_cumulative_cem43_of_the_true_temperature(run) -> None:
    """Guards the closed-loop true dose using the step's end sample instead of its mean."""
    _, result = run
    plant = _plant(result)
    for label, s in result.series.items():
        expected = cumulative_cem43(s["T_true_C"], plant.scheme.dt_s, plant.cem)
        np.testing.assert_allclose(s["cem_true_min"], expected, rtol=1e-12, err_msg=label)
        m = result.metrics[label]
        assert m["cem_delivered_min"] == pytest.approx(expected[-1], rel=1e-12)
    assert expected[-1] > 1.0  # a real dose, not the zero tail of the series


def test_input_goes_off_where_the_rule_first_held(run) -> None:
    """Guards the closed-loop stop (input off, stop index, stop time) being a step late."""
    study, result = run
    stop = study.stop
    t = result.t_s
    dynamics = assumed_dynamics(study.model, study.q_scale, study.latent_std)
    horizon = round(stop.horizon_s / _plant(result).scheme.dt_s)
    reasons = set()
    for label, s in result.series.items():
        j_off = _first_off(s["u_C"], stop.level_C)
        m = result.metrics[label]
        assert m["stop_time_s"] == t[j_off], label
        necrosis = s["y_cem_min"] >= stop.cem_target_min
        if label == ORACLE:
            continue  # checked against the plant in the next test
        rule = label.split("/")[1]
        if rule == "paper":
            held = necrosis | (s["T_mean_C"] >= stop.T_limit_C - stop.buffer_C)
            assert (
                paper_rule(s["T_mean_C"][j_off], stop.T_limit_C, stop.buffer_C) or necrosis[j_off]
            )
        else:  # replay the estimator over the recorded inputs and measurements
            held = necrosis.copy()
            est = create(
                "ekf",
                dynamics,
                CemMeasurement(
                    rel_std=study.measurement.rel_std, floor_min=study.measurement.floor_min
                ),
                None,
            )
            mean = np.zeros(dynamics.dim)
            mean[0] = BRAIN.T_blood_C
            var = np.full(dynamics.dim, 1e-6)
            var[0], var[1] = study.prior.T_std_C**2, study.prior.cem_std_min**2
            est.reset(Gaussian(mean, np.diag(var)))
            for k in range(j_off):
                g = est.step(np.array([s["u_C"][k]]), np.array([s["y_cem_min"][k + 1]]))
                assert g.mean[0] == pytest.approx(s["T_mean_C"][k + 1], abs=1e-9)
                held[k + 1] |= predictive_rule(
                    dynamics,
                    g,
                    u_now_C=stop.level_C,
                    T_limit_C=stop.T_limit_C,
                    margin_C=stop.margin_C,
                    z=stop.z,
                    horizon_steps=horizon,
                )[0]
        first = int(np.flatnonzero(held[1:])[0]) + 1  # index 0 is the prior: never a decision
        assert j_off == first, label
        reason = "necrosis" if necrosis[j_off] else "temperature"
        assert m["stop_reason"] == reason, label
        reasons.add(reason)
    assert reasons == ({"temperature"} if stop.cem_target_min > 1.0 else {"necrosis"})


def test_oracle_stop_is_the_last_safe_one(run) -> None:
    """Guards the oracle's stop index against the plant: a step later would reach the limit."""
    study, result = run
    stop = study.stop
    s = result.series[ORACLE]
    j_off = _first_off(s["u_C"], stop.level_C)
    tail = np.full(60, OFF)  # long enough to see the peak after the stop
    u = np.concatenate([s["u_C"][:-1], tail])
    T_now, _ = simulate_at_depth(u, study.plant.depth_m, _plant(result), method="direct")
    u_late = u.copy()
    u_late[j_off] = stop.level_C
    T_late, _ = simulate_at_depth(u_late, study.plant.depth_m, _plant(result), method="direct")
    # the oracle's forecast one step before the stop found this trajectory safe
    assert T_now.max() < stop.T_limit_C
    if s["y_cem_min"][j_off] >= stop.cem_target_min:  # the dose target came first
        assert result.metrics[ORACLE]["stop_reason"] == "necrosis"
    else:  # the forecast at the stop found one more step at the level unsafe
        assert result.metrics[ORACLE]["stop_reason"] == "temperature"
        assert T_late.max() >= stop.T_limit_C
