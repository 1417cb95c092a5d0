"""Stop rules: truth tables, and the predictive forecast against the plant's true peak."""

from __future__ import annotations

import numpy as np
import pytest

from control.forecast import forecast_peak, paper_rule, predictive_rule
from estimators import Gaussian
from plant import BioheatOperator, Domain, ResponseStepper
from studies.wiring import assumed_dynamics
from tests.studies.lag_model import FirstOrderLag


@pytest.mark.parametrize(
    ("T_est", "stop"), [(44.0, False), (44.49, False), (44.5, True), (47.0, True)]
)
def test_paper_rule_truth_table(T_est: float, stop: bool) -> None:
    assert paper_rule(T_est, T_limit_C=46.0, buffer_C=1.5) is stop


_Linear = FirstOrderLag


def test_forecast_on_a_linear_model_is_exact() -> None:
    # Peak of a first-order lag after one more step at u = 70: the very next value.
    dyn = _Linear(a=0.9, q=0.01)
    est = Gaussian(np.array([40.0, 0.0]), np.diag([0.04, 1e-6]))
    fc = forecast_peak(dyn, est, u_now_C=70.0, horizon_steps=10)
    assert fc.mean_C == pytest.approx(0.9 * 40 + 0.1 * 70)
    assert fc.time_to_peak_s == 1.0
    # variance: the estimate's, propagated (0.81 * 0.04), plus one step of process noise
    assert fc.std_C == pytest.approx(np.sqrt(0.81 * 0.04 + 0.01), rel=1e-6)
    # The rule stops at the limit itself (>=) and not a hair above it.
    upper = fc.upper_C(2.0)
    assert upper == pytest.approx(43.0 + 2 * fc.std_C, abs=1e-12)
    stop, _ = predictive_rule(dyn, est, u_now_C=70.0, T_limit_C=upper, z=2.0)
    assert stop
    stop, _ = predictive_rule(dyn, est, u_now_C=70.0, T_limit_C=upper + 1e-9, z=2.0)
    assert not stop


def test_forecast_matches_the_plants_true_post_stop_peak() -> None:
    """The shipped NSS forecasts the overshoot after a stop to within 0.15 C."""
    dyn = assumed_dynamics("paper")
    op = BioheatOperator(Domain(dim=1))
    truth = ResponseStepper(op, n_runs=1, max_steps=200)
    x = np.zeros(dyn.dim)
    x[0] = 37.0
    for _ in range(60):
        T_true = truth.step(70.0)[0, 0]
        x = dyn.f(x, np.array([70.0]))
    est = Gaussian(x, np.diag(np.full(dyn.dim, 1e-8)))
    fc = forecast_peak(dyn, est, u_now_C=70.0, horizon_steps=60)
    true_future = truth.forecast(np.array([70.0] + [37.0] * 60))[0, :, 0]
    assert true_future.max() - T_true > 0.6  # the tissue keeps heating after the stop
    assert fc.mean_C == pytest.approx(true_future.max(), abs=0.15)
    assert fc.time_to_peak_s == pytest.approx(1 + np.argmax(true_future), abs=3)
