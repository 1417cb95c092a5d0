"""CEM43 and Arrhenius damage: hand-computed values, batches of series, parameter checks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from plant.dose import (
    HENRIQUES,
    ArrheniusParameters,
    CemParameters,
    arrhenius_damage,
    cem43_rate_per_min,
    cumulative_cem43,
)
from plant.errors import ConfigError

_R_GAS = 8.314462618


def _arrhenius_rate(T_C: float, params: ArrheniusParameters = HENRIQUES) -> float:
    return params.A_per_s * np.exp(-params.Ea_J_per_mol / (_R_GAS * (T_C + 273.15)))


def test_cumulative_cem43_of_a_ramp_by_hand() -> None:
    # Step means 43.5, 44.5, 45.5 C over 30 s steps: 0.5^(-0.5), 0.5^(-1.5), 0.5^(-2.5) per minute.
    rates = [2**0.5, 2**1.5, 2**2.5]
    expected = np.concatenate([[0.0], np.cumsum(rates) * 0.5])
    np.testing.assert_allclose(
        cumulative_cem43([43.0, 44.0, 45.0, 46.0], 30.0), expected, rtol=1e-14
    )


def test_integer_temperatures_give_a_float_dose() -> None:
    # a plain list of integers (e.g. a protocol's set points) is a valid series
    cem = cumulative_cem43([43, 43, 45], 60.0)
    assert cem.dtype == np.float64
    np.testing.assert_allclose(cem, [0.0, 1.0, 1.0 + 2.0], rtol=1e-14)


def test_cumulative_cem43_accumulates_each_series_of_a_batch_separately() -> None:
    batch = np.array([[43.0, 43.0, 43.0], [45.0, 45.0, 45.0]])
    cem = cumulative_cem43(batch, 60.0)
    np.testing.assert_allclose(cem, [[0.0, 1.0, 2.0], [0.0, 4.0, 8.0]], rtol=1e-14)
    for row, series in zip(cem, batch, strict=True):
        np.testing.assert_array_equal(row, cumulative_cem43(series, 60.0))


def test_cumulative_cem43_uses_the_given_constants() -> None:
    params = CemParameters(R_low=0.2, R_high=0.4)
    cem = cumulative_cem43([45.0, 45.0], 60.0, params)
    np.testing.assert_allclose(cem, [0.0, 0.4**-2], rtol=1e-14)
    below = cumulative_cem43([41.0, 41.0], 60.0, params)
    np.testing.assert_allclose(below, [0.0, 0.2**2], rtol=1e-14)


def test_rate_uses_the_breakpoint_of_the_parameters() -> None:
    params = CemParameters(breakpoint_C=44.0)
    # one degree above a 44 C breakpoint: R_high^-1; one below: R_low^1
    np.testing.assert_allclose(cem43_rate_per_min([45.0, 43.0], params), [2.0, 0.25], rtol=1e-14)


def test_arrhenius_uses_the_mean_of_each_steps_end_samples() -> None:
    T = np.array([58.0, 60.0, 62.0, 61.0])
    omega = arrhenius_damage(T, 2.0)
    steps = [_arrhenius_rate(0.5 * (a + b)) * 2.0 for a, b in itertools.pairwise(T)]
    np.testing.assert_allclose(omega, np.concatenate([[0.0], np.cumsum(steps)]), rtol=1e-12)


def test_arrhenius_scales_with_the_step_length() -> None:
    T = np.full(4, 55.0)
    np.testing.assert_allclose(
        arrhenius_damage(T, 0.5), _arrhenius_rate(55.0) * 0.5 * np.arange(4), rtol=1e-12
    )


def test_arrhenius_of_integer_temperatures_is_a_float_integral() -> None:
    omega = arrhenius_damage([60, 60, 60], 1.0)
    assert omega.dtype == np.float64
    np.testing.assert_allclose(omega, _arrhenius_rate(60.0) * np.arange(3), rtol=1e-12)


def test_arrhenius_accumulates_each_series_of_a_batch_separately() -> None:
    batch = np.array([[55.0, 55.0, 55.0], [60.0, 60.0, 60.0]])
    omega = arrhenius_damage(batch, 1.0)
    np.testing.assert_allclose(omega[0], _arrhenius_rate(55.0) * np.arange(3), rtol=1e-12)
    np.testing.assert_allclose(omega[1], _arrhenius_rate(60.0) * np.arange(3), rtol=1e-12)


@pytest.mark.parametrize(
    ("R_low", "R_high"),
    [(0.0, 0.5), (1.0, 0.5), (1.5, 0.5), (0.25, 0.0), (0.25, 1.0), (0.25, 1.5), (-0.1, 0.5)],
)
def test_bases_outside_the_open_unit_interval_are_rejected(R_low: float, R_high: float) -> None:
    with pytest.raises(ConfigError, match=r"R_low and R_high must lie in \(0, 1\)"):
        CemParameters(R_low=R_low, R_high=R_high)


@pytest.mark.parametrize(("R_low", "R_high"), [(1e-9, 0.5), (0.999, 0.5), (0.25, 0.999)])
def test_bases_inside_the_open_unit_interval_are_accepted(R_low: float, R_high: float) -> None:
    p = CemParameters(R_low=R_low, R_high=R_high)
    assert (p.R_low, p.R_high) == (R_low, R_high)


def test_with_errors_keeps_everything_but_R_high() -> None:
    base = CemParameters(R_low=0.3, R_high=0.6, breakpoint_C=42.5)
    assert base.with_errors() == base
    scaled = base.with_errors(0.5)
    assert (scaled.R_low, scaled.breakpoint_C) == (0.3, 42.5)
    assert scaled.R_high == pytest.approx(0.9, rel=1e-15)


def test_single_precision_temperatures_are_computed_in_double_precision() -> None:
    # below 21.5 C, 43 - T is not exact in float32: the rate must use the float64 difference
    T32 = np.array([10.1, 15.3, 20.7], dtype=np.float32)
    np.testing.assert_array_equal(cem43_rate_per_min(T32), cem43_rate_per_min(T32.astype(float)))
