"""The terminal's summary table stays aligned whatever the names."""

from __future__ import annotations

from types import SimpleNamespace

from studies.tables import summary_table


def _record(condition: str, label: str) -> dict:
    metric = {"mean": 1.5, "worst": 2.0}
    metrics = {
        k: metric
        for k in (
            "max_err_before_stop_C",
            "rmse_before_stop_C",
            "coverage95",
            "stop_time_s",
            "peak_T_after_stop_C",
            "peak_T_C",
            "cem_delivered_min",
        )
    }
    metrics["exceeded_limit"] = {"mean": 0.5}
    consistency = {"nees_T": {"mean": 1.0}, "nees": {"mean": 2.0}}
    return {
        "condition": condition,
        "estimator": label,
        "n_runs": 10,
        "metrics": metrics,
        "consistency": consistency,
    }


def test_long_condition_and_row_names_keep_the_columns_aligned() -> None:
    records = [
        _record("alpha+20pct_random20pct_shift-20pct", "oracle"),
        _record("nominal", "a-very-long-estimator-label/predictive-z3"),
    ]
    for kind in ("open_loop", "closed_loop"):
        results = SimpleNamespace(study=SimpleNamespace(kind=kind), summary=records, pairs=dict)
        lines = summary_table(results).splitlines()
        assert len({len(line) for line in lines}) == 1, lines
        assert lines[2].startswith("alpha+20pct_random20pct_shift-20pct ")


def test_closed_loop_peaks_are_over_the_whole_run_as_the_limit_count() -> None:
    # a controller that heats (mpc) peaks before its stop: a row that passed the limit
    # must not show a worst peak below it
    record = _record("table2", "ekf/mpc")
    record["metrics"]["peak_T_after_stop_C"] = {"mean": 45.70, "worst": 45.82}
    record["metrics"]["peak_T_C"] = {"mean": 45.76, "worst": 46.06}
    record["metrics"]["exceeded_limit"] = {"mean": 0.1}
    results = SimpleNamespace(
        study=SimpleNamespace(kind="closed_loop"), summary=[record], pairs=dict
    )
    row = summary_table(results).splitlines()[2].split()
    assert row[3:6] == ["45.76", "46.06", "1/10"]
