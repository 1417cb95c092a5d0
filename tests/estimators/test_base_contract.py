"""The Estimator base class: order of calls, missing measurements, observed subsets, repr."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import (
    EstimatorError,
    ExtendedKalmanFilter,
    Gaussian,
    LinearDynamics,
    LinearMeasurement,
    PFConfig,
    create,
)
from estimators.base import _ObservedSubset

DYN = LinearDynamics(0.9 * np.eye(2), np.ones((2, 1)), 0.1 * np.eye(2))
PRIOR = Gaussian([0.0, 1.0], np.eye(2))


class _Quadratic:
    """Two state-dependent outputs: h = (x0^2, x0 x1), R = diag(1 + x0^2, 2 + x1^2)."""

    output_names = ("a", "b")

    def h(self, x):
        x = np.asarray(x, dtype=float)
        return np.stack([x[..., 0] ** 2, x[..., 0] * x[..., 1]], axis=-1)

    def jacobian(self, x):
        x = np.asarray(x, dtype=float)
        H = np.zeros((*x.shape[:-1], 2, 2))
        H[..., 0, 0] = 2 * x[..., 0]
        H[..., 1, 0] = x[..., 1]
        H[..., 1, 1] = x[..., 0]
        return H

    def noise(self, x):
        x = np.asarray(x, dtype=float)
        R = np.zeros((*x.shape[:-1], 2, 2))
        R[..., 0, 0] = 1 + x[..., 0] ** 2
        R[..., 1, 1] = 2 + x[..., 1] ** 2
        R[..., 0, 1] = R[..., 1, 0] = 0.1 * x[..., 0]
        return R


def test_observed_subset_selects_names_outputs_jacobian_rows_and_noise_block() -> None:
    meas = _Quadratic()
    sub = _ObservedSubset(meas, np.array([1]))
    x = np.array([[2.0, 3.0], [-1.0, 0.5]])
    assert sub.output_names == ("b",)
    np.testing.assert_array_equal(sub.h(x), [[6.0], [-0.5]])
    np.testing.assert_array_equal(sub.jacobian(x), meas.jacobian(x)[:, 1:, :])
    np.testing.assert_array_equal(sub.noise(x), [[[11.0]], [[2.25]]])
    both = _ObservedSubset(meas, np.array([1, 0]))
    assert both.output_names == ("b", "a")
    np.testing.assert_array_equal(both.noise(x[0]), [[11.0, 0.2], [0.2, 5.0]])


def test_update_before_reset_is_an_error() -> None:
    ekf = ExtendedKalmanFilter(DYN, LinearMeasurement(np.eye(2), np.eye(2)))
    with pytest.raises(EstimatorError, match=r"reset\(prior\) first"):
        ekf.update([1.0, 2.0])
    with pytest.raises(EstimatorError, match=r"reset\(prior\) first"):
        ekf.update([np.nan, np.nan])


def test_a_missing_update_after_an_update_keeps_the_diagnostics_but_not_the_flag() -> None:
    ekf = ExtendedKalmanFilter(DYN, LinearMeasurement(np.eye(2), np.eye(2)))
    ekf.reset(PRIOR)
    ekf.predict(0.5)
    ekf.update([1.0, 2.0])
    done = ekf.last_step
    assert done.updated and math.isfinite(done.nis)
    before = ekf.estimate
    ekf.update([np.nan, np.nan])
    info = ekf.last_step
    assert info.updated is False
    assert info.nis == done.nis
    np.testing.assert_array_equal(info.innovation, done.innovation)
    np.testing.assert_array_equal(info.innovation_cov, done.innovation_cov)
    np.testing.assert_array_equal(ekf.estimate.mean, before.mean)
    np.testing.assert_array_equal(ekf.estimate.cov, before.cov)


def test_a_missing_update_after_a_predict_changes_nothing() -> None:
    pf = create(
        "pf",
        DYN,
        LinearMeasurement(np.eye(2), np.eye(2)),
        PFConfig(n_particles=50),
        np.random.default_rng(1),
    )
    pf.reset(PRIOR)
    pf.predict(0.5)
    info = pf.last_step
    pf.update([np.nan, np.nan])
    assert pf.last_step is info and not info.updated
    assert info.ess == pytest.approx(50.0, rel=1e-12)


def test_repr_names_the_class_and_its_config() -> None:
    ekf = ExtendedKalmanFilter(DYN, LinearMeasurement(np.eye(2), np.eye(2)))
    assert repr(ekf) == f"ExtendedKalmanFilter({ekf.config!r})"
    pf = create("pf", DYN, LinearMeasurement(np.eye(2), np.eye(2)), None, np.random.default_rng(0))
    assert repr(pf).startswith("ParticleFilter(PFConfig(n_particles=2000")
