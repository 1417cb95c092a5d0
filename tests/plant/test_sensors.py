"""Sensor statistics within Monte Carlo standard errors; the estimator-side model."""

from __future__ import annotations

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.sensors import CemMeasurement, CemSensor

N = 200_000


@pytest.mark.parametrize("noise", ["uniform", "gaussian"])
def test_relative_error_has_the_stated_mean_and_variance(noise: str, rng) -> None:
    r, shift = 0.2, -0.1
    cem = rng.uniform(0.1, 100.0, size=N)
    y = CemSensor(random_halfwidth=r, shift=shift, noise=noise).sample(cem, rng)
    rel = y / cem - 1.0
    var = r**2 / 3.0
    # mean: SE = sqrt(var / N); variance: SE = sqrt((m4 - var^2) / N), m4 = 9 var^2 / 5
    # for the uniform and 3 var^2 for the Gaussian.
    m4 = 9.0 / 5.0 * var**2 if noise == "uniform" else 3.0 * var**2
    assert abs(rel.mean() - shift) < 6 * np.sqrt(var / N)
    assert abs(rel.var() - var) < 6 * np.sqrt((m4 - var**2) / N)
    if noise == "uniform":
        assert np.all(np.abs(rel - shift) <= r + 1e-12)


def test_dropouts_are_nan_at_the_stated_rate(rng) -> None:
    y = CemSensor(dropout_prob=0.3).sample(np.ones(N), rng)
    frac = np.isnan(y).mean()
    assert abs(frac - 0.3) < 6 * np.sqrt(0.3 * 0.7 / N)
    np.testing.assert_array_equal(y[~np.isnan(y)], 1.0)


def test_same_seed_same_draws() -> None:
    s = CemSensor(random_halfwidth=0.4, dropout_prob=0.1)
    a = s.sample(np.ones(50), np.random.default_rng(3))
    b = s.sample(np.ones(50), np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)


def test_measurement_model_shapes_and_floor() -> None:
    m = CemMeasurement.for_sensor(0.2)
    assert m.rel_std == pytest.approx(0.2 / np.sqrt(3))
    x = np.array([[45.0, 10.0], [37.0, 0.0]])
    np.testing.assert_array_equal(m.h(x), [[10.0], [0.0]])
    np.testing.assert_array_equal(m.jacobian(x), [[[0.0, 1.0]], [[0.0, 1.0]]])
    R = m.noise(x)
    assert R.shape == (2, 1, 1)
    assert R[0, 0, 0] == pytest.approx(m.rel_std**2 * (100.0 + 0.005**2))
    assert R[1, 0, 0] == pytest.approx((m.rel_std * m.floor_min) ** 2) and R[1, 0, 0] > 0
    # latent states after CEM are not observed
    assert m.jacobian(np.zeros(4)).shape == (1, 4)
    assert CemMeasurement.for_sensor(0.0).rel_std == pytest.approx(0.02)


def test_bad_sensor_settings() -> None:
    with pytest.raises(ConfigError):
        CemSensor(random_halfwidth=-0.1)
    with pytest.raises(ConfigError):
        CemSensor(noise="laplace")
    with pytest.raises(ConfigError):
        CemSensor(dropout_prob=1.0)


def test_measurement_model_one_state_equals_its_row_in_a_batch() -> None:
    m = CemMeasurement.for_sensor(0.2)
    X = np.random.default_rng(5).uniform(0.0, 50.0, (9, 5))
    R, H, h = m.noise(X), m.jacobian(X), m.h(X)
    for i in range(len(X)):
        np.testing.assert_array_equal(m.noise(X[i]), R[i])
        np.testing.assert_array_equal(m.jacobian(X[i]), H[i])
        np.testing.assert_array_equal(m.h(X[i]), h[i])


@pytest.mark.parametrize("shift_index", [None, 4])
def test_linearize_is_h_jacobian_and_noise(shift_index: int | None) -> None:
    """The per-step float path gives what the general calls give, bit for bit."""
    m = CemMeasurement.for_sensor(0.2, dose_index=1, shift_index=shift_index)
    X = np.random.default_rng(6).uniform(-0.5, 50.0, (9, 5))
    for x in (*X, X):  # one state (the fast path), then a batch
        y, H, R = m.linearize(x)
        np.testing.assert_array_equal(y, m.h(x))
        np.testing.assert_array_equal(H, m.jacobian(x))
        np.testing.assert_array_equal(R, m.noise(x))
    y, H, R = m.linearize(X[0])
    if shift_index is not None:
        assert y[0] == X[0, 1] * (1.0 + X[0, 4]) and H[0, 4] == X[0, 1]
    assert y.shape == (1,) and H.shape == (1, 5) and R.shape == (1, 1)
