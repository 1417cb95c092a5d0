"""Fuzzing of the protocol parser: a valid protocol inside [37, 70] C, or one ConfigError."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant.errors import ConfigError
from plant.protocols import DEVICE_MAX_C, DEVICE_MIN_C, Protocol, parse
from tests.fuzz.strategies import count_case, nasty_number_texts, nasty_texts, property_settings

KINDS = ["step-off", "constant", "pulses", "ramp", "piecewise", "random"]
#: Argument counts each kind takes; the fuzzer also tries one fewer and one more.
ARITY = {"step-off": (1, 2), "constant": (1, 1), "pulses": (3, 4), "ramp": (3, 4), "random": (1, 2)}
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


def _near_valid() -> st.SearchStrategy[str]:
    """Known kinds with random numbers, random counts, odd separators and case."""

    @st.composite
    def spec(draw: st.DrawFn) -> str:
        kind = draw(st.sampled_from(KINDS))
        kind = draw(st.sampled_from([kind, kind.upper(), f" {kind} ", kind.title()]))
        base = kind.strip().lower()
        if base == "piecewise":
            n = draw(st.integers(0, 5))
            pairs = [
                f"{draw(nasty_number_texts)}{draw(st.sampled_from(['=', '==', '', '=']))}"
                f"{draw(nasty_number_texts)}"
                for _ in range(n)
            ]
            body = ",".join(pairs)
        else:
            low, high = ARITY[base]
            n = draw(st.integers(max(0, low - 1), high + 1))
            body = ",".join(draw(nasty_number_texts) for _ in range(n))
        sep = draw(st.sampled_from([":", ":", ": ", "", "::"]))
        return f"{kind}{sep}{body}"

    return spec()


@property_settings(200)
@given(_near_valid())
def test_near_valid_specs(spec: str) -> None:
    count_case("protocols/near_valid")
    _check(spec)


@property_settings(150)
@given(
    st.one_of(
        nasty_texts,
        st.builds(lambda k, t: f"{k}:{t}", st.sampled_from(KINDS), nasty_texts),
    )
)
def test_arbitrary_text(spec: str) -> None:
    count_case("protocols/arbitrary_text")
    _check(spec)


def _plausible() -> st.SearchStrategy[str]:
    """Each kind with numbers drawn per argument: mostly in range, some at or past its edges."""
    time_ = st.one_of(
        st.floats(0, 1e4),
        st.floats(1e-320, 1e-3),
        st.floats(1e4, 1e308),
        st.sampled_from([0.0, 5e-324, 1.0, 0.5, 1e-9]),
    )
    level = st.one_of(st.floats(37, 70), st.sampled_from([37.0, 70.0]), st.floats(0, 100))
    seed = st.one_of(st.integers(0, 2**64), st.sampled_from([0, 2**63, 10**20]))
    count = st.one_of(st.integers(1, 10), st.sampled_from([1e15, 2**63, 1e300]))
    args = {
        "step-off": [time_, level],
        "constant": [level],
        "pulses": [time_, time_, count, level],
        "ramp": [level, level, time_, time_],
        "random": [seed, time_],
    }

    @st.composite
    def spec(draw: st.DrawFn) -> str:
        kind = draw(st.sampled_from(KINDS))
        if kind == "piecewise":
            n = draw(st.integers(1, 6))
            times = sorted(set(draw(st.lists(time_ | st.floats(-1e308, 0), min_size=n))))
            body = ",".join(f"{t!r}={draw(level)!r}" for t in times)
        else:
            low, high = ARITY[kind]
            n = draw(st.integers(low, high))
            body = ",".join(repr(draw(s)) for s in args[kind][:n])
        return f"{kind}:{body}"

    return spec()


@property_settings(200)
@given(_plausible())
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
