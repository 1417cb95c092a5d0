"""Hypothesis strategies shared by the fuzz tests: nasty numbers, texts, protocols.

The default suite runs each property a fixed, small number of times,
derandomised, so CI never flakes. With ``NECROTHERM_FUZZ_SECONDS`` set (``make
fuzz``), the parser properties run 20 times as many cases and the command-line
fuzzer (``test_cli_fuzz.py``) runs for that many seconds.
"""

from __future__ import annotations

import math
import os

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

__all__ = [
    "CASES",
    "FUZZ_SECONDS",
    "PROTOCOL_KINDS",
    "nasty_floats",
    "nasty_ints",
    "nasty_number_texts",
    "nasty_texts",
    "near_valid_protocols",
    "plausible_protocols",
    "property_settings",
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


# ------------------------------------------------------------------ protocols
PROTOCOL_KINDS = ["step-off", "constant", "pulses", "ramp", "piecewise", "random"]
#: Argument counts each kind takes; the fuzzers also try one fewer and one more.
_ARITY = {
    "step-off": (1, 2),
    "constant": (1, 1),
    "pulses": (3, 4),
    "ramp": (3, 4),
    "random": (1, 2),
}


def near_valid_protocols() -> st.SearchStrategy[str]:
    """Known kinds with random numbers, random counts, odd separators and case."""

    @st.composite
    def spec(draw: st.DrawFn) -> str:
        kind = draw(st.sampled_from(PROTOCOL_KINDS))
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
            low, high = _ARITY[base]
            n = draw(st.integers(max(0, low - 1), high + 1))
            body = ",".join(draw(nasty_number_texts) for _ in range(n))
        sep = draw(st.sampled_from([":", ":", ": ", "", "::"]))
        return f"{kind}{sep}{body}"

    return spec()


def plausible_protocols() -> st.SearchStrategy[str]:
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
        kind = draw(st.sampled_from(PROTOCOL_KINDS))
        if kind == "piecewise":
            n = draw(st.integers(1, 6))
            times = sorted(set(draw(st.lists(time_ | st.floats(-1e308, 0), min_size=n))))
            body = ",".join(f"{t!r}={draw(level)!r}" for t in times)
        else:
            low, high = _ARITY[kind]
            n = draw(st.integers(low, high))
            body = ",".join(repr(draw(s)) for s in args[kind][:n])
        return f"{kind}:{body}"

    return spec()
