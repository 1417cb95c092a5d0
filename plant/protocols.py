"""Ablation input protocols u(t): the surface temperature per step, in [37, 70] C.

Each protocol is a frozen dataclass with ``values(steps, dt_s)`` returning
``u_C[k]``, the surface temperature during step t_k -> t_{k+1} (times in s).
:func:`parse` builds one from a short string:

==========================================  ==================================================
``step-off:T_OFF[,LEVEL]``                  LEVEL (default 70) until T_OFF s, then 37 (paper)
``constant:LEVEL``                          LEVEL throughout
``pulses:ON,OFF,N[,LEVEL]``                 N pulses of ON s at LEVEL (70) separated by OFF s
``ramp:FROM,TO,DURATION[,HOLD]``            linear FROM -> TO over DURATION s, hold TO for
                                            HOLD s (0), then 37
``piecewise:T0=V0,T1=V1,...``               piecewise-linear through (t, value); held after
``random:SEED[,HOLD_S]``                    random levels in [37, 70], each held HOLD_S (25) s
==========================================  ==================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.errors import ConfigError
from plant.validation import check_finite, check_seed

__all__ = [
    "DEVICE_MAX_C",
    "DEVICE_MIN_C",
    "Constant",
    "Piecewise",
    "Protocol",
    "Pulses",
    "Ramp",
    "RandomLevels",
    "StepOff",
    "check_device_level",
    "parse",
    "validate_inputs",
]

DEVICE_MIN_C = 37.0
DEVICE_MAX_C = 70.0


def check_device_level(name: str, value: float) -> float:
    """A surface temperature: finite and inside the device range [37, 70] C."""
    check_finite(name, value)
    if not DEVICE_MIN_C <= value <= DEVICE_MAX_C:
        raise ConfigError(
            f"{name} {value:g} C is outside the device range [{DEVICE_MIN_C:g}, {DEVICE_MAX_C:g}] C"
        )
    return float(value)


def _check_time(name: str, value: float) -> None:
    check_finite(name, value)
    if not value >= 0:
        raise ConfigError(f"{name} must be >= 0 s, got {value:g}")


def validate_inputs(u_C: np.ndarray) -> np.ndarray:
    """Check that inputs are finite and inside the device range; returns float array."""
    u = np.asarray(u_C, dtype=float)
    if not np.all(np.isfinite(u)):
        raise ConfigError("input temperatures contain NaN or infinite values")
    if u.size and (u.min() < DEVICE_MIN_C - 1e-9 or u.max() > DEVICE_MAX_C + 1e-9):
        raise ConfigError(
            f"input temperatures span [{u.min():g}, {u.max():g}] C, outside the device range "
            f"[{DEVICE_MIN_C:g}, {DEVICE_MAX_C:g}] C"
        )
    return u


def _step_times(steps: int, dt_s: float) -> np.ndarray:
    if steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    return np.arange(steps) * dt_s


class Protocol:
    """Base of all protocols: ``values(steps, dt_s) -> u_C`` of shape (steps,)."""

    def values(self, steps: int, dt_s: float = 1.0) -> np.ndarray:  # pragma: no cover
        """Surface temperature (C) during each step."""
        raise NotImplementedError


@dataclass(frozen=True, slots=True)
class StepOff(Protocol):
    """``level_C`` while t < ``t_off_s``, then 37 C (the paper's protocol)."""

    t_off_s: float
    level_C: float = DEVICE_MAX_C

    def __post_init__(self) -> None:
        _check_time("t_off", self.t_off_s)
        check_device_level("level", self.level_C)

    def values(self, steps: int, dt_s: float = 1.0) -> np.ndarray:
        """Surface temperature (C) during each step."""
        t = _step_times(steps, dt_s)
        return np.where(t < self.t_off_s - 1e-9, self.level_C, DEVICE_MIN_C)


@dataclass(frozen=True, slots=True)
class Constant(Protocol):
    """A constant surface temperature."""

    level_C: float

    def __post_init__(self) -> None:
        check_device_level("level", self.level_C)

    def values(self, steps: int, dt_s: float = 1.0) -> np.ndarray:
        """Surface temperature (C) during each step."""
        return np.full(steps, self.level_C) + 0 * _step_times(steps, dt_s)


@dataclass(frozen=True, slots=True)
class Pulses(Protocol):
    """``count`` pulses of ``on_s`` at ``level_C``, separated by ``off_s`` at 37 C."""

    on_s: float
    off_s: float
    count: int
    level_C: float = DEVICE_MAX_C

    def __post_init__(self) -> None:
        check_finite("pulse on time", self.on_s)
        if not self.on_s > 0:
            raise ConfigError(f"pulse on time must be > 0 s, got {self.on_s:g}")
        _check_time("pulse off time", self.off_s)
        if self.count < 1:
            raise ConfigError(f"pulse count must be >= 1, got {self.count}")
        check_device_level("level", self.level_C)

    def values(self, steps: int, dt_s: float = 1.0) -> np.ndarray:
        """Surface temperature (C) during each step."""
        t = _step_times(steps, dt_s) + 1e-9
        period = self.on_s + self.off_s
        on = (np.mod(t, period) < self.on_s) & (t < self.count * period)
        return np.where(on, self.level_C, DEVICE_MIN_C)


@dataclass(frozen=True, slots=True)
class Ramp(Protocol):
    """Linear ramp ``from_C`` -> ``to_C`` over ``duration_s``, hold ``hold_s``, then 37 C."""

    from_C: float
    to_C: float
    duration_s: float
    hold_s: float = 0.0

    def __post_init__(self) -> None:
        check_device_level("ramp start", self.from_C)
        check_device_level("ramp end", self.to_C)
        check_finite("ramp duration", self.duration_s)
        if not self.duration_s > 0:
            raise ConfigError(f"ramp duration must be > 0 s, got {self.duration_s:g}")
        _check_time("ramp hold", self.hold_s)

    def values(self, steps: int, dt_s: float = 1.0) -> np.ndarray:
        """Surface temperature (C) during each step."""
        t = _step_times(steps, dt_s)
        with np.errstate(over="ignore"):  # a subnormal duration: t / duration is inf, clipped
            frac = np.clip(t / self.duration_s, 0.0, 1.0)
        u = self.from_C + (self.to_C - self.from_C) * frac
        return np.where(t < self.duration_s + self.hold_s - 1e-9, u, DEVICE_MIN_C)


@dataclass(frozen=True, slots=True)
class Piecewise(Protocol):
    """Piecewise-linear through ``(times_s[i], values_C[i])``; constant outside."""

    times_s: tuple[float, ...]
    values_C: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.times_s) != len(self.values_C) or not self.times_s:
            raise ConfigError("piecewise needs as many times as values, at least one")
        if np.any(np.diff(self.times_s) <= 0):
            raise ConfigError("piecewise times must increase strictly")
        for t in self.times_s:
            check_finite("piecewise time", t)
        for v in self.values_C:
            check_device_level("piecewise value", v)

    def values(self, steps: int, dt_s: float = 1.0) -> np.ndarray:
        """Surface temperature (C) during each step.

        ``np.interp``, except between knots closer than a subnormal number, where
        its slope overflows: there the value is ``v0 + f (v1 - v0)`` with the
        fraction ``f`` of the way from one knot to the next, which stays in [0, 1].
        """
        t = _step_times(steps, dt_s)
        x, v = np.asarray(self.times_s), np.asarray(self.values_C)
        with np.errstate(over="ignore", invalid="ignore"):
            u = np.interp(t, x, v)
            bad = ~np.isfinite(u)
            if bad.any():
                i = np.clip(np.searchsorted(x, t[bad], side="right") - 1, 0, len(x) - 2)
                f = np.clip((t[bad] - x[i]) / (x[i + 1] - x[i]), 0.0, 1.0)
                u[bad] = v[i] + f * (v[i + 1] - v[i])
        return u


@dataclass(frozen=True, slots=True)
class RandomLevels(Protocol):
    """Random levels, uniform in [37, 70] C, each held ``hold_s``; reproducible from ``seed``."""

    seed: int
    hold_s: float = 25.0

    def __post_init__(self) -> None:
        check_seed("random protocol seed", self.seed)
        check_finite("random hold", self.hold_s)
        if not self.hold_s > 0:
            raise ConfigError(f"random hold must be > 0 s, got {self.hold_s:g}")

    def values(self, steps: int, dt_s: float = 1.0) -> np.ndarray:
        """Surface temperature (C) during each step.

        Level ``i`` is the generator's ``i``-th draw, for the ``i``-th hold period
        that contains a step. With ``hold_s >= dt_s`` every period does, so level
        ``i`` belongs to ``[i hold_s, (i + 1) hold_s)``; a shorter hold gives each
        step its own level without drawing one per skipped period (a hold of
        1e-12 s would otherwise ask for 1e12 levels).
        """
        t = _step_times(steps, dt_s)
        # Float periods: t / hold_s may exceed any integer type (or be inf).
        with np.errstate(over="ignore"):
            period = np.floor(t / self.hold_s + 1e-9)
        _, segment = np.unique(period, return_inverse=True)
        rng = np.random.default_rng(self.seed)
        levels = rng.uniform(DEVICE_MIN_C, DEVICE_MAX_C, size=segment.max() + 1)
        return levels[segment.reshape(t.shape)]


def _numbers(kind: str, body: str, low: int, high: int) -> list[float]:
    try:
        nums = [float(p) for p in body.split(",")] if body.strip() else []
    except ValueError:
        raise ConfigError(f"protocol {kind}: arguments must be numbers, got {body!r}") from None
    if not low <= len(nums) <= high:
        want = str(low) if low == high else f"{low} to {high}"
        raise ConfigError(f"protocol {kind} takes {want} arguments, got {len(nums)}")
    return nums


def parse(spec: str) -> Protocol:
    """Build a protocol from a string such as ``step-off:100`` (see the module docstring).

    Raises
    ------
    ConfigError
        Unknown kind, malformed arguments, or a temperature outside [37, 70] C.
    """
    if not isinstance(spec, str):
        raise ConfigError(f"a protocol is a string such as 'step-off:100', got {spec!r}")
    try:
        return _parse(spec)
    except ConfigError as exc:
        if str(exc).startswith("protocol") or str(exc).startswith("unknown protocol"):
            raise
        raise ConfigError(f"protocol {spec.strip()!r}: {exc}") from None


def _parse(spec: str) -> Protocol:
    kind, _, body = spec.strip().partition(":")
    kind = kind.strip().lower()
    if kind == "step-off":
        return StepOff(*_numbers(kind, body, 1, 2))
    if kind == "constant":
        return Constant(*_numbers(kind, body, 1, 1))
    if kind == "pulses":
        n = _numbers(kind, body, 3, 4)
        if not (math.isfinite(n[2]) and n[2] == int(n[2])):
            raise ConfigError(f"protocol pulses: count must be an integer, got {n[2]:g}")
        return Pulses(n[0], n[1], int(n[2]), *n[3:])
    if kind == "ramp":
        return Ramp(*_numbers(kind, body, 3, 4))
    if kind == "piecewise":
        try:
            pairs = [p.split("=") for p in body.split(",")]
            times = tuple(float(t) for t, _ in pairs)
            values = tuple(float(v) for _, v in pairs)
        except ValueError:
            raise ConfigError(f"protocol piecewise: expected T=V,T=V,..., got {body!r}") from None
        return Piecewise(times, values)
    if kind == "random":
        n = _numbers(kind, body, 1, 2)
        return RandomLevels(check_seed("random protocol seed", n[0]), *n[1:])
    raise ConfigError(
        f"unknown protocol {kind!r}; "
        "choose from step-off, constant, pulses, ramp, piecewise, random"
    )
