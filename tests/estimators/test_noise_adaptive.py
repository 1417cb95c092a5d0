"""The sensor's noise level learned online (:mod:`estimators.noise_adaptive`)."""

from __future__ import annotations

import math
from functools import partial

import numpy as np
import pytest

from estimators import (
    EstimatorConfigError,
    Gaussian,
    LinearDynamics,
    LinearMeasurement,
    NoiseAdaptive,
    NoiseScaleConfig,
    create,
    registry,
)
from estimators.noise_adaptive import ScaledNoise, sensor_share
from estimators.testing import check_estimator
from plant.sensors import CemMeasurement

#: A prior that no run of the conformance suite can move: the wrapper is its estimator.
RIGID = NoiseScaleConfig(prior_readings=1e13)


def _wrapped(name, dynamics, measurement, config=None, rng=None):
    return NoiseAdaptive(registry.create(name, dynamics, measurement, config, rng), RIGID)


def _checks():
    out = []
    for name in ("ekf", "ukf", "pf", "fls"):
        conformance = dict(registry.get(name).conformance)
        for check in check_estimator(partial(_wrapped, name), name=f"na-{name}", **conformance):
            out.append(pytest.param(check, id=check.__name__))
    return out


@pytest.mark.parametrize("check", _checks())
def test_a_wrapper_with_a_rigid_prior_passes_the_conformance_suite(check) -> None:
    check()


def _random_constant(R: float = 1.0) -> tuple[LinearDynamics, LinearMeasurement]:
    return LinearDynamics([[1.0]], [[0.0]], [[0.0]]), LinearMeasurement([[1.0]], [[R]])


def test_one_reading_moves_the_scale_by_the_expected_squared_residual_under_the_posterior():
    dyn, meas = _random_constant(R=2.0)
    est = NoiseAdaptive(create("ekf", dyn, meas), NoiseScaleConfig(prior_readings=4.0))
    est.reset(Gaussian([0.0], [[3.0]]))
    assert est.noise_scale == 1.0
    y = 5.0
    est.step(0.0, y)
    # the Kalman update at scale 1: gain 3 / 5, posterior mean 3, variance 6 / 5
    m, P = 3.0 * y / 5.0, 3.0 * 2.0 / 5.0
    q = ((y - m) ** 2 + P) / 2.0
    assert est.estimate.mean[0] == pytest.approx(m, rel=1e-14)
    assert est.noise_scale == pytest.approx((2.0 + q / 2.0) / (2.0 + 0.5), rel=1e-14)
    # the next update runs at that scale: gain P / (P + lambda R)
    lam = est.noise_scale
    est.step(0.0, y)
    gain = P / (P + lam * 2.0)
    assert est.estimate.mean[0] == pytest.approx(m + gain * (y - m), rel=1e-13)


@pytest.mark.parametrize(
    ("true_scale", "rel", "nees_low"), [(4.0, 0.1, 0.85), (1.0, 0.1, 0.85), (0.25, 0.4, 0.7)]
)
def test_the_scale_settles_on_the_true_one_and_the_filter_is_consistent(
    true_scale, rel, nees_low
) -> None:
    """A random walk seen through a sensor ``true_scale`` times noisier (in variance)
    than assumed: the learned scale ends near the truth, and the mean NEES of the
    wrapped Kalman filter near 1 where the plain one's is not. A sensor better than
    assumed is learned more slowly (the steps at the prior's scale stay in the sums:
    0.33 after 400 steps, 0.29 after 1500), and the filter errs on the wide side."""
    q, r = 0.05, 1.0
    dyn = LinearDynamics([[1.0]], [[0.0]], [[q]])
    meas = LinearMeasurement([[1.0]], [[r]])
    rng = np.random.default_rng(11)
    runs, steps = 60, 400
    scales, nees_wrapped, nees_plain = [], [], []
    for _ in range(runs):
        x = rng.normal(0.0, 1.0)
        wrapped = NoiseAdaptive(create("ekf", dyn, meas))
        plain = create("ekf", dyn, meas)
        for est in (wrapped, plain):
            est.reset(Gaussian([0.0], [[1.0]]))
        for _ in range(steps):
            x += rng.normal(0.0, math.sqrt(q))
            y = x + rng.normal(0.0, math.sqrt(true_scale * r))
            for est, out in ((wrapped, nees_wrapped), (plain, nees_plain)):
                g = est.step(0.0, y)
                out.append((x - g.mean[0]) ** 2 / g.cov[0, 0])
        scales.append(wrapped.noise_scale)
    assert np.median(scales) == pytest.approx(true_scale, rel=rel)
    # the mean of runs * steps NEES values of 1 dof (correlated in time: a wide band)
    assert nees_low < np.mean(nees_wrapped) < 1.15
    if true_scale != 1.0:
        assert not 0.85 < np.mean(nees_plain) < 1.15


def test_readings_of_a_zero_dose_teach_nothing_about_the_sensor() -> None:
    meas = CemMeasurement.for_sensor(0.2)
    x = np.array([[37.0, 0.0], [40.0, 0.005], [45.0, 3.0]])
    np.testing.assert_allclose(sensor_share(meas, x), [0.0, 0.5, 9.0 / (9.0 + 0.005**2)])
    scaled = ScaledNoise(meas, 4.0)
    R = meas.noise(x)[:, 0, 0]
    np.testing.assert_allclose(scaled.noise(x)[:, 0, 0], R * [1.0, 2.5, 1.0 + 3.0 * 9.0 / 9.000025])
    for xi in x:  # one state, through linearize (the EKF's call) as through noise
        np.testing.assert_allclose(scaled.linearize(xi)[2], scaled.noise(xi), rtol=1e-15)
    # a filter that sees only zero doses keeps the assumed noise
    from tests.estimators.conftest import DoseToy

    est = NoiseAdaptive(create("ekf", DoseToy(), meas))
    est.reset(Gaussian([37.0, 0.0], np.diag([0.25, 1e-8])))
    for _ in range(30):
        est.step(37.0, 0.0)
    assert est.noise_scale == pytest.approx(1.0, abs=1e-3)  # counted fully: 0.25


def test_a_measurement_without_a_sensor_share_scales_all_of_r() -> None:
    meas = LinearMeasurement([[1.0, 0.0]], [[2.0]])
    np.testing.assert_array_equal(ScaledNoise(meas, 3.0).noise(np.zeros(2)), [[6.0]])
    assert sensor_share(meas, np.zeros((4, 2))).shape == (4,)


def test_bad_configurations_are_one_line_errors() -> None:
    for bad in (0.0, -1.0, math.inf, True, "10"):
        with pytest.raises(EstimatorConfigError, match="prior_readings must be a positive"):
            NoiseScaleConfig(prior_readings=bad)  # type: ignore[arg-type]
    dyn, meas = _random_constant()
    with pytest.raises(EstimatorConfigError, match="uses no measurements"):
        NoiseAdaptive(create("openloop", dyn, meas))
    with pytest.raises(EstimatorConfigError, match="must be an Estimator"):
        NoiseAdaptive(dyn)  # type: ignore[arg-type]


def test_reset_forgets_the_learned_scale_and_the_runs_repeat() -> None:
    dyn, meas = _random_constant()
    est = NoiseAdaptive(create("pf", dyn, meas, None, np.random.default_rng(3)))
    ys = np.random.default_rng(4).normal(0.0, 3.0, 40)
    means = []
    for _ in range(2):
        est.reset(Gaussian([0.0], [[1.0]]))
        means.append([est.step(0.0, y).mean[0] for y in ys])
        assert est.noise_scale > 2.0
    np.testing.assert_array_equal(means[0], means[1])


def test_a_bank_learns_from_its_members_not_from_the_grid_cells_widths() -> None:
    """Over ``mm`` the expected squared residual is the weighted sum of the members'
    (the expectation under the mixture it is), each at its own mean and covariance;
    the grid cells' widths that its :attr:`estimate` reports are not noise."""
    from estimators.augment import ConstantStates
    from estimators.testing import linear_problem

    base = linear_problem(np.random.default_rng(3), steps=5)
    dyn = ConstantStates(base.dynamics, ("bias",), walk_std=0.01)
    R = base.measurement.R
    meas = LinearMeasurement([[1.0, 0.5, 1.0]], R)
    prior = Gaussian([*base.prior.mean, 0.0], np.diag([0.5, 0.3, 0.35**2]))
    nu = 4.0
    est = NoiseAdaptive(create("mm", dyn, meas, {"points": 3}), NoiseScaleConfig(prior_readings=nu))
    est.reset(prior)
    y = base.y[0] + 0.7
    est.step(base.u[0], y)
    w, m, P = est.inner.weights, est.inner.member_means, est.inner.member_covs
    H = meas.H[0]
    q = [((y[0] - H @ m[i]) ** 2 + H @ P[i] @ H) / R[0, 0] for i in range(3)]
    expected = (nu / 2 + float(w @ q) / 2) / (nu / 2 + 0.5)
    assert est.noise_scale == pytest.approx(expected, rel=1e-12)
    # the mixture's one Gaussian, cell widths included, reads more noise
    g = est.estimate
    q_mix = ((y[0] - H @ g.mean) ** 2 + H @ g.cov @ H) / R[0, 0]
    assert (nu / 2 + q_mix / 2) / (nu / 2 + 0.5) > 1.05 * expected
