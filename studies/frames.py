"""A finished study as pandas data frames: runs, series and summary in tidy form.

Three tables, each one observation per row so that a script can group, filter and
plot them without reshaping:

- :func:`runs_frame`: one row per (condition, run, row label) with every metric of
  the run and what it drew for its truth; the columns of ``runs.csv``, at full
  precision.
- :func:`series_frame`: one row per (condition, run, row label, time step) with the
  series of :attr:`studies.runs.RunResult.series` (and, on request, every state's
  mean and sd).
- :func:`summary_frame`: one row per (condition, row label, metric) with the
  statistics of :func:`studies.metrics.aggregate` over the runs, and the NEES and
  NIS against their chi-square bands.

pandas is imported when a frame is first built, so the rest of the package does not
need it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from plant.errors import ConfigError
from studies.runs import TRUTH_KEYS, RunResult
from studies.storage import pairs_of

if TYPE_CHECKING:  # pragma: no cover
    import pandas as pd

__all__ = ["SERIES", "run_rows", "runs_frame", "series_frame", "summary_frame"]

#: The per-step series of every row, in the order of the series frame's columns.
SERIES = (
    "u_C",
    "T_true_C",
    "cem_true_min",
    "y_cem_min",
    "T_mean_C",
    "T_std_C",
    "cem_mean_min",
    "cem_std_min",
    "nis",
)
#: The columns that say which row of which run a line of a frame is.
_KEYS = ("condition", "run", "estimator", "estimator_label", "controller")
#: The statistics of a summary line (:func:`studies.metrics.aggregate`).
_STATS = ("mean", "std", "median", "min", "max", "worst", "n")
#: What the consistency of a row adds to its summary lines (per-step NEES and NIS).
_BAND = ("inside", "lo", "hi")


def run_rows(runs: Sequence[RunResult]) -> tuple[list[str], list[list[Any]]]:
    """The columns and rows of ``runs.csv``, with the values unformatted.

    Rows are sorted by condition and run, the labels of a run in their order;
    a row lacking a metric that another row has gets NaN there.
    """
    metrics: dict[str, None] = {}
    for r in runs:
        for m in r.metrics.values():
            metrics.update(dict.fromkeys(m))
    truth = [f"true_{k}" for k in TRUTH_KEYS]
    columns = [*_KEYS, *metrics, *truth]
    rows = []
    for r in sorted(runs, key=lambda r: (r.condition, r.run)):
        pairs = pairs_of(r)
        drawn = [r.truth.get(k, math.nan) for k in TRUTH_KEYS]
        for label, m in r.metrics.items():
            values = [m.get(k, math.nan) for k in metrics]
            rows.append([r.condition, r.run, label, *pairs[label], *values, *drawn])
    return columns, rows


def _pandas() -> Any:
    try:
        import pandas as pd
    except ImportError:  # pragma: no cover - pandas is a dependency
        raise ConfigError("data frames need pandas: pip install pandas") from None
    return pd


def runs_frame(runs: Sequence[RunResult]) -> pd.DataFrame:
    """One row per (condition, run, row label): every metric and the run's truth.

    Columns: ``condition``, ``run``, ``estimator`` (the row label, e.g.
    ``ekf/paper``), ``estimator_label`` and ``controller`` (the row's pair; the
    estimator ``""`` for a row without one), one column per metric, then
    ``true_T0_C``, ``true_d_alpha``, ... (what the run drew). NaN where a
    metric does not apply.
    """
    pd = _pandas()
    columns, rows = run_rows(runs)
    return pd.DataFrame(rows, columns=columns)


def series_frame(
    runs: Sequence[RunResult],
    *,
    labels: Iterable[str] | None = None,
    states: bool = False,
) -> pd.DataFrame:
    """One row per (condition, run, row label, time step) with the row's series.

    Parameters
    ----------
    runs
        The runs (:attr:`studies.aggregate.StudyResults.runs`).
    labels
        Only these row labels (default: every row).
    states
        Also every state of the model, as ``mean_NAME`` and ``std_NAME``
        (NaN for a row without an estimator).

    Returns
    -------
    pandas.DataFrame
        Columns ``condition``, ``run``, ``estimator``, ``estimator_label``,
        ``controller``, ``t_s``, then :data:`SERIES`.
    """
    pd = _pandas()
    wanted = None if labels is None else set(labels)
    frames = []
    for r in sorted(runs, key=lambda r: (r.condition, r.run)):
        pairs = pairs_of(r)
        for label, s in r.series.items():
            if wanted is not None and label not in wanted:
                continue
            K1 = r.t_s.size
            cols: dict[str, Any] = {
                "condition": [r.condition] * K1,
                "run": np.full(K1, r.run),
                "estimator": [label] * K1,
                "estimator_label": [pairs[label][0]] * K1,
                "controller": [pairs[label][1]] * K1,
                "t_s": r.t_s,
            }
            cols.update({name: s[name] for name in SERIES})
            if states:
                known = s["x_mean"].shape[1] == len(r.state_names)
                for j, name in enumerate(r.state_names):
                    nan = np.full(K1, math.nan)
                    cols[f"mean_{name}"] = s["x_mean"][:, j] if known else nan
                    cols[f"std_{name}"] = s["x_std"][:, j] if known else nan
            frames.append(pd.DataFrame(cols))
    if wanted is not None and not frames and runs:
        have = sorted({label for r in runs for label in r.series})
        raise ConfigError(f"no row labelled {sorted(wanted)}; the rows are {', '.join(have)}")
    if not frames:
        return pd.DataFrame(columns=[*_KEYS, "t_s", *SERIES])
    return pd.concat(frames, ignore_index=True)


def summary_frame(
    summary: Sequence[dict[str, Any]], pairs: dict[str, tuple[str, str]]
) -> pd.DataFrame:
    """One row per (condition, row label, metric): the metric's statistics over the runs.

    Columns ``condition``, ``estimator`` (the row label), ``estimator_label``,
    ``controller``, ``n_runs``, ``metric``, then ``mean``, ``std``, ``median``,
    ``min``, ``max``, ``worst`` and ``n`` (runs with a finite value) of
    :func:`studies.metrics.aggregate`, and ``inside``, ``lo``, ``hi``.

    A categorical metric (``stop_reason``) gives a line per value, ``metric`` as
    ``stop_reason=temperature`` and ``mean`` the fraction of runs. The per-step
    consistency gives the lines ``nees_T``, ``nees`` and ``nis``: ``mean`` the
    run-averaged statistic over the steps, ``inside`` the fraction of steps inside
    the 95 % chi-square band ``[lo, hi]``.
    """
    pd = _pandas()
    lines = []
    for rec in summary:
        label = rec["estimator"]
        est, ctrl = pairs.get(label, ("", ""))
        head = [rec["condition"], label, est, ctrl, rec["n_runs"]]
        for metric, stats in rec["metrics"].items():
            if "counts" in stats:
                for value, count in stats["counts"].items():
                    share = count / stats["n"] if stats["n"] else math.nan
                    values = [share, *[math.nan] * 5, stats["n"]]
                    lines.append([*head, f"{metric}={value}", *values, *[math.nan] * 3])
                continue
            values = [stats.get(k, math.nan) for k in _STATS]
            lines.append([*head, metric, *values, *[math.nan] * 3])
        for name, c in rec.get("consistency", {}).items():
            values = [c.get("mean", math.nan), *[math.nan] * 5, rec["n_runs"]]
            lines.append([*head, name, *values, *(c.get(k, math.nan) for k in _BAND)])
    columns = ["condition", "estimator", "estimator_label", "controller", "n_runs", "metric"]
    frame = pd.DataFrame(lines, columns=[*columns, *_STATS, *_BAND])
    return frame.astype({"n": "int64", "n_runs": "int64"})
