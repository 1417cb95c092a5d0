"""Checks of the numbers a user can give, one function per concept.

Every parameter a user sets (an option, a protocol argument, a study field) goes
through one of these, so the same concept is accepted in the same range wherever
it is given, and a rejection is one :class:`~plant.errors.ConfigError` line that
names the parameter and the range allowed. The command line wraps them as
``argparse`` types (:mod:`studies.commands._common`); the dataclasses call them
in ``__post_init__``.
"""

from __future__ import annotations

import math
import numbers

from plant.errors import ConfigError

__all__ = [
    "BODY_TEMPERATURE_RANGE_C",
    "GAUSSIAN_SENSOR_SIGMAS",
    "MAX_STD",
    "check_body_temperature",
    "check_count",
    "check_finite",
    "check_fraction",
    "check_nonnegative",
    "check_positive",
    "check_relative_error",
    "check_seed",
    "check_sensor_factors",
    "check_std",
]

#: A Gaussian sensor error is accepted when 1 + shift stays this many standard
#: deviations above zero: a sensed dose below zero then has probability < 3e-7.
GAUSSIAN_SENSOR_SIGMAS = 5.0


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    try:
        return float(value)
    except OverflowError:  # an integer beyond a float's range
        raise ConfigError(
            f"{name} must be a finite number, got an integer of {len(str(abs(int(value))))} digits"
        ) from None


def check_finite(name: str, value: object) -> float:
    """Return ``value`` as a float; reject NaN, infinities and non-numbers.

    Parameters
    ----------
    name
        How the user knows the parameter (an option such as ``--shift`` or a
        field such as ``d_alpha``); it leads the error message.
    value
        The number to check.
    """
    v = _number(name, value)
    if not math.isfinite(v):
        raise ConfigError(f"{name} must be a finite number, got {v}")
    return v


#: Body temperatures a living patient may have (C): deep hypothermia to high fever.
BODY_TEMPERATURE_RANGE_C = (30.0, 42.0)


def check_body_temperature(name: str, value: object) -> float:
    """A body temperature (C) within :data:`BODY_TEMPERATURE_RANGE_C`."""
    v = check_finite(name, value)
    lo, hi = BODY_TEMPERATURE_RANGE_C
    if not lo <= v <= hi:
        raise ConfigError(f"{name} must lie in [{lo:g}, {hi:g}] C, got {v:g}")
    return v


def check_positive(name: str, value: object) -> float:
    """A finite number > 0."""
    v = check_finite(name, value)
    if not v > 0:
        raise ConfigError(f"{name} must be > 0, got {v:g}")
    return v


def check_nonnegative(name: str, value: object) -> float:
    """A finite number >= 0."""
    v = check_finite(name, value)
    if not v >= 0:
        raise ConfigError(f"{name} must be >= 0, got {v:g}")
    return v


#: A standard deviation is squared into a variance: this bound keeps that finite
#: (and far above any temperature or dose spread there is).
MAX_STD = 1e100


def check_std(name: str, value: object) -> float:
    """A standard deviation: finite, >= 0, and small enough that its square is finite."""
    v = check_nonnegative(name, value)
    if v > MAX_STD:
        raise ConfigError(f"{name} must be <= {MAX_STD:g} (a standard deviation), got {v:g}")
    return v


def check_positive_std(name: str, value: object) -> float:
    """A standard deviation that must be > 0 (one a variance is divided by)."""
    v = check_std(name, value)
    if not v > 0:
        raise ConfigError(f"{name} must be > 0, got {v:g}")
    return v


def check_fraction(name: str, value: object) -> float:
    """A probability in [0, 1) (1 would drop every sample)."""
    v = check_finite(name, value)
    if not 0.0 <= v < 1.0:
        raise ConfigError(f"{name} must lie in [0, 1), got {v:g}")
    return v


def check_relative_error(name: str, value: object, *, upper: float = math.inf) -> float:
    """A relative error ``d`` of a positive physical parameter ``p (1 + d)``.

    Parameters
    ----------
    name
        Parameter name for the message.
    value
        The relative error; finite and > -1 so that the parameter stays positive.
    upper
        Exclusive upper bound where the parameter has a physical ceiling (the
        dose constant R_high (1 + d_R) must stay below 1, say).
    """
    v = check_finite(name, value)
    if not -1.0 < v < upper:
        hi = "inf" if math.isinf(upper) else f"{upper:g}"
        raise ConfigError(f"{name} must lie in (-1, {hi}), got {v:g}")
    return v


#: One past the largest seed: what every generator of the project takes, torch's
#: ``manual_seed`` (a signed 64-bit integer) included.
SEED_LIMIT = 2**63


def check_seed(name: str, value: object) -> int:
    """A random seed: an integer in ``[0, 2^63)`` (what ``numpy.random.SeedSequence`` and
    torch's ``manual_seed`` both accept)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{name} must be an integer >= 0, got {value!r}")
    if value < 0:
        raise ConfigError(f"{name} must be an integer >= 0, got {value}")
    if value >= SEED_LIMIT:
        raise ConfigError(f"{name} must be an integer below 2^63, got {value}")
    return int(value)


def check_count(name: str, value: object, *, minimum: int = 1, maximum: int | None = None) -> int:
    """An integer count in ``[minimum, maximum]``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    v = int(value)
    if v < minimum or (maximum is not None and v > maximum):
        allowed = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise ConfigError(f"{name} must be an integer {allowed}, got {v}")
    return v


def check_sensor_factors(
    random_halfwidth: float,
    shift: float,
    noise: str,
    *,
    names: tuple[str, str] = ("random_halfwidth", "shift"),
) -> None:
    """Reject sensor errors under which a sensed dose could be negative.

    The sensor reports ``CEM (1 + shift + e)``. With a uniform error
    ``e in [-r, r]`` the factor stays positive when ``1 + shift - r > 0``; a
    Gaussian error (standard deviation ``r / sqrt(3)``) is accepted when
    ``1 + shift`` lies :data:`GAUSSIAN_SENSOR_SIGMAS` standard deviations above 0.
    ``names`` are how the user knows the two parameters (field or option names).
    """
    r_name, s_name = names
    r = check_nonnegative(r_name, random_halfwidth)
    s = check_finite(s_name, shift)
    if not 1.0 + s > 0:
        raise ConfigError(f"{s_name} must be > -1 (a sensed dose stays positive), got {s:g}")
    if noise == "gaussian":
        sd = r / math.sqrt(3.0)
        if not 1.0 + s - GAUSSIAN_SENSOR_SIGMAS * sd > 0:
            limit = (1.0 + s) * math.sqrt(3.0) / GAUSSIAN_SENSOR_SIGMAS
            raise ConfigError(
                f"{r_name} {r:g} with Gaussian noise and {s_name} {s:g} can give negative "
                f"sensed doses; it must be < {limit:.4g} here (1 + {s_name} > "
                f"{GAUSSIAN_SENSOR_SIGMAS:g} sd)"
            )
    elif not 1.0 + s - r > 0:
        raise ConfigError(
            f"{r_name} {r:g} with {s_name} {s:g} gives negative sensed doses; "
            f"it must be < {1.0 + s:g} here (1 + {s_name})"
        )
