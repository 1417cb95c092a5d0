"""The ``bayes`` stop: the predictive rule on the exact posterior over the plant family."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from control.interfaces import ControlContext
from control.registry import make_controller, needs_estimator, needs_family, only_stops
from plant import CemSensor, Domain, PlantConfig
from plant.errors import ConfigError
from plant.protocols import parse as parse_protocol
from plant.target import TargetPlant
from studies.bayes import BayesGrid, grid_posterior
from studies.bayes_stop import PlantFamily
from studies.config import study_from_dict
from studies.runs import RunSpec, execute_run

NOMINAL = PlantConfig(domain=Domain(dim=1, cells_x=20))
DEPTH_M = 0.003
K = 60
U = parse_protocol("step-off:40").values(K + 1, 1.0)


def _controller(grid: BayesGrid, law: CemSensor, latency: int = 0, **settings: object):
    family = PlantFamily(
        nominal=NOMINAL, depth_m=DEPTH_M, grid=grid, law=law, latency_steps=latency
    )
    context = ControlContext(dt_s=1.0, steps=K, dynamics=None, plan_C=U, family=family)
    return make_controller("bayes", context, settings)


@pytest.mark.parametrize("latency", [0, 3])
def test_its_posterior_is_the_grid_posterior_of_the_same_nodes(latency, rng):
    """Conditioned step by step on the readings of an open-loop run, its weights over
    (d_alpha, delta) give the discrete grid posterior's means of both at every step;
    readings that arrive ``latency`` steps late are those of their acquisition."""
    grid = BayesGrid(
        continuous=False,
        d_alpha_count=5,
        d_R_count=3,
        shift_range=(0.1, 0.1),
        shift_count=1,
        delta_count=7,
    )
    law = CemSensor(random_halfwidth=0.2, noise="gaussian")
    plant = TargetPlant(NOMINAL, K, DEPTH_M, (), 0.3)
    cem = [plant.truth.CEM_min] + [plant.step(float(U[k])).CEM_min for k in range(K)]
    y = np.array(cem) * (1.1 + rng.normal(0.0, law.rel_std, K + 1))
    y[0] = math.nan
    post = grid_posterior(NOMINAL, DEPTH_M, U, y, law, grid)
    # A limit it never reaches: it plays the protocol and conditions on every reading.
    stop = _controller(
        grid, law, latency, T_limit_C=90.0, d_alpha_count=5, d_R_count=3, delta_count=7
    )
    arriving = np.r_[np.full(latency, math.nan), y[: K + 1 - latency]]
    a_nodes, (d_nodes, _) = grid.d_alpha_nodes, grid.delta_nodes()
    checked = 0
    for k in range(K + 1):
        assert stop.act(float(k), None, arriving[k : k + 1]) == U[k]
        w, taken = stop.weights, k - latency  # the posterior given the readings up to `taken`
        if taken >= 20:  # once the dose reads something
            a_mean, d_mean = np.sum(w.sum(axis=1) * a_nodes), np.sum(w.sum(axis=0) * d_nodes)
            assert a_mean == pytest.approx(post.d_alpha_mean[taken], abs=1e-9)
            assert d_mean == pytest.approx(post.delta_mean_C[taken], abs=1e-9)
            checked += 1
    assert checked == K - 19 - latency
    if latency == 0:  # its belief of T and the dose at every step is the posterior's
        b = stop.belief_series()
        np.testing.assert_allclose(b["T_mean_C"], post.T_mean_C, rtol=0, atol=1e-9)
        np.testing.assert_allclose(b["T_std_C"], post.T_std_C, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(b["cem_mean_min"], post.cem_mean_min, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(b["cem_std_min"], post.cem_std_min, rtol=1e-6, atol=1e-9)
        assert b["cov"].shape == (K + 1, 2, 2)
    assert post.d_alpha_std[K] < 0.5 * post.d_alpha_std[20]  # the readings told it something


def _study(**prior: float) -> dict:
    return {
        "name": "bs",
        "kind": "closed_loop",
        "runs": 2,
        "steps": 90,
        "seed": 3,
        "model": "paper",
        "plant": {"dim": 1, "cells_x": 40},
        "prior": prior,
        "controllers": ["oracle", "bayes"],
        "conditions": [{"name": "nominal", "random_halfwidth": 0.2, "protocol": "constant:70"}],
    }


def test_knowing_the_plant_it_stops_where_the_oracle_does():
    """With a prior that is a point at the truth, its forecast is the true peak's."""
    study = study_from_dict(
        _study(T_std_C=0.0, d_alpha_halfwidth=0.0, d_R_halfwidth=0.0, sensor_shift_halfwidth=0.0)
    )
    for run in range(2):
        m = execute_run(RunSpec(study, 0, run)).metrics
        assert m["bayes"]["stop_time_s"] == m["oracle"]["stop_time_s"] > 0
        assert m["bayes"]["cem_delivered_min"] == pytest.approx(
            m["oracle"]["cem_delivered_min"], rel=1e-9
        )
        assert m["bayes"]["forecast_peak_std_C"] == 0.0
        assert m["bayes"]["max_err_C"] == pytest.approx(0.0, abs=1e-9)  # it knows T too
        assert m["bayes"]["forecast_peak_C"] == pytest.approx(
            m["bayes"]["peak_T_after_stop_C"], abs=1e-9
        )


def test_an_uncertain_prior_stops_earlier_than_the_oracle_and_below_the_limit():
    m = execute_run(RunSpec(study_from_dict(_study()), 0, 0)).metrics
    assert m["bayes"]["forecast_peak_std_C"] > 0.01
    assert m["bayes"]["stop_time_s"] < m["oracle"]["stop_time_s"]
    assert m["bayes"]["peak_T_C"] < 46.0
    assert m["bayes"]["forecast_band_holds"] == 1.0
    # Its row is its belief: an error and a band, not the truth's zeros.
    assert 0.0 < m["bayes"]["max_err_before_stop_C"] < 1.0
    assert 0.5 < m["bayes"]["coverage95"] <= 1.0


def test_it_is_a_stop_built_from_the_family_not_the_truth():
    assert only_stops("bayes") and needs_family("bayes") and not needs_estimator("bayes")
    context = ControlContext(dt_s=1.0, steps=K, dynamics=None, plant=object())
    with pytest.raises(ConfigError, match="plant family"):
        make_controller("bayes", context)


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"d_alpha_count": 0}, "d_alpha_count"),
        ({"z": -1.0}, "z"),
        ({"d_alpha_count": 100, "d_R_count": 100, "delta_count": 100}, "at most"),
    ],
)
def test_bad_settings_raise(settings, match):
    with pytest.raises(ConfigError, match=match):
        _controller(BayesGrid(), CemSensor(random_halfwidth=0.2), **settings)


def test_it_must_be_called_at_every_step_in_order():
    stop = _controller(BayesGrid(), CemSensor(random_halfwidth=0.2))
    stop.act(0.0, None, np.array([math.nan]))
    with pytest.raises(ConfigError, match="expected step 1, got 2"):
        stop.act(2.0, None, np.array([math.nan]))


def test_tables_show_the_bayes_stops_error_and_none_for_the_oracle(tmp_path):
    from studies.api import run_study
    from studies.tables import summary_table

    settings = {"runs": 1, "estimators": ["ekf"], "controllers": ["predictive", "bayes"]}
    study = study_from_dict(_study() | settings)
    results = run_study(study, tmp_path / "s", figures=False)
    rows = {line.split()[1]: line.split() for line in summary_table(results).splitlines()[2:]}
    assert rows["oracle"][7] == "-"  # maxerr: the oracle holds no belief
    assert rows["bayes"][7] != "-" and rows["ekf/predictive"][7] != "-"
    report = (tmp_path / "s" / "report.md").read_text()
    assert "`bayes` applies the predictive rule to the exact posterior" in report
    verdict = re.search(
        r"The predictive rule on the exact posterior \(\*\*bayes\*\*\) delivered ([0-9.]+) min, "
        r"above the limit in 0/1 runs; the filters' predictive stops delivered ([0-9.]+)-([0-9.]+) "
        r"min, ([0-9]+)%-([0-9]+)% of it\.",
        report,
    )
    assert verdict is not None, report
    bayes_min, ekf_min = float(verdict[1]), float(verdict[2])
    # the share is of the unrounded doses: within a rounding of the printed ones
    assert abs(int(verdict[4]) - 100 * ekf_min / bayes_min) < 2
    row: dict[str, list[str]] = {}  # the first table's rows: the closed-loop one
    for line in report.splitlines():
        if line.startswith("| "):
            row.setdefault(line.split("|")[1].strip(), line.split("|"))
    assert row["oracle"][8].strip() == "-"
    assert float(row["bayes"][8]) > 0.0
    # The recording gives it a panel of its own (with its band), the oracle the references'.
    from studies.recording import _REFERENCES, _row_groups

    groups = dict(_row_groups(results))
    assert groups["bayes"] == ["bayes"] and groups[_REFERENCES] == ["oracle"]
