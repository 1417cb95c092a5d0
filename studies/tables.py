"""Plain-text summary tables for the terminal."""

from __future__ import annotations

import math
from typing import Any

from studies.runs import row_has_belief

__all__ = ["summary_table"]


def _cell(rec: dict[str, Any], key: str, stat: str = "mean", digits: int = 2) -> str:
    v = rec["metrics"].get(key, {}).get(stat, math.nan)
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def _widths(records: list[dict[str, Any]], row_title: str) -> tuple[int, int]:
    """Widths of the condition and row columns: the longest entry or its title."""
    cond = max([len("condition"), *(len(r["condition"]) for r in records)])
    row = max([len(row_title), *(len(r["estimator"]) for r in records)])
    return cond, row


def summary_table(results: Any) -> str:
    """One line per condition x controller with the headline metrics."""
    study = results.study
    records = list(results.summary)
    if study.kind == "open_loop":
        cw, rw = _widths(records, "estimator")
        head = (
            f"{'condition':<{cw}} {'estimator':<{rw}} {'maxerr<stop':>11} {'worst':>7} "
            f"{'rmse':>6} {'cover95':>7} {'NEES_T':>7}"
        )
        rows = [head, "-" * len(head)]
        for r in records:
            nees_T = r["consistency"].get("nees_T", {}).get("mean", math.nan)
            rows.append(
                f"{r['condition']:<{cw}} {r['estimator']:<{rw}} "
                f"{_cell(r, 'max_err_before_stop_C'):>11} "
                f"{_cell(r, 'max_err_before_stop_C', 'worst'):>7} "
                f"{_cell(r, 'rmse_before_stop_C'):>6} {_cell(r, 'coverage95'):>7} "
                f"{nees_T:>7.2f}"
            )
        return "\n".join(rows)
    cw, rw = _widths(records, "controller")
    head = (
        f"{'condition':<{cw}} {'controller':<{rw}} {'stop_s':>7} {'peak_C':>7} {'worst':>7} "
        f"{'>limit':>7} {'CEM_min':>8} {'maxerr':>7} {'ablated':>7} {'t_abl_s':>7}"
    )
    rows = [head, "-" * len(head)]
    pairs = results.pairs()
    for r in records:
        # a row that holds no belief (the oracle) has no estimation error
        believes = row_has_belief(pairs.get(r["estimator"], ("?", "")))
        err = _cell(r, "max_err_before_stop_C") if believes else "-"
        n_over = r["metrics"]["exceeded_limit"]["mean"] * r["n_runs"]
        rate = r["metrics"].get("ablated", {}).get("mean", math.nan)
        ablated = f"{round(rate * r['n_runs'])}/{r['n_runs']}" if math.isfinite(rate) else "-"
        rows.append(
            f"{r['condition']:<{cw}} {r['estimator']:<{rw}} "
            f"{_cell(r, 'stop_time_s', digits=1):>7} "
            f"{_cell(r, 'peak_T_C'):>7} "
            f"{_cell(r, 'peak_T_C', 'worst'):>7} "
            f"{round(n_over):>3}/{r['n_runs']:<3} {_cell(r, 'cem_delivered_min', digits=1):>8} "
            f"{err:>7} {ablated:>7} "
            f"{_cell(r, 'time_to_ablation_s', 'median', digits=0):>7}"
        )
    return "\n".join(rows)
