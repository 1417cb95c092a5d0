"""NEES with correlated, time-varying covariances against a direct ``e^T P^-1 e``.

Diagonal covariances hide a transposed Cholesky factor (``L^T`` and ``L`` give the
same quadratic form when ``L`` is diagonal), and constant covariances hide a
covariance taken from the wrong step; these arrays have neither property.
"""

from __future__ import annotations

import numpy as np
import pytest

from studies.config import Condition, StudyConfig
from studies.metrics import RunSeries, chi2_band, nees, run_metrics
from studies.montecarlo import summarise
from studies.runs import RunResult

K1 = 9  # samples per run (index 0 is the prior)


def _spd(rng: np.random.Generator, count: int, d: int = 2) -> np.ndarray:
    """``count`` random SPD matrices with strong correlations and spread-out scales."""
    A = rng.normal(size=(count, d, d)) * rng.uniform(0.2, 3.0, size=(count, 1, d))
    return A @ np.swapaxes(A, -1, -2) + 0.05 * np.eye(d)


def _direct_nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    return np.array([e @ np.linalg.solve(P, e) for e, P in zip(err, cov, strict=True)])


def test_nees_with_correlated_time_varying_covariances() -> None:
    """Guards nees() solving with the transposed Cholesky factor (or any wrong factor)."""
    rng = np.random.default_rng(1)
    cov = _spd(rng, 50)
    corr = cov[:, 0, 1] / np.sqrt(cov[:, 0, 0] * cov[:, 1, 1])
    assert np.max(np.abs(corr)) > 0.8  # strongly correlated, so L^T != L matters
    err = rng.normal(size=(50, 2)) * 2.0
    np.testing.assert_allclose(nees(err, cov), _direct_nees(err, cov), rtol=1e-10)
    # a hand-checkable case: P = [[4, 2], [2, 2]], P^-1 = [[0.5, -0.5], [-0.5, 1]]
    P = np.array([[[4.0, 2.0], [2.0, 2.0]]])
    assert nees(np.array([[1.0, 0.0]]), P)[0] == pytest.approx(0.5)
    assert nees(np.array([[0.0, 1.0]]), P)[0] == pytest.approx(1.0)
    assert nees(np.array([[1.0, 1.0]]), P)[0] == pytest.approx(0.5)


def _series(rng: np.random.Generator) -> dict[str, np.ndarray]:
    T_true = 37.0 + np.cumsum(rng.uniform(0.0, 1.0, K1))
    cem_true = np.cumsum(rng.uniform(0.0, 0.5, K1))
    cov = _spd(rng, K1)
    e = rng.normal(size=(K1, 2))
    return {
        "T_true_C": T_true,
        "cem_true_min": cem_true,
        "T_mean_C": T_true + e[:, 0],
        "cem_mean_min": cem_true + e[:, 1],
        "T_std_C": np.sqrt(cov[:, 0, 0]),
        "cem_std_min": np.sqrt(cov[:, 1, 1]),
        "cov": cov,
        "nis": np.concatenate([[np.nan], rng.chisquare(1, K1 - 1)]),
    }


def _err(s: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([s["T_mean_C"] - s["T_true_C"], s["cem_mean_min"] - s["cem_true_min"]], -1)


def _run_series(s: dict[str, np.ndarray]) -> RunSeries:
    t = np.arange(K1, dtype=float)
    return RunSeries(
        t,
        s["T_true_C"],
        s["cem_true_min"],
        s["T_mean_C"],
        s["cem_mean_min"],
        s["cov"],
        s["nis"],
        None,
    )


def test_run_metrics_mean_nees_uses_each_steps_own_covariance() -> None:
    """Guards run_metrics' mean_nees pairing step k's error with another step's covariance."""
    s = _series(np.random.default_rng(2))
    expected = float(np.mean(_direct_nees(_err(s)[1:], s["cov"][1:])))
    m = run_metrics(_run_series(s))
    assert m["mean_nees"] == pytest.approx(expected, rel=1e-10)
    # the previous step's covariance would give a clearly different number
    shifted = float(np.mean(_direct_nees(_err(s)[1:], s["cov"][:-1])))
    assert abs(shifted - expected) > 0.1 * expected


def test_study_consistency_uses_each_steps_own_covariance() -> None:
    """Guards the study's NEES/NIS consistency (montecarlo) pairing errors with the wrong step."""
    rng = np.random.default_rng(3)
    study = StudyConfig(name="hand", conditions=(Condition(name="c"),), runs=4)
    runs = []
    for r in range(4):
        s = _series(rng)
        runs.append(RunResult("c", r, {"ekf": s}, {"ekf": run_metrics(_run_series(s))}))
    (rec,) = summarise(study, runs)
    # by hand: per-step NEES of every run, averaged over runs, then over steps
    per_run = np.array(
        [_direct_nees(_err(r.series["ekf"])[1:], r.series["ekf"]["cov"][1:]) for r in runs]
    )
    avg = per_run.mean(axis=0)
    lo, hi = chi2_band(2, 4)
    got = rec["consistency"]["nees"]
    assert got["mean"] == pytest.approx(avg.mean(), rel=1e-10)
    assert got["inside"] == pytest.approx(np.mean((avg >= lo) & (avg <= hi)))
    assert (got["lo"], got["hi"]) == pytest.approx((lo, hi))
    nis_avg = np.array([r.series["ekf"]["nis"][1:] for r in runs]).mean(axis=0)
    assert rec["consistency"]["nis"]["mean"] == pytest.approx(nis_avg.mean(), rel=1e-10)
    # the run-averaged mean_nees metric agrees with the same hand computation
    assert rec["metrics"]["mean_nees"]["mean"] == pytest.approx(per_run.mean(), rel=1e-10)
