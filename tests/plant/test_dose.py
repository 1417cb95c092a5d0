"""CEM43 golden values (Sapareto & Dewey 1984) and properties; Arrhenius damage."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant.dose import (
    HENRIQUES,
    CemParameters,
    ablated,
    arrhenius_damage,
    cem43_increment,
    cumulative_cem43,
)

temperatures = st.floats(min_value=30.0, max_value=75.0, allow_nan=False)


@pytest.mark.parametrize(
    ("T_C", "cem_min"), [(43.0, 1.0), (44.0, 2.0), (45.0, 4.0), (42.0, 0.25), (41.0, 0.0625)]
)
def test_sixty_seconds_golden_values(T_C: float, cem_min: float) -> None:
    series = np.full(61, T_C)  # 60 one-second steps at constant T
    assert cumulative_cem43(series, 1.0)[-1] == pytest.approx(cem_min, rel=1e-12)
    assert cem43_increment(T_C, 60.0) == pytest.approx(cem_min, rel=1e-12)


def test_both_branches_give_one_at_the_breakpoint() -> None:
    assert cem43_increment(43.0 - 1e-12, 60.0) == pytest.approx(1.0, rel=1e-9)
    assert cem43_increment(43.0, 60.0) == pytest.approx(1.0)


def test_R_high_error_scales_only_the_upper_branch() -> None:
    params = CemParameters().with_errors(-0.2)
    assert params.R_high == pytest.approx(0.4)
    assert params.R_low == 0.25
    assert cem43_increment(45.0, 60.0, params) == pytest.approx(0.4**-2)
    assert cem43_increment(41.0, 60.0, params) == pytest.approx(0.0625)


@settings(max_examples=60, deadline=None)
@given(st.lists(temperatures, min_size=3, max_size=40), st.integers(1, 38))
def test_dose_is_nonnegative_nondecreasing_and_additive(T: list[float], split: int) -> None:
    series = np.array(T)
    cem = cumulative_cem43(series, 1.0)
    assert cem[0] == 0.0
    assert np.all(np.diff(cem) >= 0)
    s = min(split, len(series) - 1)
    first = cumulative_cem43(series[: s + 1], 1.0)[-1]
    second = cumulative_cem43(series[s:], 1.0)[-1]
    assert first + second == pytest.approx(cem[-1], rel=1e-12, abs=1e-300)


@settings(max_examples=40, deadline=None)
@given(temperatures, temperatures)
def test_dose_increases_with_temperature(a: float, b: float) -> None:
    lo, hi = sorted((a, b))
    assert cem43_increment(lo, 1.0) <= cem43_increment(hi, 1.0)


def test_ablation_threshold() -> None:
    np.testing.assert_array_equal(ablated(np.array([69.9, 70.0, 100.0])), [False, True, True])


def test_arrhenius_constant_temperature() -> None:
    T = np.full(11, 60.0)
    omega = arrhenius_damage(T, 1.0)
    rate = HENRIQUES.A_per_s * np.exp(-HENRIQUES.Ea_J_per_mol / (8.314462618 * 333.15))
    np.testing.assert_allclose(omega, rate * np.arange(11), rtol=1e-12)
    # Omega = 1 after one second where A exp(-Ea / (R T)) = 1: T = Ea / (R ln A), about 60 C.
    T_one_s = HENRIQUES.Ea_J_per_mol / (8.314462618 * np.log(HENRIQUES.A_per_s)) - 273.15
    assert T_one_s == pytest.approx(59.9, abs=0.1)
    assert arrhenius_damage(np.array([T_one_s, T_one_s]), 1.0)[-1] == pytest.approx(1.0)
