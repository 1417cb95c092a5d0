"""Metrics on hand-made arrays with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from studies.metrics import (
    RunSeries,
    aggregate,
    chi2_band,
    coverage,
    nees,
    percentiles_over_runs,
    run_metrics,
)


def _series(T_true, T_mean, T_var=1.0, stop_index=None, limit=46.0) -> RunSeries:
    T_true = np.asarray(T_true, float)
    K1 = T_true.size
    cov = np.tile(np.diag([T_var, 1.0]), (K1, 1, 1))
    return RunSeries(
        np.arange(K1, dtype=float),
        T_true,
        np.linspace(0, 10, K1),
        np.asarray(T_mean, float),
        np.linspace(0, 10, K1),
        cov,
        np.full(K1, np.nan),
        stop_index,
        limit,
    )


def test_errors_before_the_stop_and_overall() -> None:
    T_true = np.array([37.0, 40.0, 44.0, 47.0, 45.0])
    T_mean = np.array([37.0, 41.0, 43.0, 47.0, 40.0])  # errors 0, 1, -1, 0, -5
    m = run_metrics(_series(T_true, T_mean, stop_index=3))
    assert m["max_err_before_stop_C"] == 1.0  # steps 1..3
    assert m["rmse_before_stop_C"] == pytest.approx(math.sqrt(2 / 3))
    assert m["bias_before_stop_C"] == 0.0
    assert m["max_err_C"] == 5.0
    assert m["stop_time_s"] == 3.0
    assert m["peak_T_after_stop_C"] == 47.0
    assert m["peak_T_C"] == 47.0
    assert m["exceeded_limit"] == 1.0 and m["time_above_limit_s"] == 1.0
    assert m["cem_delivered_min"] == 10.0
    assert m["mean_nees"] == pytest.approx(np.mean([1, 1, 0, 25]))
    # |e| <= 1.96 sd (sd = 1) at steps 1..3, not at step 4
    assert m["coverage95"] == 0.75


def test_no_stop_means_the_whole_run() -> None:
    m = run_metrics(_series([37, 38, 39], [37, 38.5, 39], stop_index=None))
    assert m["max_err_before_stop_C"] == 0.5
    assert math.isnan(m["stop_time_s"])
    assert m["exceeded_limit"] == 0.0


def test_nees_and_band() -> None:
    err = np.array([[1.0, 2.0], [0.0, 0.0]])
    cov = np.array([np.diag([1.0, 4.0]), np.eye(2)])
    np.testing.assert_allclose(nees(err, cov), [2.0, 0.0])
    lo, hi = chi2_band(2, 100)
    assert lo == pytest.approx(stats.chi2.ppf(0.025, 200) / 100)
    assert lo < 2 < hi


def test_coverage_of_a_standard_normal(rng) -> None:
    x = rng.normal(size=100_000)
    c = coverage(x, np.zeros_like(x), np.ones_like(x))
    assert abs(c - 0.95) < 6 * math.sqrt(0.95 * 0.05 / x.size)


def test_aggregate_mean_std_worst() -> None:
    agg = aggregate(
        [
            {"max_err_C": 1.0, "cem_delivered_min": 70.0},
            {"max_err_C": 3.0, "cem_delivered_min": 50.0},
            {"max_err_C": math.nan, "cem_delivered_min": 60.0},
        ]
    )
    assert agg["max_err_C"] == {
        "mean": 2.0,
        "std": pytest.approx(math.sqrt(2)),
        "median": 2.0,
        "min": 1.0,
        "max": 3.0,
        "worst": 3.0,
        "n": 2,
    }
    assert agg["cem_delivered_min"]["worst"] == 50.0


def test_percentiles_over_runs_are_numpys_nanpercentile_bit_for_bit() -> None:
    import warnings

    rng = np.random.default_rng(0)
    for trial in range(200):
        R, K = int(rng.integers(1, 40)), int(rng.integers(1, 30))
        a = rng.normal(size=(R, K)) * 10 ** rng.uniform(-3, 3)
        if trial % 3:
            a[rng.random((R, K)) < rng.uniform(0, 0.9)] = np.nan  # runs of unequal length
        if trial % 7 == 0:
            a[:, 0] = np.nan  # a step no run reached
        if trial % 11 == 0:
            a[0, :] = np.inf
        if trial % 13 == 0:
            a = np.round(a)  # ties
        q = (5, 50, 95) if trial % 2 else (2.5, 25, 50, 75, 97.5)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            want = np.nanpercentile(a, q, axis=0)
        got = percentiles_over_runs(a, q)
        assert got.shape == want.shape
        np.testing.assert_array_equal(got, want, err_msg=f"trial {trial}")
    # By hand: one step with runs 1, 2, 3, 4 and NaN; another with no finite run.
    a = np.array([[1.0, np.nan], [2.0, np.nan], [3.0, np.nan], [4.0, np.nan], [np.nan, np.nan]])
    got = percentiles_over_runs(a, (0, 50, 90))
    np.testing.assert_array_equal(got[:, 0], [1.0, 2.5, 3.7])
    assert np.isnan(got[:, 1]).all()
    assert np.isnan(percentiles_over_runs(np.empty((0, 3)), (5, 95))).all()  # no runs
