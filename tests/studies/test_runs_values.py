"""One Monte Carlo run rebuilt from its parts: plant truth, sensor, estimators, stops, metrics.

Each check recomputes what :func:`studies.runs.execute_run` should give by another
route (the FEM simulated directly, the sensor sampled from the run's stream, the
estimators replayed step by step, the stop rules re-evaluated) and compares.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import numpy as np
import pytest

from control import ORACLE, ControlContext, ProtocolPlayback, SimulationRecord, simulate
from control.forecast import paper_rule, predictive_rule
from estimators import Gaussian, StateLayout, create
from plant import BRAIN, CemMeasurement, CemSensor, Domain, PlantConfig
from plant.bioheat import simulate as fem_simulate
from plant.dose import CemParameters, cumulative_cem43
from plant.protocols import parse as parse_protocol
from plant.sensors import SampledSensor
from plant.target import TargetPlant
from studies.config import PriorSpec, study_from_dict
from studies.metrics import RunSeries, run_metrics
from studies.runs import (
    PROFILE_DEPTHS_M,
    RunSpec,
    _arrays,
    _measurement,
    _prior,
    execute_run,
    make_specs,
    study_plant,
    study_truth,
)
from studies.wiring import build_dynamics

DEPTH_M = 0.004
COND = {
    "d_alpha": 0.1,
    "d_R": 0.2,
    "random_halfwidth": 0.2,
    "shift": 0.05,
    "noise": "gaussian",
    "dropout_prob": 0.1,
    "protocol": "step-off:30",
}
OPEN = {
    "name": "open",
    "runs": 2,
    "steps": 40,
    "seed": 11,
    "model": "paper",
    "q_scale": 2.0,
    "latent_std": 0.02,
    "eval_until_s": 25.0,
    "plant": {"dim": 1, "cells_x": 60, "depth_m": DEPTH_M},
    "prior": {"T_std_C": 0.3, "cem_std_min": 0.02},
    "measurement": {"rel_std": 0.1, "floor_min": 0.01},
    "conditions": [{"name": "first"}, COND],
    "bayes": False,  # the reference row: tests/studies/test_bayes_row.py
    "estimators": [
        {"name": "ekf"},
        {"name": "pf", "label": "pf-small", "settings": {"n_particles": 40}},
    ],
}
STOP = {"horizon_s": 12.0, "cem_target_min": 0.0, "T_limit_C": 46.0, "buffer_C": 1.5}
CLOSED = {
    "name": "closed",
    "kind": "closed_loop",
    "runs": 1,
    "steps": 90,
    "seed": 5,
    "model": "paper",
    "q_scale": 2.0,
    "latent_std": 0.02,
    "plant": {"dim": 1, "cells_x": 60, "depth_m": DEPTH_M},
    "stop": {**STOP, "margin_C": 1.0, "z": 1.5},
    "conditions": [{"random_halfwidth": 0.2, "d_alpha": 0.1, "d_R": 0.2}],
    "estimators": [{"name": "ekf", "settings": {"iterations": 2}}],
}


def _study(raw: dict, **changes):
    return study_from_dict({**raw, **changes})


def _truth_plant(study, cond, T0_C: float = BRAIN.T_blood_C) -> PlantConfig:
    """The condition's plant for a body (tissue and blood) at ``T0_C``."""
    return PlantConfig(
        domain=Domain(dim=study.plant.dim, cells_x=study.plant.cells_x),
        tissue=dataclasses.replace(BRAIN, T_blood_C=T0_C).with_errors(cond.d_alpha),
        cem=CemParameters().with_errors(cond.d_R),
    )


def _T0(spec: RunSpec) -> float:
    """The run's body temperature, drawn by hand from the prior on stream (3, 0)."""
    offset = np.random.default_rng(spec.seed(3, 0)).normal(0.0, spec.study.prior.T_std_C)
    return BRAIN.T_blood_C + offset


def _truth_T(study, cond, u_steps: np.ndarray, T0_C: float) -> np.ndarray:
    """The temperature at the readout depth under inputs ``u`` (K,) of a body at ``T0_C``,
    by the FEM solved from that body's uniform field."""
    plant = _truth_plant(study, cond, T0_C)
    return fem_simulate(u_steps, plant.operator(), (study.plant.depth_m,))[0, :, 0]


def _factors(spec: RunSpec) -> np.ndarray:
    c = spec.condition
    sensor = CemSensor(
        random_halfwidth=c.random_halfwidth,
        shift=c.shift,
        noise=c.noise,
        dropout_prob=c.dropout_prob,
    )
    return sensor.sample(np.ones(spec.study.steps + 1), np.random.default_rng(spec.seed(0)))


def _replica(spec: RunSpec, label: str, name: str, settings: dict):
    study = spec.study
    meas = CemMeasurement(rel_std=study.measurement.rel_std, floor_min=study.measurement.floor_min)
    rng = np.random.default_rng(spec.seed(1, zlib.crc32(label.encode())))
    dyn = build_dynamics(study.model, study.q_scale, study.latent_std)
    return create(name, dyn, meas, settings, rng), dyn


def _prior_by_hand(study, dim: int) -> Gaussian:
    var = np.full(dim, 1e-6)
    var[0], var[1] = study.prior.T_std_C**2, study.prior.cem_std_min**2
    mean = np.zeros(dim)
    mean[0] = BRAIN.T_blood_C
    return Gaussian(mean, np.diag(var))


def _metrics_by_hand(t, arrays, stop_index, limit) -> dict:
    return run_metrics(
        RunSeries(
            t,
            arrays["T_true_C"],
            arrays["cem_true_min"],
            arrays["T_mean_C"],
            arrays["cem_mean_min"],
            arrays["cov"],
            arrays["nis"],
            stop_index,
            limit,
        )
    )


#: Metrics of a stop's forecast (NaN unless a predictive stop made one; tested in
#: tests/control/test_stop_decision.py).
_FORECAST = {"forecast_peak_C", "forecast_peak_std_C", "forecast_band_holds"}


def _control_by_hand(arrays, target_min: float, dt_s: float = 1.0) -> dict:
    """Closed loop: ablated and when, step by step; no solver times without a planner."""
    target_min = target_min or 70.0  # no necrosis feedback: the ablation threshold
    first = next((k for k, c in enumerate(arrays["cem_true_min"]) if c >= target_min), None)
    return {
        "ablated": 0.0 if first is None else 1.0,
        "time_to_ablation_s": math.nan if first is None else first * dt_s,
        "median_solve_ms": math.nan,
        "worst_solve_ms": math.nan,
    }


def _assert_metrics(got: dict, expected: dict) -> None:
    assert set(got) == {*expected, "stop_reason", *_FORECAST}
    for k, v in expected.items():
        assert got[k] == pytest.approx(v, rel=1e-12, nan_ok=True), k


@pytest.fixture(scope="module")
def open_study():
    return _study(OPEN)


# Results are computed per test, not per module: mutmut credits the functions a
# fixture calls to the first test that uses it, and runs only that test on a mutant.
@pytest.fixture
def open_result(open_study):
    return execute_run(RunSpec(open_study, 1, 1))


@pytest.fixture(scope="module")
def closed_study():
    return _study(CLOSED)


@pytest.fixture
def closed_result(closed_study):
    return execute_run(RunSpec(closed_study, 0, 0))


# ------------------------------------------------------------------ the pieces
def test_specs_are_condition_major_and_seeded_by_position(open_study) -> None:
    specs = make_specs(open_study)
    assert [(s.condition_index, s.run_index) for s in specs] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert all(s.study is open_study for s in specs)
    assert specs[2].condition.name == open_study.conditions[1].name
    seq = specs[3].seed(4, 9)
    assert seq.entropy == 11 and seq.spawn_key == (1, 1, 4, 9)


def test_plant_of_a_condition_carries_its_errors(open_study) -> None:
    cond = open_study.conditions[1]
    p = study_plant(open_study, cond)
    assert p.domain == Domain(dim=1, cells_x=60)
    assert p.tissue == BRAIN.with_errors(0.1)
    assert p.cem == CemParameters().with_errors(0.2)
    assert p.cem.R_high == pytest.approx(0.6)
    _, law = study_truth(open_study, cond)
    assert law == CemSensor(random_halfwidth=0.2, shift=0.05, noise="gaussian", dropout_prob=0.1)


_LAYOUT = StateLayout.from_groups({"physical": ("T_C", "CEM_min"), "latent": ("z_1", "z_2")})


def test_prior_is_body_temperature_and_no_dose() -> None:
    study = _study(OPEN, prior={"T_std_C": 0.3, "cem_std_min": 0.02})
    g = _prior(study, _LAYOUT)
    np.testing.assert_array_equal(g.mean, [BRAIN.T_blood_C, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(g.cov, np.diag([0.09, 0.0004, 1e-6, 1e-6]), rtol=1e-15)
    assert study.prior == PriorSpec(T_std_C=0.3, cem_std_min=0.02)


def test_prior_is_found_by_name_and_parameters_get_their_own_spread() -> None:
    prior = {"T_std_C": 0.3, "cem_std_min": 0.02, "parameter_std": 0.25, "d_alpha_halfwidth": 0.6}
    study = _study(OPEN, prior=prior)
    layout = StateLayout.from_groups(
        {"latent": ("z_1",), "physical": ("CEM_min", "T_C"), "parameters": ("d_alpha", "k", "d_R")}
    )
    g = _prior(study, layout)
    np.testing.assert_array_equal(g.mean, [0.0, 0.0, BRAIN.T_blood_C, 0.0, 0.0, 0.0])
    # d_alpha and d_R by name (uniform within +- halfwidth: variance h^2 / 3), k by the default
    expected = [1e-6, 0.0004, 0.09, 0.36 / 3, 0.0625, 0.09 / 3]
    np.testing.assert_allclose(g.cov, np.diag(expected), rtol=1e-14)


def test_measurement_model_comes_from_the_study(open_study) -> None:
    assert _measurement(open_study, _LAYOUT) == CemMeasurement(rel_std=0.1, floor_min=0.01)
    moved = StateLayout.from_groups({"physical": ("T_C", "z", "CEM_min")})
    assert _measurement(open_study, moved).dose_index == 2


def test_sensor_factors_are_the_conditions_sensor_on_stream_zero(open_study) -> None:
    spec = RunSpec(open_study, 1, 1)
    _, law = study_truth(open_study, spec.condition)
    f = SampledSensor(law, open_study.steps, np.random.default_rng(spec.seed(0))).factors
    np.testing.assert_array_equal(f, _factors(spec))
    assert f.shape == (41,) and np.isnan(f).any()


def _record(mean, cov) -> SimulationRecord:
    K1 = 4
    return SimulationRecord(
        t_s=np.arange(K1, dtype=float),
        u_C=np.full(K1, 50.0),
        T_true_C=np.linspace(37.0, 40.0, K1),
        cem_true_min=np.linspace(0.0, 0.3, K1),
        y=np.array([[0.0], [0.1], [np.nan], [0.3]]),
        mean=mean,
        cov=cov,
        nis=np.array([np.nan, 0.7, np.nan, 1.5]),
        state_names=("z", "CEM_min", "T_C") if mean is not None else (),
        stop_index=None,
        stop_reason="none",
    )


def test_arrays_read_T_and_CEM_by_name_and_keep_every_state() -> None:
    layout = StateLayout.from_groups({"latent": ("z",), "physical": ("CEM_min", "T_C")})
    cov1 = np.array([[9.0, 0.0, 0.3], [0.0, 0.04, 0.01], [0.3, 0.01, 0.25]])
    mean = np.tile([5.0, 2.0, 40.0], (4, 1))
    a = _arrays(_record(mean, np.tile(cov1, (4, 1, 1))), layout)
    np.testing.assert_array_equal(a["T_mean_C"], [40.0] * 4)
    np.testing.assert_array_equal(a["cem_mean_min"], [2.0] * 4)
    np.testing.assert_allclose(a["T_std_C"], [0.5] * 4, rtol=1e-15)
    np.testing.assert_allclose(a["cem_std_min"], [0.2] * 4, rtol=1e-15)
    np.testing.assert_array_equal(a["cov"][1], [[0.25, 0.01], [0.01, 0.04]])
    np.testing.assert_array_equal(a["x_mean"], mean)
    np.testing.assert_allclose(a["x_std"][2], [3.0, 0.2, 0.5], rtol=1e-15)
    np.testing.assert_array_equal(a["y_cem_min"], [0.0, 0.1, np.nan, 0.3])
    assert a["nis"][1] == 0.7 and math.isnan(a["nis"][2])
    assert "profile_C" not in a


def test_arrays_without_an_estimator_are_the_truth_known_exactly() -> None:
    a = _arrays(_record(None, None), None)
    np.testing.assert_array_equal(a["T_mean_C"], np.linspace(37.0, 40.0, 4))
    np.testing.assert_array_equal(a["cem_std_min"], np.zeros(4))
    assert a["x_mean"].shape == (4, 0) and a["cov"].shape == (4, 2, 2)


def test_simulation_runs_the_estimator_from_the_prior_and_skips_y0(open_study) -> None:
    spec = RunSpec(open_study, 0, 0)
    est, dyn = _replica(spec, "x", "ekf", {})
    twin, _ = _replica(spec, "x", "ekf", {})
    prior = _prior_by_hand(open_study, dyn.dim)
    K = open_study.steps
    plan = np.linspace(37.0, 70.0, K + 1)
    plant = TargetPlant(study_plant(open_study, spec.condition), K, DEPTH_M)
    law = CemSensor(random_halfwidth=0.2)
    sensor = SampledSensor(law, K, np.random.default_rng(3))
    est.reset(Gaussian(prior.mean + 1.0, 2.0 * prior.cov))
    est.step(70.0, 1.0)  # state left over from before: the simulation starts from the prior
    playback = ProtocolPlayback(ControlContext(dt_s=1.0, steps=K, dynamics=dyn, plan_C=plan))
    rec = simulate(plant, sensor, est, playback, K, np.random.default_rng(0), prior=prior)
    np.testing.assert_array_equal(rec.u_C, plan)
    twin.reset(prior)
    traj = twin.run(plan[:K, None], rec.y[1:])
    np.testing.assert_array_equal(rec.mean, traj.means)
    np.testing.assert_array_equal(rec.cov, traj.covs)
    np.testing.assert_array_equal(rec.nis, traj.nis)
    assert rec.mean[0, 0] == BRAIN.T_blood_C and rec.stop_index is None
    np.testing.assert_array_equal(rec.y[:, 0], rec.cem_true_min * sensor.factors)


def test_open_loop_truth_is_the_plant_under_the_protocol(open_study, open_result) -> None:
    cond = open_study.conditions[1]
    K = open_study.steps
    assert (open_result.condition, open_result.run) == (cond.name, 1)
    np.testing.assert_array_equal(open_result.t_s, np.arange(K + 1) * 1.0)
    u = parse_protocol(cond.protocol).values(K + 1, 1.0)
    T0 = _T0(RunSpec(open_study, 1, 1))
    assert abs(T0 - BRAIN.T_blood_C) > 0.01  # drawn, not the prior mean
    T = _truth_T(open_study, cond, u[:K], T0)
    cem = cumulative_cem43(T, 1.0, CemParameters().with_errors(0.2))
    y = cem * _factors(RunSpec(open_study, 1, 1))
    assert list(open_result.series) == ["ekf", "pf-small"]
    for arrays in open_result.series.values():
        np.testing.assert_array_equal(arrays["u_C"], u)
        np.testing.assert_allclose(arrays["T_true_C"], T, rtol=1e-10)
        np.testing.assert_allclose(arrays["cem_true_min"], cem, rtol=1e-8, atol=1e-15)
        np.testing.assert_allclose(arrays["y_cem_min"], y, rtol=1e-8, atol=1e-15)
    assert T.max() > 40.0  # it heats
    for arrays in open_result.series.values():
        assert arrays["T_true_C"][0] == pytest.approx(T0, abs=1e-12)  # the drawn initial state
    assert open_result.truth == pytest.approx(
        {"T0_C": T0, "d_alpha": 0.1, "d_R": 0.2, "shift": 0.05, "body_offset_C": T0 - 37.0},
        abs=1e-12,
    )


def test_open_loop_estimators_see_the_runs_measurements(open_study, open_result) -> None:
    spec = RunSpec(open_study, 1, 1)
    K = open_study.steps
    for e in open_study.estimators:
        arrays = open_result.series[e.label]
        est, dyn = _replica(spec, e.label, e.name, e.settings_dict)
        est.reset(_prior_by_hand(open_study, dyn.dim))
        traj = est.run(arrays["u_C"][:K, None], arrays["y_cem_min"][1:, None])
        np.testing.assert_array_equal(arrays["T_mean_C"], traj.means[:, 0])
        np.testing.assert_array_equal(arrays["cem_mean_min"], traj.means[:, 1])
        np.testing.assert_array_equal(arrays["cov"], traj.covs[:, :2, :2])
        np.testing.assert_array_equal(arrays["nis"], traj.nis)
        assert np.isfinite(traj.nis).sum() > 20


def test_open_loop_metrics_use_the_evaluation_window(open_study, open_result) -> None:
    t = open_result.t_s
    none_reason = {m["stop_reason"] for m in open_result.metrics.values()}
    assert len(none_reason) == 1
    for label, arrays in open_result.series.items():
        m = open_result.metrics[label]
        _assert_metrics(m, _metrics_by_hand(t, arrays, 25, open_study.stop.T_limit_C))
        assert m["stop_time_s"] == 25.0  # the last sample at or before 25 s


def test_open_loop_limit_is_the_studys(open_study) -> None:
    hot = _study(OPEN, stop={"T_limit_C": 39.0})
    res = execute_run(RunSpec(hot, 0, 0))
    for label, arrays in res.series.items():
        _assert_metrics(res.metrics[label], _metrics_by_hand(res.t_s, arrays, 25, 39.0))
        assert res.metrics[label]["exceeded_limit"] == 1.0


# ----------------------------------------------------------------- closed loop
def _check_rollout(study, cond, arrays, stop_index, T0_C: float) -> None:
    """u is the level until the stop and off after it; T, CEM and y follow from u."""
    K, level = study.steps, study.stop.level_C
    u = arrays["u_C"]
    assert u.dtype == np.float64 and u.shape == (K + 1,)
    assert stop_index is not None and 1 <= stop_index < K
    np.testing.assert_array_equal(u[:stop_index], level)
    np.testing.assert_array_equal(u[stop_index:], 37.0)
    T = _truth_T(study, cond, u[:K], T0_C)
    np.testing.assert_allclose(arrays["T_true_C"], T, rtol=1e-10)
    assert arrays["T_true_C"][0] == pytest.approx(T0_C, abs=1e-12)  # the initial state
    np.testing.assert_allclose(
        arrays["cem_true_min"],
        cumulative_cem43(T, 1.0, CemParameters().with_errors(cond.d_R)),
        rtol=1e-8,
        atol=1e-15,
    )


def _oracle_would_stop(study, cond, k: int, T0_C: float) -> bool:
    """At step k (T[k+1] known): would one more step at the level, then off, reach the limit?"""
    horizon = round(study.stop.horizon_s)
    u = np.array([study.stop.level_C] * (k + 2) + [37.0] * horizon)
    return bool(_truth_T(study, cond, u, T0_C)[k + 2 :].max() >= study.stop.T_limit_C)


def test_closed_loop_labels_and_shared_sensor(closed_study, closed_result) -> None:
    assert list(closed_result.series) == [ORACLE, "ekf/paper", "ekf/predictive"]
    assert list(closed_result.metrics) == list(closed_result.series)
    spec = RunSpec(closed_study, 0, 0)
    f = _factors(spec)
    for arrays in closed_result.series.values():
        y = arrays["y_cem_min"]
        assert y[0] == 0.0
        np.testing.assert_allclose(y[1:], arrays["cem_true_min"][1:] * f[1:], rtol=1e-12)
    np.testing.assert_array_equal(closed_result.t_s, np.arange(91) * 1.0)
    assert closed_result.condition == closed_study.conditions[0].name
    assert closed_result.run == 0


def test_closed_loop_oracle_stops_on_the_true_forecast(closed_study, closed_result) -> None:
    cond = closed_study.conditions[0]
    arrays = closed_result.series[ORACLE]
    m = closed_result.metrics[ORACLE]
    s = int(m["stop_time_s"])
    T0 = _T0(RunSpec(closed_study, 0, 0))
    _check_rollout(closed_study, cond, arrays, s, T0)
    assert _oracle_would_stop(closed_study, cond, s - 1, T0)
    assert not _oracle_would_stop(closed_study, cond, s - 2, T0)
    # it stops just in time: the truth stays below the limit
    assert m["peak_T_C"] < closed_study.stop.T_limit_C and m["exceeded_limit"] == 0.0
    # the oracle's "estimate" is the truth, with a negligible covariance and no NIS
    np.testing.assert_array_equal(arrays["T_mean_C"], arrays["T_true_C"])
    np.testing.assert_array_equal(arrays["cem_mean_min"], arrays["cem_true_min"])
    np.testing.assert_array_equal(arrays["T_std_C"], np.zeros(91))
    np.testing.assert_array_equal(arrays["cem_std_min"], np.zeros(91))
    np.testing.assert_array_equal(arrays["cov"], np.tile(np.diag([1e-12, 1e-12]), (91, 1, 1)))
    assert np.isnan(arrays["nis"]).all() and arrays["nis"].shape == (91,)
    target = closed_study.stop.cem_target_min
    _assert_metrics(
        m,
        {
            **_metrics_by_hand(closed_result.t_s, arrays, s, 46.0),
            **_control_by_hand(arrays, target),
        },
    )


def test_closed_loop_controllers_stop_by_their_rule(closed_study, closed_result) -> None:
    cond = closed_study.conditions[0]
    stop = closed_study.stop
    spec = RunSpec(closed_study, 0, 0)
    K = closed_study.steps
    for rule in ("paper", "predictive"):
        label = f"ekf/{rule}"
        arrays = closed_result.series[label]
        m = closed_result.metrics[label]
        s = int(m["stop_time_s"])
        _check_rollout(closed_study, cond, arrays, s, _T0(spec))
        # replay the estimator on the run's inputs and measurements
        est, dyn = _replica(spec, label, "ekf", {"iterations": 2})
        est.reset(_prior_by_hand(closed_study, dyn.dim))
        assert arrays["T_mean_C"][0] == BRAIN.T_blood_C
        assert arrays["cov"][0, 0, 0] == pytest.approx(0.25)
        decisions = []
        for k in range(K):
            g = est.step(np.array([arrays["u_C"][k]]), np.array([arrays["y_cem_min"][k + 1]]))
            assert arrays["T_mean_C"][k + 1] == g.mean[0]
            np.testing.assert_array_equal(arrays["cov"][k + 1], g.cov[:2, :2])
            assert arrays["nis"][k + 1] == pytest.approx(est.last_step.nis, nan_ok=True)
            if rule == "paper":
                decisions.append(paper_rule(g.mean[0], stop.T_limit_C, stop.buffer_C))
            elif k < s:  # the forecast is costly: only up to the stop
                decisions.append(
                    predictive_rule(
                        dyn,
                        g,
                        u_now_C=stop.level_C,
                        T_limit_C=stop.T_limit_C,
                        margin_C=stop.margin_C,
                        z=stop.z,
                        horizon_steps=round(stop.horizon_s),
                    )[0]
                )
        assert decisions.index(True) + 1 == s, rule
        expected = _metrics_by_hand(closed_result.t_s, arrays, s, stop.T_limit_C)
        _assert_metrics(m, {**expected, **_control_by_hand(arrays, stop.cem_target_min)})


def test_closed_loop_stop_reasons_tell_temperature_from_necrosis(closed_study, closed_result):
    # the dose at the measurement just before the earliest temperature stop
    first = min(int(m["stop_time_s"]) for m in closed_result.metrics.values())
    y = closed_result.series[ORACLE]["y_cem_min"]
    target = float(np.max(y[1 : first - 3]))
    k_hit = int(np.argmax(y[1 : first - 3])) + 1
    nec = execute_run(RunSpec(_study(CLOSED, stop={**STOP, "cem_target_min": target}), 0, 0))
    temperature = {m["stop_reason"] for m in closed_result.metrics.values()}
    necrosis = {m["stop_reason"] for m in nec.metrics.values()}
    assert len(temperature) == 1 and len(necrosis) == 1 and temperature != necrosis
    for label, arrays in nec.series.items():
        # every controller stops at the first measurement that reaches the target
        assert nec.metrics[label]["stop_time_s"] == k_hit, label
        np.testing.assert_array_equal(arrays["u_C"][k_hit:], 37.0)
    # the open loop has neither reason
    open_reason = execute_run(RunSpec(_study(OPEN), 0, 0)).metrics["ekf"]["stop_reason"]
    assert open_reason not in temperature | necrosis


def test_closed_loop_without_a_stop_keeps_the_level_to_the_end() -> None:
    short = _study(CLOSED, steps=20)
    res = execute_run(RunSpec(short, 0, 0))
    open_reason = execute_run(RunSpec(_study(OPEN), 0, 0)).metrics["ekf"]["stop_reason"]
    for label, arrays in res.series.items():
        np.testing.assert_array_equal(arrays["u_C"], np.full(21, 70.0))
        m = res.metrics[label]
        assert math.isnan(m["stop_time_s"]), label
        assert m["stop_reason"] == open_reason, label


def test_the_first_row_of_a_representative_run_reads_the_depth_profile(closed_study) -> None:
    result = execute_run(RunSpec(closed_study, 0, 0))
    first, *rest = result.series.values()
    profile = first["profile_C"]
    assert profile.shape == (first["T_true_C"].size, len(PROFILE_DEPTHS_M))
    # The profile's 4 mm column is the target itself (the same plant, another readout).
    i = int(np.argmin(np.abs(np.asarray(PROFILE_DEPTHS_M) - DEPTH_M)))
    assert PROFILE_DEPTHS_M[i] == pytest.approx(DEPTH_M)
    np.testing.assert_allclose(profile[:, i], first["T_true_C"], rtol=0, atol=1e-9)
    # Deeper tissue heats later and less; the surface follows the input.
    np.testing.assert_allclose(profile[1:, 0], first["u_C"][:-1], atol=1e-6)
    assert all("profile_C" not in s for s in rest)
    later = execute_run(RunSpec(closed_study.with_runs(5), 0, 4))
    assert all("profile_C" not in s for s in later.series.values())


def test_the_plant_runs_as_far_as_the_longest_forecast_of_any_controller() -> None:
    from studies.runs import _horizon_steps

    raw = {**CLOSED, "stop": {**STOP, "horizon_s": 12.0}}
    assert _horizon_steps(_study(raw), 1.0) == 12
    assert _horizon_steps(_study(raw), 2.0) == 6
    longer = {**raw, "controllers": [{"name": "oracle", "settings": {"horizon_s": 30.0}}]}
    assert _horizon_steps(_study(longer), 1.0) == 30
    shorter = {**raw, "controllers": [{"name": "predictive", "settings": {"horizon_s": 5.0}}]}
    assert _horizon_steps(_study(shorter), 1.0) == 12  # [stop]'s own 12 s still counts
