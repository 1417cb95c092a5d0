"""The oracle: a stop handed the true plant, the bound every stop rule is shown beside.

Each step it asks the truth itself: would one more step at the ablation input,
then switching off, keep the peak at the target below the limit? It stops at the
last step for which the answer is yes, with no margin, so it delivers the most
dose any stop can without the truth passing the limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.interfaces import OFF_C, ControlContext
from control.stop import SafetyStop, StopParams, check_horizon
from estimators import Gaussian
from plant.errors import ConfigError

__all__ = ["ORACLE", "OracleParams", "OracleStop"]

#: Registry name (and row label) of the oracle.
ORACLE = "oracle"


@dataclass(frozen=True, slots=True, kw_only=True)
class OracleParams(StopParams):
    """How far after a stop the oracle looks for the peak."""

    horizon_s: float = 60.0

    def __post_init__(self) -> None:
        super(OracleParams, self).__post_init__()
        check_horizon(self.horizon_s)


class OracleStop(SafetyStop):
    """Stop when one more step, then off, would take the true peak to the limit."""

    params: OracleParams

    def __init__(self, context: ControlContext, params: OracleParams) -> None:
        if context.plant is None:
            raise ConfigError("the oracle needs the true plant (ControlContext.plant)")
        super().__init__(context, params)
        self._off = [OFF_C] * round(params.horizon_s / context.dt_s)

    def too_hot(self, belief: Gaussian | None, u_now_C: float) -> bool:
        future = self.context.plant.forecast_T_C(np.array([u_now_C, *self._off]))
        return bool(future.max() >= self.params.T_limit_C)
