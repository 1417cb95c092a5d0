"""The oracle safety governor: the control bound, a controller handed the true plant.

Each step it applies the largest surface temperature in ``[u_min_C, u_max_C]`` such
that switching off after that step keeps the true peak at the target at or below
``T_limit_C - margin_C``, and it switches off for good when the true dose at the
target reaches ``cem_target_min``. It is what a controller that knew the tissue
could do at best with one-step decisions, the bound every model-predictive result
is shown beside (the ``oracle`` is the same bound for the stop rules).

The plant is linear in its input (the Pennes equation), so the forecast
temperatures after "``u`` now, then off" are affine in ``u``, ``a_t + b_t (u -
u_min)``: two forecasts a step give them all, and the largest safe ``u`` is
``u_min + min over b_t > 0 of (limit - a_t) / b_t``, clipped to the range (off when
even ``u_min`` is not safe).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.interfaces import NO_STOP, OFF_C, ControlContext
from control.stop import NECROSIS, StopParams, check_horizon, check_input_range
from estimators import Gaussian
from plant.errors import ConfigError
from plant.protocols import DEVICE_MAX_C, DEVICE_MIN_C
from plant.validation import check_nonnegative

__all__ = ["GOVERNOR", "GovernorParams", "OracleGovernor"]

#: Registry name of the governor.
GOVERNOR = "governor"
#: The governor aims this far below its limit (C): riding it exactly, rounding would
#: put the truth a hair above it.
_ROUNDING_C = 1e-3


@dataclass(frozen=True, slots=True, kw_only=True)
class GovernorParams(StopParams):
    """Settings of :class:`OracleGovernor`.

    Parameters
    ----------
    margin_C
        The peak is kept at or below ``T_limit_C - margin_C``.
    horizon_s
        How far after the switch-off the forecast looks for the peak.
    u_min_C, u_max_C
        The input's range (``u_min_C`` is also the device switched off).
    """

    margin_C: float = 0.1
    horizon_s: float = 120.0
    u_min_C: float = DEVICE_MIN_C
    u_max_C: float = DEVICE_MAX_C

    def __post_init__(self) -> None:
        super(GovernorParams, self).__post_init__()
        check_nonnegative("margin_C", self.margin_C)
        check_horizon(self.horizon_s)
        check_input_range(self.u_min_C, self.u_max_C)


def largest_safe_input(
    T_low_C: np.ndarray, T_high_C: np.ndarray, u_low_C: float, u_high_C: float, limit_C: float
) -> float | None:
    """The largest ``u`` in ``[u_low_C, u_high_C]`` whose affine forecast stays <= ``limit_C``.

    ``T_low_C`` and ``T_high_C`` are the forecasts at ``u_low_C`` and ``u_high_C``; between
    them the forecast is their linear interpolation. None when even ``u_low_C`` is unsafe.
    """
    a = np.asarray(T_low_C, dtype=float)
    b = (np.asarray(T_high_C, dtype=float) - a) / (u_high_C - u_low_C)
    if np.any(a > limit_C):
        return None
    rising = b > 0
    if not np.any(rising):
        return u_high_C
    room = float(np.min((limit_C - a[rising]) / b[rising]))
    return min(u_high_C, u_low_C + room)


class OracleGovernor:
    """The governor (see the module notes); ``context.plant`` must be the true plant."""

    def __init__(self, context: ControlContext, params: GovernorParams) -> None:
        if context.plant is None:
            raise ConfigError("the governor needs the true plant (ControlContext.plant)")
        self.context = context
        self.params = params
        self.stop_reason = NO_STOP
        self.decision: dict[str, float] = {}
        self._horizon = round(params.horizon_s / context.dt_s)

    def act(self, t_s: float, belief: Gaussian | None, y: np.ndarray) -> float:
        """Off once the true dose is reached; else the largest safe input."""
        if self.stop_reason != NO_STOP:
            return OFF_C
        plant, p = self.context.plant, self.params
        if p.cem_target_min > 0 and plant.truth.CEM_min >= p.cem_target_min:
            self.stop_reason = NECROSIS
            return OFF_C
        off = [OFF_C] * self._horizon
        low = plant.forecast_T_C(np.array([p.u_min_C, *off]))
        high = plant.forecast_T_C(np.array([p.u_max_C, *off]))
        limit = p.T_limit_C - p.margin_C - _ROUNDING_C
        u = largest_safe_input(low, high, p.u_min_C, p.u_max_C, limit)
        return OFF_C if u is None else u
