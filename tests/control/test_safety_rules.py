"""Stop rules on models with analytic answers: sigma points, the peak forecast, its cut-off."""

from __future__ import annotations

import numpy as np
import pytest

from control.forecast import PeakForecast, _sigma_points, forecast_peak, predictive_rule
from estimators import Gaussian
from tests.studies.lag_model import FirstOrderLag

_Lag = FirstOrderLag


class _InputGain:
    """x[k+1] = g(u) x on the first state, with g(u) = u / 100 and Q = diag(u / 1000, 0).

    Both the Jacobian and the process noise depend on the input, as they do for a
    learned model.
    """

    state_names = ("T_C", "CEM_min")
    dim = 2
    dt_s = 1.0

    def f(self, x, u):
        x = np.array(x, dtype=float)
        x[..., 0] = x[..., 0] * float(np.asarray(u)[0]) / 100.0
        return x

    def jacobian(self, x, u):  # one state, or a batch with an input per state
        g = np.asarray(u, dtype=float)[..., 0] / 100.0
        F = np.zeros((*g.shape, 2, 2))
        F[..., 0, 0], F[..., 1, 1] = g, 1.0
        return F, np.zeros((*g.shape, 2, 1))

    def process_noise(self, x, u):
        Q = np.zeros((*np.shape(u)[:-1], 2, 2))
        Q[..., 0, 0] = np.asarray(u, dtype=float)[..., 0] / 1000.0
        return Q


class _Scripted:
    """The first state follows a fixed profile, step after step (the second counts steps)."""

    state_names = ("T_C", "step")
    dim = 2
    dt_s = 1.0

    def __init__(self, profile) -> None:
        self.profile = np.asarray(profile, dtype=float)

    def f(self, x, u):
        x = np.array(x, dtype=float)
        k = np.rint(x[..., 1]).astype(int)
        x[..., 0] = self.profile[k]
        x[..., 1] = k + 1
        return x

    def jacobian(self, x, u):
        lead = np.shape(x)[:-1]
        return np.zeros((*lead, 2, 2)), np.zeros((*lead, 2, 1))

    def process_noise(self, x, u):
        return np.zeros((*np.shape(x)[:-1], 2, 2))


def _known(x0: float, var: float = 0.0, n: int = 2) -> Gaussian:
    mean = np.zeros(n)
    mean[0] = x0
    cov = np.zeros((n, n))
    cov[0, 0] = var
    return Gaussian(mean, cov)


@pytest.mark.parametrize(("n", "kappa"), [(1, 2.0), (2, 1.0), (3, 0.0), (5, 0.0)])
def test_sigma_point_weights(n: int, kappa: float) -> None:
    points, w = _sigma_points(np.zeros(n), np.eye(n))
    assert points.shape == (2 * n + 1, n)
    assert w[0] == pytest.approx(kappa / (n + kappa))
    np.testing.assert_allclose(w[1:], 1.0 / (2 * (n + kappa)))
    assert w.sum() == pytest.approx(1.0)


def test_sigma_points_reproduce_mean_and_covariance() -> None:
    mean = np.array([40.0, 2.0])
    cov = np.array([[0.5, 0.1], [0.1, 0.2]])
    points, w = _sigma_points(mean, cov)
    np.testing.assert_allclose(w @ points, mean, rtol=1e-14)
    d = points - mean
    np.testing.assert_allclose((d * w[:, None]).T @ d, cov, rtol=1e-9)
    # n = 2, kappa = 1: offsets are the columns of chol(3 cov)
    np.testing.assert_allclose(d[1:3], np.linalg.cholesky(3.0 * cov).T, rtol=1e-9)


def test_a_known_state_gives_sigma_points_at_the_mean() -> None:
    points, _ = _sigma_points(np.array([40.0, 1.0]), np.zeros((2, 2)))
    np.testing.assert_allclose(points, np.tile([40.0, 1.0], (5, 1)), rtol=0, atol=1e-10)


def test_forecast_while_heating_from_below_peaks_at_the_horizon() -> None:
    # Start at 30 C with one more step at 30 (no change), then 60 steps towards the
    # default off level of 37 C: T_k = 37 - 7 0.9^k, highest at the horizon's end.
    a, q, var0 = 0.9, 0.01, 0.04
    dyn = _Lag(a=a, q=q, dt_s=2.0)
    fc = forecast_peak(dyn, _known(30.0, var0), u_now_C=30.0)
    assert fc.mean_C == pytest.approx(37.0 - 7.0 * a**60, rel=1e-12)
    assert fc.time_to_peak_s == 61 * 2.0
    # spread of the peaks: a^61 times the initial sd; model error: q summed over 61 steps
    model_var = q * (1 - a ** (2 * 61)) / (1 - a**2)
    assert fc.std_C == pytest.approx(np.sqrt(a ** (2 * 61) * var0 + model_var), rel=1e-9)


def test_forecast_uses_the_given_off_level_and_horizon() -> None:
    dyn = _Lag(a=0.5)
    fc = forecast_peak(dyn, _known(30.0), u_now_C=30.0, u_off_C=40.0, horizon_steps=3)
    assert fc.mean_C == pytest.approx(40.0 - 10.0 * 0.5**3, rel=1e-14)
    assert fc.time_to_peak_s == 4.0


def test_forecast_evaluates_jacobian_and_noise_at_each_steps_input() -> None:
    # one step at u = 110 (gain 1.1, q = 0.11), then off at 50 (gain 0.5, q = 0.05): the
    # peak is the first step, where the model variance is 0.11 and the spread 1.1^2 var0.
    var0 = 0.5
    fc = forecast_peak(_InputGain(), _known(40.0, var0), u_now_C=110.0, u_off_C=50.0)
    assert fc.mean_C == pytest.approx(44.0, rel=1e-12)
    assert fc.time_to_peak_s == 1.0
    assert fc.std_C == pytest.approx(np.sqrt(1.21 * var0 + 0.11), rel=1e-9)
    # and when the peak comes later: gain 1.2 during three continued steps
    fc = forecast_peak(_InputGain(), _known(40.0), u_now_C=120.0, u_off_C=50.0, continue_steps=3)
    assert fc.mean_C == pytest.approx(40.0 * 1.2**3, rel=1e-12)
    # P = 1.44 (1.44 * 0.12 + 0.12) + 0.12
    assert fc.std_C == pytest.approx(np.sqrt(1.44 * (1.44 * 0.12 + 0.12) + 0.12), rel=1e-9)


@pytest.mark.parametrize(
    ("profile", "peak", "i_peak"),
    [
        # two falls in a row after the stop: the later rise is not looked for
        ([40.0, 41.0, 40.5, 40.2, 45.0, 44.0], 41.0, 1),
        # one fall, then a rise: keep looking
        ([40.0, 42.0, 41.0, 41.5, 45.0, 44.0], 45.0, 4),
        ([40.0, 41.0, 40.5, 40.8, 45.0, 44.0], 45.0, 4),
        ([42.0, 41.0, 41.5, 41.2, 45.0, 44.0], 45.0, 4),
        # a flat step is not a fall
        ([40.0, 42.0, 41.0, 41.0, 45.0, 44.0], 45.0, 4),
        ([40.0, 42.0, 42.0, 41.0, 45.0, 44.0], 45.0, 4),
        # falls while the input is still on (step 0 to 2) do not count
        ([42.0, 41.0, 40.0, 43.0, 42.0, 41.0], 43.0, 3),
    ],
)
def test_forecast_stops_looking_after_two_falls_running(profile, peak, i_peak) -> None:
    fc = forecast_peak(_Scripted(profile + [0.0] * 10), _known(37.0), u_now_C=70.0, horizon_steps=8)
    assert fc.mean_C == pytest.approx(peak, abs=1e-9)
    assert fc.time_to_peak_s == i_peak + 1


def test_predictive_rule_defaults_are_z_2_and_a_60_step_horizon() -> None:
    dyn = _Lag(a=0.9, q=0.01)
    est = _known(30.0, 0.04)
    fc = forecast_peak(dyn, est, u_now_C=30.0, horizon_steps=60)
    limit = fc.upper_C(2.0) + 1e-9
    stop, got = predictive_rule(dyn, est, u_now_C=30.0, T_limit_C=limit)
    assert got == fc
    assert not stop
    stop, _ = predictive_rule(dyn, est, u_now_C=30.0, T_limit_C=fc.upper_C(2.0) - 1e-9)
    assert stop


def test_predictive_rule_passes_its_horizon_on() -> None:
    dyn = _Lag(a=0.9)
    stop, fc = predictive_rule(dyn, _known(30.0), u_now_C=30.0, T_limit_C=50.0, horizon_steps=5)
    assert fc.time_to_peak_s == 6.0
    assert fc.mean_C == pytest.approx(37.0 - 7.0 * 0.9**5, rel=1e-12)
    assert not stop


def test_predictive_rule_stops_inside_the_margin() -> None:
    dyn = _Lag(a=0.9, q=0.01)
    est = _known(30.0, 0.04)
    upper = forecast_peak(dyn, est, u_now_C=30.0).upper_C(1.0)
    # the upper bound is 0.5 C below the limit: inside a 1 C margin, outside a 0.25 C one
    stop, _ = predictive_rule(dyn, est, u_now_C=30.0, T_limit_C=upper + 0.5, margin_C=1.0, z=1.0)
    assert stop
    stop, _ = predictive_rule(dyn, est, u_now_C=30.0, T_limit_C=upper + 0.5, margin_C=0.25, z=1.0)
    assert not stop


def test_upper_bound() -> None:
    assert PeakForecast(mean_C=45.0, std_C=0.5, time_to_peak_s=3.0).upper_C(2.0) == 46.0
