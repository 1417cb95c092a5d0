"""The planning controllers in a study: mpc and governor rows, and the control metrics."""

from __future__ import annotations

import math

from studies.config import study_from_dict
from studies.runs import execute_run, make_specs


def test_mpc_and_governor_rows_with_ablation_and_solve_times() -> None:
    study = study_from_dict(
        {
            "name": "control",
            "kind": "closed_loop",
            "runs": 1,
            "steps": 120,
            "plant": {"dim": 1},
            "stop": {"margin_C": 0.1, "cem_target_min": 70.0},
            "conditions": [{"name": "nominal"}],
            "controllers": [{"name": "governor"}, {"name": "mpc"}],
            "estimators": [{"name": "ekf"}],
        }
    )
    result = execute_run(make_specs(study)[0])
    assert set(result.metrics) == {"oracle", "governor", "ekf/mpc"}
    mpc, gov = result.metrics["ekf/mpc"], result.metrics["governor"]
    # 120 s is too short to ablate: the control metrics say so
    for m in (mpc, gov):
        assert m["ablated"] == 0.0 and math.isnan(m["time_to_ablation_s"])
        assert m["peak_T_C"] <= 45.9
    # the planner's solve times are kept, the others have none
    assert 0.0 < mpc["median_solve_ms"] <= mpc["worst_solve_ms"]
    assert math.isnan(gov["median_solve_ms"]) and math.isnan(
        result.metrics["oracle"]["worst_solve_ms"]
    )
    # the governor heats harder than the model-based plan: it knows the tissue
    assert gov["cem_delivered_min"] > mpc["cem_delivered_min"] > 0.0
