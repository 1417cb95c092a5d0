"""Hypothesis strategies shared by the fuzz tests: nasty numbers, texts and budgets.

The default suite runs each property a fixed, small number of times with the
project's derandomised profile (``tests/conftest.py``), so CI never flakes. With
``NECROTHERM_FUZZ_SECONDS`` set, :func:`run_budgeted` turns a property into a
time-budgeted search (``make fuzz``).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

__all__ = [
    "CASES",
    "FUZZ_SECONDS",
    "nasty_floats",
    "nasty_ints",
    "nasty_number_texts",
    "nasty_texts",
    "property_settings",
    "run_budgeted",
]

#: Total seconds of a long fuzzing run (``make fuzz``); 0 in the default suite.
FUZZ_SECONDS = float(os.environ.get("NECROTHERM_FUZZ_SECONDS", "0") or 0)

#: Cases tried per test in this session, printed by ``tests/fuzz/conftest.py``.
CASES: dict[str, int] = {}

_SUPPRESS = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]


def property_settings(examples: int) -> settings:
    """Settings of a parser property: ``examples`` cases, or 20x as many in a long run.

    Parameters
    ----------
    examples
        Cases of the default suite (it stays fast and deterministic).

    Returns
    -------
    hypothesis.settings
        Derandomised, no deadline, no database (the suite leaves no state behind).
    """
    return settings(
        max_examples=examples * 20 if FUZZ_SECONDS else examples,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=_SUPPRESS,
    )


def count_case(name: str) -> None:
    """Count one case tried by test ``name`` (see :data:`CASES`)."""
    CASES[name] = CASES.get(name, 0) + 1


def run_budgeted(
    name: str,
    make_test: Callable[[settings], Callable[[], None]],
    *,
    examples: int,
    seconds: float,
) -> None:
    """Run a Hypothesis test once (default suite) or in seeded rounds until ``seconds`` pass.

    Parameters
    ----------
    name
        Key of the case counter.
    make_test
        Builds the ``@given`` test under the settings it is handed.
    examples
        Cases per round; the default suite runs one derandomised round.
    seconds
        Time budget of a long run; 0 runs the single default round.
    """
    base = {
        "deadline": None,
        "database": None,
        "suppress_health_check": _SUPPRESS,
        "print_blob": True,
    }
    if not seconds:
        make_test(settings(max_examples=examples, derandomize=True, **base))()
        return
    end = time.monotonic() + seconds
    round_no = 0
    while time.monotonic() < end:
        test = make_test(settings(max_examples=examples, derandomize=False, **base))
        # A fixed seed per round: a long run is reproducible round by round.
        from hypothesis import seed as hyp_seed

        hyp_seed(round_no)(test)()
        round_no += 1


# ------------------------------------------------------------------ strategies
nasty_floats = st.one_of(
    st.sampled_from(
        [
            0.0,
            -0.0,
            1.0,
            -1.0,
            37.0,
            70.0,
            36.999999999,
            70.000000001,
            1e-320,
            5e-324,
            -5e-324,
            1e308,
            -1e308,
            1.7976931348623157e308,
            math.inf,
            -math.inf,
            math.nan,
            2.0**53,
            2.0**63,
            2.0**64,
            0.5,
            -0.999999,
            -1.0000001,
        ]
    ),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-100, max_value=200),
)

nasty_ints = st.one_of(
    st.sampled_from([0, 1, -1, 2, 2**31, 2**53 + 1, 2**63 - 1, -(2**63)]),
    st.integers(min_value=-3, max_value=30),
    st.integers(min_value=-3, max_value=30),
    st.integers(),
    # Beyond TOML's 64-bit integers, and beyond a float.
    st.sampled_from([2**63, 2**64, 10**30, 10**400]),
)


def _number_text(x: float | int) -> str:
    return repr(x) if isinstance(x, float) else str(x)


nasty_number_texts = st.one_of(
    nasty_floats.map(_number_text),
    nasty_ints.filter(lambda i: abs(i) < 10**300).map(str),
    st.sampled_from(
        [
            "",
            " ",
            "nan",
            "NaN",
            "-inf",
            "+Infinity",
            "1e999",
            "-1e999",
            "1_000",
            "0x10",
            "1,5",
            "١٢",  # Arabic-Indic digits: float() accepts them
            "１２",  # full-width digits
            "1e",
            "--1",
            "1 2",
            "\t3\n",
            "0" * 400 + "1",
            "9" * 400,
            "\x00",
            "é",
            "💥",
        ]
    ),
)

nasty_texts = st.one_of(
    st.text(max_size=40),
    st.text(alphabet=st.characters(codec="utf-8"), max_size=40),
    st.sampled_from(["", " ", "\n", "\x00", "-", "--", "-h", "--help", "é", "💥", "a\nb", "."]),
)
