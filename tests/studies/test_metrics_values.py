"""Metrics on small hand-made series: every entry of run_metrics, aggregate and the bands."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats

from studies.metrics import (
    LOWER_IS_WORSE,
    RunSeries,
    aggregate,
    chi2_band,
    coverage,
    nees,
    per_step_consistency,
    run_metrics,
)

_Z95 = float(stats.norm.ppf(0.975))


def _series(
    T_true,
    T_mean,
    *,
    t0: float = 0.0,
    dt: float = 1.0,
    T_var: float = 1.0,
    cem_err: float = 0.0,
    nis=None,
    stop_index: int | None = None,
    limit: float = 46.0,
) -> RunSeries:
    T_true = np.asarray(T_true, float)
    K1 = T_true.size
    cem_true = np.linspace(0.0, 5.0, K1)
    nis = np.full(K1, np.nan) if nis is None else np.asarray(nis, float)
    return RunSeries(
        t0 + dt * np.arange(K1),
        T_true,
        cem_true,
        np.asarray(T_mean, float),
        cem_true + cem_err,
        np.tile(np.diag([T_var, 1.0]), (K1, 1, 1)),
        nis,
        stop_index,
        limit,
    )


def test_every_entry_of_one_run() -> None:
    T_true = [37.0, 40.0, 44.0, 46.0, 47.0, 45.0]
    T_mean = [37.5, 41.0, 42.0, 46.0, 47.5, 45.0]  # errors 0.5, 1, -2, 0, 0.5, 0
    s = _series(T_true, T_mean, t0=10.0, dt=2.0, T_var=0.25, cem_err=0.5, stop_index=2)
    m = run_metrics(s)
    err = np.array([0.5, 1.0, -2.0, 0.0, 0.5, 0.0])
    # window before the stop: steps 1..2 (errors 1 and -2)
    assert m["max_err_before_stop_C"] == 2.0
    assert m["rmse_before_stop_C"] == pytest.approx(math.sqrt(2.5), rel=1e-15)
    assert m["bias_before_stop_C"] == -0.5
    # after the stop: steps 3..5 (errors 0, 0.5, 0)
    assert m["max_err_after_stop_C"] == 0.5
    # whole run after the prior (index 0 left out)
    assert m["max_err_C"] == 2.0
    assert m["rmse_C"] == pytest.approx(math.sqrt(np.mean(err[1:] ** 2)), rel=1e-15)
    # NEES at steps 1..5: e_T^2 / 0.25 + 0.5^2 / 1
    assert m["mean_nees"] == pytest.approx(np.mean(err[1:] ** 2 / 0.25 + 0.25), rel=1e-14)
    # the NEES of T alone: e_T^2 / 0.25
    assert m["mean_nees_T"] == pytest.approx(np.mean(err[1:] ** 2 / 0.25), rel=1e-14)
    assert math.isnan(m["mean_nis"])
    # sd 0.5: |e| <= 0.98 at steps 3, 4, 5, not at 1 and 2
    assert m["coverage95"] == pytest.approx(0.6)
    assert m["stop_time_s"] == 14.0  # t = 10 + 2 * 2
    assert m["peak_T_after_stop_C"] == 47.0
    assert m["peak_T_C"] == 47.0
    # at the limit (46.0) is not above it: only step 4 is, for one step of 2 s
    assert m["exceeded_limit"] == 1.0
    assert m["time_above_limit_s"] == 2.0
    assert m["cem_delivered_min"] == 5.0


def test_time_above_the_limit_counts_steps_after_the_prior_times_the_step() -> None:
    m = run_metrics(_series([47.0, 47.0, 45.0, 48.0, 49.0], [0.0] * 5, dt=0.5))
    assert m["time_above_limit_s"] == 1.5  # steps 1, 3, 4 at 0.5 s; the prior sample is not
    assert m["exceeded_limit"] == 1.0


def test_a_run_that_touches_the_limit_never_exceeds_it() -> None:
    m = run_metrics(_series([37.0, 46.0, 46.0, 40.0], [37.0, 46.0, 46.0, 40.0]))
    assert m["exceeded_limit"] == 0.0
    assert m["time_above_limit_s"] == 0.0


def test_a_stop_at_index_one_is_a_one_sample_window() -> None:
    m = run_metrics(_series([37.0, 38.0, 39.0, 40.0], [37.0, 38.5, 37.0, 37.0], stop_index=1))
    assert m["max_err_before_stop_C"] == 0.5
    assert m["rmse_before_stop_C"] == 0.5
    assert m["bias_before_stop_C"] == 0.5
    assert m["stop_time_s"] == 1.0


def test_a_stop_index_of_zero_counts_as_one() -> None:
    s = _series([37.0, 38.0, 39.0, 40.0], [37.0, 37.5, 37.0, 37.0], stop_index=0)
    m = run_metrics(s)
    assert m["max_err_before_stop_C"] == 0.5  # step 1 only
    assert m["stop_time_s"] == 1.0
    assert m["peak_T_after_stop_C"] == 40.0


def test_without_a_stop_the_peak_after_it_is_the_last_sample() -> None:
    m = run_metrics(_series([37.0, 45.0, 44.0, 41.0], [37.0, 45.0, 44.0, 41.0]))
    assert m["peak_T_after_stop_C"] == 41.0
    assert m["peak_T_C"] == 45.0
    assert math.isnan(m["stop_time_s"])


def test_coverage_uses_the_temperature_variance_not_one() -> None:
    # errors 0.3 against sd 0.1: never inside
    m = run_metrics(_series([37.0, 38.0, 39.0], [37.0, 38.3, 39.3], T_var=0.01))
    assert m["coverage95"] == 0.0


def test_mean_nis_averages_the_steps_that_had_an_update() -> None:
    m = run_metrics(_series([37.0] * 4, [37.0] * 4, nis=[np.nan, 1.0, np.nan, 4.0]))
    assert m["mean_nis"] == 2.5


def test_a_run_without_updates_has_no_nis_and_warns_nothing() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = run_metrics(_series([37.0] * 4, [37.0] * 4))
    assert math.isnan(m["mean_nis"])


def test_an_indefinite_covariance_makes_the_nees_infinite() -> None:
    s = _series([37.0, 38.0], [37.0, 38.0])
    cov = s.cov.copy()
    cov[1] = np.diag([1.0, -1.0])
    m = run_metrics(RunSeries(s.t_s, s.T_true_C, s.cem_true_min, s.T_mean_C, s.cem_mean_min,
                              cov, s.nis, None))  # fmt: skip
    assert m["mean_nees"] == math.inf
    assert m["mean_nees_T"] == 0.0  # T's own variance is fine
    cov[1] = np.diag([0.0, 1.0])
    m = run_metrics(RunSeries(s.t_s, s.T_true_C, s.cem_true_min, s.T_mean_C + 0.1,
                              s.cem_mean_min, cov, s.nis, None))  # fmt: skip
    assert m["mean_nees_T"] == math.inf  # certain of a wrong temperature


def test_nees_works_over_leading_batch_axes() -> None:
    err = np.array([[[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]], [[2.0, 0.0], [0.0, 0.0], [3.0, 0.0]]])
    cov = np.broadcast_to(np.diag([1.0, 4.0]), (2, 3, 2, 2))
    np.testing.assert_allclose(nees(err, cov), [[1.0, 1.0, 1.25], [4.0, 0.0, 9.0]])


def test_chi2_band_both_ends() -> None:
    lo, hi = chi2_band(2, 100)
    assert lo == pytest.approx(stats.chi2.ppf(0.025, 200) / 100, rel=1e-12)
    assert hi == pytest.approx(stats.chi2.ppf(0.975, 200) / 100, rel=1e-12)
    lo, hi = chi2_band(1, 1, p=0.5)
    assert (lo, hi) == pytest.approx((stats.chi2.ppf(0.25, 1), stats.chi2.ppf(0.75, 1)))


def test_coverage_counts_the_interval_ends_as_inside() -> None:
    assert coverage(np.array([_Z95, -_Z95]), np.zeros(2), np.ones(2)) == 1.0


def test_coverage_scales_the_interval_with_the_std() -> None:
    truth = np.array([3.0, 5.0])
    assert coverage(truth, np.zeros(2), np.full(2, 2.0)) == 0.5  # 3 < 3.92 < 5
    assert coverage(truth, np.zeros(2), np.full(2, 2.0), p=0.5) == 0.0  # 0.674 * 2 < 3


def test_aggregate_of_one_run_has_zero_spread() -> None:
    agg = aggregate([{"rmse_C": 0.4, "coverage95": 0.9}])
    assert agg["rmse_C"] == {
        "mean": 0.4,
        "std": 0.0,
        "median": 0.4,
        "min": 0.4,
        "max": 0.4,
        "worst": 0.4,
        "n": 1,
    }
    assert agg["coverage95"]["worst"] == 0.9


def test_aggregate_of_a_metric_nan_in_every_run() -> None:
    agg = aggregate(
        [
            {"stop_time_s": math.nan, "rmse_C": 1.0},
            {"stop_time_s": math.nan, "rmse_C": 2.0},
        ]
    )
    assert list(agg) == ["stop_time_s", "rmse_C"]
    empty = agg["stop_time_s"]
    assert set(empty) == {"mean", "std", "median", "min", "max", "worst", "n"}
    assert empty["n"] == 0
    assert all(math.isnan(empty[k]) for k in ("mean", "std", "median", "min", "max", "worst"))
    assert agg["rmse_C"]["mean"] == 1.5 and agg["rmse_C"]["n"] == 2


@pytest.mark.parametrize("key", sorted(LOWER_IS_WORSE))
def test_worst_is_the_minimum_for_lower_is_worse_metrics(key: str) -> None:
    agg = aggregate([{key: 3.0}, {key: 1.0}, {key: 2.0}])
    assert agg[key]["worst"] == 1.0


def test_aggregate_computes_single_precision_values_in_double_precision() -> None:
    values = [np.float32(v) for v in (0.1, 0.2, 0.7, 1.3, 2.9)]
    agg = aggregate([{"rmse_C": v} for v in values])["rmse_C"]
    as64 = np.array(values, dtype=np.float64)
    assert agg["mean"] == float(as64.mean())
    assert agg["std"] == float(as64.std(ddof=1))


def test_aggregate_of_no_runs_is_empty() -> None:
    assert aggregate([]) == {}


def test_per_step_consistency_by_hand() -> None:
    nees_runs = np.array(
        [
            [1.0, 2.0, np.nan, 9.0, np.nan],
            [3.0, np.nan, np.nan, 11.0, 0.5],
        ]
    )
    out = per_step_consistency(nees_runs, dof=2)
    lo, hi = chi2_band(2, 2)
    assert (out["lo"], out["hi"]) == (lo, hi)
    # run averages of the steps that have the statistic: 2, 2, 10, 0.5 (step 2 left out)
    avg = np.array([2.0, 2.0, 10.0, 0.5])
    assert out["mean"] == pytest.approx(avg.mean(), rel=1e-15)
    assert lo < 0.5 < 2.0 < hi < 10.0
    assert out["inside"] == 0.75


def test_per_step_consistency_passes_its_probability_to_the_band() -> None:
    out = per_step_consistency(np.array([[1.0, 1.0], [1.0, 1.0]]), dof=1, p=0.5)
    assert (out["lo"], out["hi"]) == chi2_band(1, 2, 0.5)
    assert out["mean"] == 1.0
    # the band of the 2-run mean of chi2(1) at 50 %: about [0.29, 1.35]
    assert out["inside"] == 1.0


def test_per_step_consistency_counts_the_band_ends_as_inside() -> None:
    lo, hi = chi2_band(2, 1)
    out = per_step_consistency(np.array([[lo, hi, 0.5 * lo]]), dof=2)
    assert out["inside"] == pytest.approx(2 / 3)


def test_per_step_consistency_of_a_single_step() -> None:
    out = per_step_consistency(np.array([[1.5], [2.5]]), dof=2)
    assert out["mean"] == 2.0 and out["inside"] == 1.0


def test_per_step_consistency_without_any_value() -> None:
    out = per_step_consistency(np.full((3, 4), np.nan), dof=1)
    assert math.isnan(out["mean"]) and math.isnan(out["inside"])
    assert (out["lo"], out["hi"]) == chi2_band(1, 3)


def test_overall_errors_leave_out_the_prior() -> None:
    # A prior 3 C off, then exact estimates: the estimator made no error.
    s = _series(
        [37.0, 40.0, 44.0],
        [40.0, 40.0, 44.0],
        t0=0.0,
        dt=1.0,
        T_var=0.25,
        cem_err=0.0,
        stop_index=None,
    )
    m = run_metrics(s)
    assert m["max_err_C"] == 0.0 and m["rmse_C"] == 0.0


def test_per_step_consistency_with_missing_values_keeps_its_level() -> None:
    # A perfectly consistent NIS (chi-square, 1 dof) with 30 % of the values missing:
    # each step's average is over the runs present, so its band must be theirs too.
    rng = np.random.default_rng(7)
    nis_runs = rng.chisquare(1, size=(50, 4000))
    nis_runs[rng.random(nis_runs.shape) < 0.3] = np.nan
    inside = per_step_consistency(nis_runs, dof=1)["inside"]
    # 4000 steps: the fraction inside has a binomial sd of 0.0034 around 0.95.
    assert 0.94 <= inside <= 0.96, inside
