"""Thermal dose: CEM43 (Sapareto-Dewey) and Arrhenius damage (Henriques).

CEM43 is the cumulative equivalent minutes at 43 C,

    CEM43 = sum_k R^(43 - T_k) dt_min,   R = R_low (T < 43 C), R_high (T >= 43 C),

with T_k the mean temperature over interval k. For a sampled series the mean over
a step is taken as the average of its two end samples (trapezoid), so a constant
temperature gives the textbook values exactly.

References
----------
S. A. Sapareto, W. C. Dewey, "Thermal dose determination in cancer therapy",
Int. J. Radiat. Oncol. Biol. Phys. 10 (1984) 787-800.
F. C. Henriques, "Studies of thermal injury V", Arch. Pathol. 43 (1947) 489-502
(A = 3.1e98 1/s, E_a = 6.28e5 J/mol, for porcine skin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.errors import ConfigError
from plant.validation import check_finite, check_relative_error

__all__ = [
    "ABLATION_THRESHOLD_MIN",
    "HENRIQUES",
    "ArrheniusParameters",
    "CemParameters",
    "ablated",
    "arrhenius_damage",
    "cem43_increment",
    "cem43_increment_scalar",
    "cem43_rate_per_min",
    "cumulative_cem43",
]

#: CEM43 above which tissue counts as ablated (min); the paper's brain value.
ABLATION_THRESHOLD_MIN = 70.0
_GAS_CONSTANT_J_PER_MOL_K = 8.314462618


@dataclass(frozen=True, slots=True, kw_only=True)
class CemParameters:
    """Sapareto-Dewey constants.

    Parameters
    ----------
    R_low, R_high
        Base below / at or above the breakpoint.
    breakpoint_C
        Reference temperature, 43 C.
    """

    R_low: float = 0.25
    R_high: float = 0.5
    breakpoint_C: float = 43.0

    def __post_init__(self) -> None:
        check_finite("breakpoint_C", self.breakpoint_C)
        if not (0 < self.R_low < 1 and 0 < self.R_high < 1):
            raise ConfigError(
                f"R_low and R_high must lie in (0, 1), got {self.R_low}, {self.R_high}"
            )

    def with_errors(self, d_R: float = 0.0) -> CemParameters:
        """Copy with ``R_high`` scaled by ``1 + d_R`` (the paper's necrosis-model error).

        ``d_R`` must keep ``R_high (1 + d_R)`` inside (0, 1): a base of 1 or more
        would make hotter tissue accumulate less dose.
        """
        check_relative_error("d_R", d_R, upper=1.0 / self.R_high - 1.0)
        return CemParameters(
            R_low=self.R_low, R_high=self.R_high * (1.0 + d_R), breakpoint_C=self.breakpoint_C
        )


def cem43_rate_per_min(T_C: np.ndarray, params: CemParameters = CemParameters()) -> np.ndarray:
    """Dose rate R^(43 - T): equivalent minutes at 43 C per minute at ``T_C``."""
    T = np.asarray(T_C, dtype=float)
    R = np.where(T >= params.breakpoint_C, params.R_high, params.R_low)
    return R ** (params.breakpoint_C - T)


def cem43_increment(
    T_C: np.ndarray, dt_s: float, params: CemParameters = CemParameters()
) -> np.ndarray:
    """CEM43 (min) accumulated over ``dt_s`` seconds at mean temperature ``T_C``."""
    return cem43_rate_per_min(T_C, params) * (dt_s / 60.0)


def cem43_increment_scalar(
    T_C: float, dt_s: float, params: CemParameters = CemParameters()
) -> float:
    """:func:`cem43_increment` of one temperature, as a float, ten times faster.

    Bit-identical to the array function: the power is taken by numpy's array
    loop, as there (the scalar ``**`` of Python or of a numpy scalar calls another
    ``pow``, which differs in the last bit for about one temperature in twenty).
    """
    R = params.R_high if T_C >= params.breakpoint_C else params.R_low
    rate = np.power(np.full(1, R), params.breakpoint_C - T_C)
    return float(rate[0] * (dt_s / 60.0))


def cumulative_cem43(
    T_C: np.ndarray, dt_s: float, params: CemParameters = CemParameters()
) -> np.ndarray:
    """Cumulative CEM43 (min) along the last axis of a sampled temperature series.

    Parameters
    ----------
    T_C
        Temperatures (C) at t = 0, dt, ..., shape (..., K + 1).
    dt_s
        Sampling interval (s).

    Returns
    -------
    numpy.ndarray
        CEM43 (min), same shape; index 0 is 0.
    """
    T = np.asarray(T_C, dtype=float)
    mean = 0.5 * (T[..., 1:] + T[..., :-1])
    out = np.zeros_like(T)
    np.cumsum(cem43_increment(mean, dt_s, params), axis=-1, out=out[..., 1:])
    return out


def ablated(cem_min: np.ndarray, threshold_min: float = ABLATION_THRESHOLD_MIN) -> np.ndarray:
    """Whether the dose reached the ablation threshold."""
    return np.asarray(cem_min) >= threshold_min


@dataclass(frozen=True, slots=True, kw_only=True)
class ArrheniusParameters:
    """Arrhenius damage constants: d(Omega)/dt = A exp(-E_a / (R_gas T_K))."""

    A_per_s: float
    Ea_J_per_mol: float


#: Henriques (1947), porcine skin.
HENRIQUES = ArrheniusParameters(A_per_s=3.1e98, Ea_J_per_mol=6.28e5)


def arrhenius_damage(
    T_C: np.ndarray, dt_s: float, params: ArrheniusParameters = HENRIQUES
) -> np.ndarray:
    """Cumulative Arrhenius damage integral Omega along the last axis.

    Omega = 1 is the conventional threshold of irreversible damage (63 % of cells).
    The step's mean temperature is the average of its end samples.
    """
    T = np.asarray(T_C, dtype=float)
    mean_K = 0.5 * (T[..., 1:] + T[..., :-1]) + 273.15
    rate = params.A_per_s * np.exp(-params.Ea_J_per_mol / (_GAS_CONSTANT_J_PER_MOL_K * mean_K))
    out = np.zeros_like(T)
    np.cumsum(rate * dt_s, axis=-1, out=out[..., 1:])
    return out
