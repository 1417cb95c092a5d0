"""Metrics of one run and their aggregation over Monte Carlo runs.

All functions are pure and work on plain arrays. A run's series have K + 1
samples (index 0 is the prior at t = 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from control.interfaces import T_LIMIT_C

__all__ = [
    "LOWER_IS_WORSE",
    "RunSeries",
    "aggregate",
    "chi2_band",
    "coverage",
    "nees",
    "nees_T",
    "per_step_consistency",
    "percentiles_over_runs",
    "run_metrics",
]

#: Metrics for which the worst run is the smallest value.
LOWER_IS_WORSE = frozenset({"cem_delivered_min", "coverage95", "stop_time_s"})


@dataclass(frozen=True, slots=True)
class RunSeries:
    """The series of one controller (estimator, maybe with a stop rule) in one run.

    Attributes
    ----------
    t_s : (K+1,)
    T_true_C, cem_true_min : (K+1,)
        Plant truth at the target depth.
    T_mean_C, cem_mean_min : (K+1,)
        Estimated means.
    cov : (K+1, 2, 2)
        Estimated covariance of (T, CEM).
    nis : (K+1,)
        Normalised innovation squared, NaN where no update happened.
    stop_index : int or None
        First step index at which the input was off (closed loop), or the end of
        the evaluation window (open loop).
    T_limit_C : float
        Safety limit used for the limit metrics.
    """

    t_s: np.ndarray
    T_true_C: np.ndarray
    cem_true_min: np.ndarray
    T_mean_C: np.ndarray
    cem_mean_min: np.ndarray
    cov: np.ndarray
    nis: np.ndarray
    stop_index: int | None
    T_limit_C: float = T_LIMIT_C


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared per step: ``e^T P^-1 e``, by Cholesky solves.

    Parameters
    ----------
    err : (K, d)
    cov : (K, d, d)
    """
    L = np.linalg.cholesky(cov)
    z = np.linalg.solve(L, err[..., None])[..., 0]
    return np.sum(z * z, axis=-1)


def nees_T(err_T: np.ndarray, var_T: np.ndarray) -> np.ndarray:
    """NEES of the temperature alone (1 degree of freedom): ``e_T^2 / var_T``.

    Infinite where the variance is not positive (a belief that claims certainty).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(var_T > 0, err_T**2 / np.where(var_T > 0, var_T, 1.0), np.inf)
    return out


def percentiles_over_runs(a: np.ndarray, q: Sequence[float]) -> np.ndarray:
    """``np.nanpercentile(a, q, axis=0)`` of a ``(runs, steps)`` array, ``(len(q), steps)``.

    The same values (numpy's linear method, NaN where a step has no finite run), in
    whole-array operations: numpy's own loops over the steps in Python (14 ms against
    0.3 ms for 100 runs of 300 steps).
    """
    a = np.asarray(a, dtype=np.float64)
    qs = np.asarray(q, dtype=np.float64) / 100.0
    if a.shape[0] == 0:
        return np.full((qs.size, a.shape[1]), np.nan)
    srt = np.sort(a, axis=0)  # NaN last
    n = np.sum(~np.isnan(a), axis=0)
    # numpy's virtual index for the linear method, (n - 1) q, and its lerp
    virtual = (n[None, :] - 1) * qs[:, None]
    below = np.floor(virtual)
    gamma = virtual - below
    last = np.maximum(n - 1, 0)[None, :]
    i0 = np.clip(below, 0, last).astype(np.intp)
    i1 = np.clip(below + 1, 0, last).astype(np.intp)
    cols = np.arange(a.shape[1])[None, :]
    lo, hi = srt[i0, cols], srt[i1, cols]
    with np.errstate(invalid="ignore"):  # inf - inf where a step's values are infinite
        diff = hi - lo
        out = np.where(gamma >= 0.5, hi - diff * (1.0 - gamma), lo + diff * gamma)
    out[:, n == 0] = np.nan
    return out


def chi2_band(dof: int, n_runs: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided band of a run-averaged chi-square statistic with ``dof`` degrees of freedom.

    The sum over ``n_runs`` independent runs is chi-square with ``n_runs * dof``
    degrees of freedom; dividing by ``n_runs`` gives the band of the average.
    """
    a = (1.0 - p) / 2.0
    k = dof * n_runs
    return float(stats.chi2.ppf(a, k) / n_runs), float(stats.chi2.ppf(1.0 - a, k) / n_runs)


def coverage(truth: np.ndarray, mean: np.ndarray, std: np.ndarray, p: float = 0.95) -> float:
    """Fraction of samples whose truth lies inside the central ``p`` interval."""
    z = stats.norm.ppf(0.5 + p / 2.0)
    return float(np.mean(np.abs(truth - mean) <= z * std))


def _stats_window(err: np.ndarray) -> tuple[float, float, float]:
    if err.size == 0:
        return math.nan, math.nan, math.nan
    return float(np.max(np.abs(err))), float(np.sqrt(np.mean(err**2))), float(np.mean(err))


def run_metrics(s: RunSeries) -> dict[str, float]:
    """Accuracy, honesty and safety metrics of one run (see the README's table)."""
    err = s.T_mean_C - s.T_true_C
    K1 = err.size
    stop = K1 if s.stop_index is None else int(min(max(s.stop_index, 1), K1))
    T_std = np.sqrt(np.maximum(s.cov[:, 0, 0], 0.0))
    max_before, rmse_before, bias_before = _stats_window(err[1 : stop + 1])
    dt = float(s.t_s[1] - s.t_s[0])
    phys_err = np.stack([err, s.cem_mean_min - s.cem_true_min], axis=-1)[1:]
    try:
        nees_steps = nees(phys_err, s.cov[1:])
    except np.linalg.LinAlgError:
        nees_steps = np.full(K1 - 1, np.inf)
    after = s.T_true_C[stop:] if stop < K1 else s.T_true_C[-1:]
    above = s.T_true_C > s.T_limit_C
    return {
        "max_err_before_stop_C": max_before,
        "rmse_before_stop_C": rmse_before,
        "bias_before_stop_C": bias_before,
        # After the switch-off the dose has spoken: what an estimator makes of it.
        "max_err_after_stop_C": _stats_window(err[stop + 1 :])[0],
        # Sample 0 is the prior, the same in every run: errors are those of estimates.
        "max_err_C": float(np.max(np.abs(err[1:]))),
        "rmse_C": float(np.sqrt(np.mean(err[1:] ** 2))),
        "mean_nees": float(np.mean(nees_steps)),
        "mean_nees_T": float(np.mean(nees_T(err[1:], s.cov[1:, 0, 0]))),
        "mean_nis": float(np.nanmean(s.nis)) if np.any(np.isfinite(s.nis)) else math.nan,
        "coverage95": coverage(s.T_true_C[1:], s.T_mean_C[1:], T_std[1:]),
        "stop_time_s": float(s.t_s[stop]) if stop < K1 else math.nan,
        "peak_T_after_stop_C": float(np.max(after)),
        "peak_T_C": float(np.max(s.T_true_C)),
        "exceeded_limit": float(np.any(above)),
        "time_above_limit_s": float(np.sum(above[1:]) * dt),
        "cem_delivered_min": float(s.cem_true_min[-1]),
    }


def aggregate(values: Sequence[Mapping[str, float | str]]) -> dict[str, dict[str, Any]]:
    """Mean, std, median, min, max, worst and count of each metric over runs (NaNs ignored).

    A categorical metric (its values are names, such as ``stop_reason``) is
    counted instead: ``{"counts": {name: runs, ...}, "n": runs}``, names sorted.
    """
    out: dict[str, dict[str, Any]] = {}
    if not values:
        return out
    # Every key any run has (a run file of an earlier version may lack a newer metric:
    # NaN there, as for a run the metric does not apply to).
    for key in dict.fromkeys(k for v in values for k in v):
        column = [v.get(key, math.nan) for v in values]
        if any(isinstance(x, str) for x in column):
            names = sorted({str(x) for x in column if isinstance(x, str)})
            out[key] = {
                "counts": {n: sum(1 for x in column if str(x) == n) for n in names},
                "n": len(column),
            }
            continue
        arr = np.array(column, dtype=float)
        finite = arr[np.isfinite(arr)]
        if finite.size == 0:
            out[key] = {
                "mean": math.nan,
                "std": math.nan,
                "median": math.nan,
                "min": math.nan,
                "max": math.nan,
                "worst": math.nan,
                "n": 0,
            }
            continue
        worst = finite.min() if key in LOWER_IS_WORSE else finite.max()
        out[key] = {
            "mean": float(finite.mean()),
            "std": float(finite.std(ddof=1)) if finite.size > 1 else 0.0,
            "median": float(np.median(finite)),
            "min": float(finite.min()),
            "max": float(finite.max()),
            "worst": float(worst),
            "n": int(finite.size),
        }
    return out


def per_step_consistency(nees_runs: np.ndarray, dof: int, p: float = 0.95) -> dict[str, float]:
    """Run-averaged NEES (or NIS) per step against its chi-square band.

    Parameters
    ----------
    nees_runs : (runs, K)
        The statistic per run and step (NaN where undefined: a missing
        measurement, a run whose covariance could not be factored).

    Returns
    -------
    dict
        ``mean`` (time average of the run average), ``inside`` (fraction of steps
        whose run average lies in its band), ``lo``, ``hi`` (the band with every
        run present). A step's average is over the runs that have the statistic
        there, and its band is that of that many runs, so missing values neither
        bias the average nor narrow the band.
    """
    runs = nees_runs.shape[0]
    lo, hi = chi2_band(dof, runs, p)
    finite = np.isfinite(nees_runs)
    count = finite.sum(axis=0)
    # steps where no run has the statistic (e.g. no measurement) are left out
    present = count > 0
    n = count[present]
    avg = np.where(finite, nees_runs, 0.0).sum(axis=0)[present] / n
    if avg.size == 0:
        return {"mean": math.nan, "inside": math.nan, "lo": lo, "hi": hi}
    a = (1.0 - p) / 2.0
    lo_k = stats.chi2.ppf(a, dof * n) / n
    hi_k = stats.chi2.ppf(1.0 - a, dof * n) / n
    return {
        "mean": float(avg.mean()),
        "inside": float(np.mean((avg >= lo_k) & (avg <= hi_k))),
        "lo": lo,
        "hi": hi,
    }
