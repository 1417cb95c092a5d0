"""The consistency summary over runs: unfactorable covariances are counted, not dropped."""

from __future__ import annotations

import numpy as np
import pytest

from studies.aggregate import consistency
from studies.report import _open_loop_table
from studies.runs import RunResult


def _run(r: int, cov_T: float) -> RunResult:
    K1 = 6
    T = np.linspace(37.0, 42.0, K1)
    cem = np.linspace(0.0, 1.0, K1)
    cov = np.tile(np.diag([cov_T, 0.01]), (K1, 1, 1))
    series = {
        "T_mean_C": T + 0.1,
        "T_true_C": T,
        "cem_mean_min": cem,
        "cem_true_min": cem,
        "cov": cov,
        "nis": np.full(K1, 1.0),
    }
    return RunResult("c", r, {"ekf": series}, {"ekf": {}})


def test_a_run_without_a_factorable_covariance_is_counted() -> None:
    runs = [_run(0, 0.01), _run(1, -1.0), _run(2, 0.01)]
    c = consistency(runs, "ekf")
    assert c["nees"]["unfactored_runs"] == 1
    # The two good runs: (0.1^2 / 0.01) + 0 = 1 at every step.
    assert c["nees"]["mean"] == pytest.approx(1.0, rel=1e-12)
    assert consistency([_run(0, 0.01)], "ekf")["nees"]["unfactored_runs"] == 0
    # The run claiming a negative T variance has no NEES of T either (infinite, left out).
    assert c["nees_T"]["mean"] == pytest.approx(1.0, rel=1e-12)


def test_the_report_shows_the_share_of_steps_inside_the_band_and_the_count() -> None:
    runs = [_run(0, 0.01), _run(1, -1.0), _run(2, 0.01)]
    record = {"estimator": "ekf", "metrics": {}, "consistency": consistency(runs, "ekf")}
    row = _open_loop_table([record])[2]
    c = record["consistency"]
    # T errors of 0.1 C with variance 0.01: a NEES of T of 1 at every step.
    assert c["nees_T"]["mean"] == pytest.approx(1.0, rel=1e-12)
    inside = c["nees_T"]["inside"]
    assert f"1.00 ({inside * 100:.0f} %; 1 run without a joint NEES)" in row
