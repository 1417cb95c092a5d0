"""Plain-text summary tables for the terminal."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["summary_table"]


def _cell(rec: dict[str, Any], key: str, stat: str = "mean", digits: int = 2) -> str:
    v = rec["metrics"].get(key, {}).get(stat, math.nan)
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def summary_table(results: Any) -> str:
    """One line per condition x controller with the headline metrics."""
    study = results.study
    if study.kind == "open_loop":
        head = (
            f"{'condition':<24} {'estimator':<14} {'maxerr<stop':>11} {'worst':>7} "
            f"{'rmse':>6} {'cover95':>7} {'NEES':>7}"
        )
        rows = [head, "-" * len(head)]
        for r in results.summary:
            rows.append(
                f"{r['condition']:<24} {r['estimator']:<14} "
                f"{_cell(r, 'max_err_before_stop_C'):>11} "
                f"{_cell(r, 'max_err_before_stop_C', 'worst'):>7} "
                f"{_cell(r, 'rmse_before_stop_C'):>6} {_cell(r, 'coverage95'):>7} "
                f"{r['consistency']['nees']['mean']:>7.2f}"
            )
        return "\n".join(rows)
    head = (
        f"{'condition':<10} {'controller':<20} {'stop_s':>7} {'peak_C':>7} {'worst':>7} "
        f"{'>limit':>7} {'CEM_min':>8} {'maxerr':>7}"
    )
    rows = [head, "-" * len(head)]
    for r in results.summary:
        n_over = r["metrics"]["exceeded_limit"]["mean"] * r["n_runs"]
        rows.append(
            f"{r['condition']:<10} {r['estimator']:<20} {_cell(r, 'stop_time_s', digits=1):>7} "
            f"{_cell(r, 'peak_T_after_stop_C'):>7} "
            f"{_cell(r, 'peak_T_after_stop_C', 'worst'):>7} "
            f"{round(n_over):>3}/{r['n_runs']:<3} {_cell(r, 'cem_delivered_min', digits=1):>8} "
            f"{_cell(r, 'max_err_before_stop_C'):>7}"
        )
    return "\n".join(rows)
