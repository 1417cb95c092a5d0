"""The predictive stop's decision record, and the forecast metrics a run derives from it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.forecast import forecast_peak
from control.interfaces import OFF_C, ControlContext
from control.stop import PredictiveParams, PredictiveStop
from estimators import Gaussian
from studies.config import study_from_dict
from studies.runs import FORECAST_BAND_Z, RunSpec, execute_run
from tests.studies.lag_model import FirstOrderLag


def test_the_stop_records_the_forecast_of_switching_off_now() -> None:
    dyn = FirstOrderLag(a=0.9, q=0.01)
    ctx = ControlContext(dt_s=1.0, steps=50, dynamics=dyn)
    stop = PredictiveStop(ctx, PredictiveParams(T_limit_C=46.0, level_C=70.0, horizon_s=10.0))
    cool = Gaussian(np.array([40.0, 0.0]), np.diag([0.04, 1e-6]))
    assert stop.act(0.0, cool, np.array([0.0])) == 70.0 and stop.decision == {}
    hot = Gaussian(np.array([44.0, 0.0]), np.diag([0.04, 1e-6]))
    assert stop.act(1.0, hot, np.array([0.0])) == OFF_C
    now = forecast_peak(dyn, hot, u_now_C=OFF_C, horizon_steps=10, continue_steps=0)
    assert stop.decision == {"forecast_peak_C": now.mean_C, "forecast_peak_std_C": now.std_C}
    # off now on a first-order lag: the next value is the peak, 0.9 * 44 + 0.1 * 37
    assert now.mean_C == pytest.approx(43.3)


def test_runs_judge_the_forecast_band_against_the_true_peak() -> None:
    study = study_from_dict(
        {
            "name": "fc",
            "kind": "closed_loop",
            "runs": 1,
            "steps": 150,
            "seed": 4,
            "model": "paper",
            "plant": {"dim": 1, "cells_x": 60},
            "stop": {"rules": ["paper", "predictive"]},
            "conditions": [{"random_halfwidth": 0.2, "protocol": "constant:70"}],
            "estimators": ["ekf"],
        }
    )
    res = execute_run(RunSpec(study, 0, 0))
    m = res.metrics["ekf/predictive"]
    assert math.isfinite(m["forecast_peak_C"]) and m["forecast_peak_std_C"] > 0
    inside = abs(m["peak_T_after_stop_C"] - m["forecast_peak_C"]) <= (
        FORECAST_BAND_Z * m["forecast_peak_std_C"]
    )
    assert m["forecast_band_holds"] == float(inside)
    for label in ("ekf/paper", "oracle"):
        assert math.isnan(res.metrics[label]["forecast_peak_C"])
        assert math.isnan(res.metrics[label]["forecast_band_holds"])
