"""Fuzzing of the protocol parser: a valid protocol inside [37, 70] C, or one ConfigError."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant.errors import ConfigError
from plant.protocols import DEVICE_MAX_C, DEVICE_MIN_C, Protocol, parse
from tests.fuzz.strategies import (
    PROTOCOL_KINDS,
    count_case,
    nasty_texts,
    near_valid_protocols,
    plausible_protocols,
    property_settings,
)

STEPS = (1, 2, 7, 300)


def _check(spec: str) -> None:
    """The contract: a finite protocol inside the device range, or ConfigError."""
    try:
        protocol = parse(spec)
    except ConfigError as exc:
        assert "\n" not in str(exc), "an error is one line"
        return
    assert isinstance(protocol, Protocol)
    for steps in STEPS:
        u = protocol.values(steps, 1.0)
        assert u.shape == (steps,)
        assert np.all(np.isfinite(u)), (spec, u)
        assert np.all((u >= DEVICE_MIN_C) & (u <= DEVICE_MAX_C)), (spec, u)


@property_settings(200)
@given(near_valid_protocols())
def test_near_valid_specs(spec: str) -> None:
    count_case("protocols/near_valid")
    _check(spec)


@property_settings(150)
@given(
    st.one_of(
        nasty_texts,
        st.builds(lambda k, t: f"{k}:{t}", st.sampled_from(PROTOCOL_KINDS), nasty_texts),
    )
)
def test_arbitrary_text(spec: str) -> None:
    count_case("protocols/arbitrary_text")
    _check(spec)


@property_settings(200)
@given(plausible_protocols())
def test_plausible_specs(spec: str) -> None:
    count_case("protocols/plausible")
    _check(spec)


def test_non_string_spec_is_a_config_error() -> None:
    with pytest.raises(ConfigError):
        parse(None)  # type: ignore[arg-type]


# ------------------------------------------------ regressions found by the fuzzer
@pytest.mark.parametrize("spec", ["random:0,1e-300", "random:1,1e-20", "random:0,5e-324"])
def test_random_with_a_vanishing_hold_gives_valid_levels(spec: str) -> None:
    # Was IndexError: t / hold_s overflowed the int cast to INT64_MIN.
    u = parse(spec).values(300)
    assert np.all(np.isfinite(u)) and u.min() >= DEVICE_MIN_C and u.max() <= DEVICE_MAX_C


def test_random_with_a_tiny_hold_draws_one_level_per_step() -> None:
    # Was MemoryError: one level drawn for each of 2.7e12 hold periods.
    u = parse("random:0,3.690216871614941e-13").values(300)
    assert len(np.unique(u)) == 300


def test_random_with_hold_of_a_step_or_more_is_unchanged() -> None:
    # Level i is still the generator's i-th draw for [i hold, (i + 1) hold).
    levels = np.random.default_rng(7).uniform(DEVICE_MIN_C, DEVICE_MAX_C, size=4)
    np.testing.assert_array_equal(parse("random:7,25").values(100), np.repeat(levels, 25))


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("piecewise:-2.225073858507e-311=37.0,1e-320=38.0", 38.0),
        ("piecewise:-1e-320=37,0=70,5=40", 70.0),
    ],
)
def test_piecewise_with_subnormal_knot_spacing(spec: str, expected: float) -> None:
    # Was [inf]: np.interp's slope (1 C over 2e-311 s) overflowed.
    u = parse(spec).values(3)
    assert u[0] == pytest.approx(expected) and np.all(np.isfinite(u))


def test_piecewise_between_ordinary_knots_is_np_interp() -> None:
    u = parse("piecewise:0=37,10=57,20=57,33.3=41").values(40)
    np.testing.assert_array_equal(
        u, np.interp(np.arange(40.0), [0, 10, 20, 33.3], [37, 57, 57, 41])
    )


def test_ramp_with_a_subnormal_duration_warns_nothing() -> None:
    # Was a RuntimeWarning (overflow in divide), printed on a CLI user's stderr.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert parse("ramp:37,70,5e-324").values(3).tolist() == [37.0, 37.0, 37.0]
