"""Safety stops: ablate until a stop condition fires, then switch off for good.

Every stop controller also applies necrosis feedback: it switches off once the
measured dose reaches ``cem_target_min`` (the treatment is done). What tells
them apart is the temperature condition:

- ``paper``: the estimated temperature reaches ``T_limit - buffer`` (eq. 6);
- ``predictive``: the upper bound of the forecast peak after a stop, one more
  step from now, reaches ``T_limit - margin`` (:func:`control.forecast.predictive_rule`);
- ``necrosis``: none (necrosis feedback alone).

The ``oracle`` (:mod:`control.oracle`) is one more, handed the true plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.forecast import forecast_peak, paper_rule, predictive_rule
from control.interfaces import NO_STOP, OFF_C, T_LIMIT_C, ControlContext
from estimators import Gaussian
from plant.dose import ABLATION_THRESHOLD_MIN
from plant.errors import ConfigError
from plant.protocols import DEVICE_MAX_C, DEVICE_MIN_C, check_device_level
from plant.validation import check_finite, check_nonnegative, check_positive

__all__ = [
    "NECROSIS",
    "TEMPERATURE",
    "NecrosisStop",
    "PaperParams",
    "PaperStop",
    "PredictiveParams",
    "PredictiveStop",
    "SafetyStop",
    "StopParams",
]

#: ``stop_reason`` of a stop on temperature and on the measured dose.
TEMPERATURE = "temperature"
NECROSIS = "necrosis"
#: Longest forecast horizon (s) a stop may ask for.
_MAX_HORIZON_S = 1_000_000


@dataclass(frozen=True, slots=True, kw_only=True)
class StopParams:
    """What every stop controller has.

    Parameters
    ----------
    T_limit_C
        Safety limit at the target (Table II: 46 C).
    cem_target_min
        Necrosis feedback: switch off when the measured dose reaches it (0 disables).
    level_C
        Surface temperature while ablating, when the condition gives no protocol.
    """

    T_limit_C: float = T_LIMIT_C
    cem_target_min: float = ABLATION_THRESHOLD_MIN
    level_C: float = DEVICE_MAX_C

    def __post_init__(self) -> None:
        check_finite("T_limit_C", self.T_limit_C)
        check_nonnegative("cem_target_min", self.cem_target_min)
        check_device_level("level_C", self.level_C)


@dataclass(frozen=True, slots=True, kw_only=True)
class PaperParams(StopParams):
    """The paper's rule: ``buffer_C`` below the limit (Table II: 1.5 C)."""

    buffer_C: float = 1.5

    def __post_init__(self) -> None:
        super(PaperParams, self).__post_init__()
        check_nonnegative("buffer_C", self.buffer_C)


@dataclass(frozen=True, slots=True, kw_only=True)
class PredictiveParams(StopParams):
    """The predictive rule: a margin below the limit, the bound's quantile, the horizon."""

    margin_C: float = 0.0
    z: float = 2.0
    horizon_s: float = 60.0

    def __post_init__(self) -> None:
        super(PredictiveParams, self).__post_init__()
        check_nonnegative("margin_C", self.margin_C)
        check_nonnegative("z", self.z)
        check_horizon(self.horizon_s)


def check_input_range(u_min_C: float, u_max_C: float) -> None:
    """A controller's input range: within the device's, and not empty."""
    if not DEVICE_MIN_C <= u_min_C < u_max_C <= DEVICE_MAX_C:
        raise ConfigError(
            f"the input range must lie within [{DEVICE_MIN_C:g}, {DEVICE_MAX_C:g}] C "
            f"with u_min_C < u_max_C, got [{u_min_C:g}, {u_max_C:g}]"
        )


def check_horizon(horizon_s: float) -> float:
    """A forecast horizon: positive and at most as long as the longest run."""
    horizon = check_positive("horizon_s", horizon_s)
    if horizon > _MAX_HORIZON_S:
        raise ConfigError(
            f"horizon_s must be at most {_MAX_HORIZON_S} s (as long as the longest run), "
            f"got {horizon:g}"
        )
    return horizon


class SafetyStop:
    """Ablate (the condition's protocol, or ``level_C``) until a stop fires, then off.

    Subclasses say when the temperature calls for a stop (:meth:`too_hot`).
    """

    def __init__(self, context: ControlContext, params: StopParams) -> None:
        self.context = context
        self.params = params
        self.stop_reason = NO_STOP
        #: Numbers behind the decision that stopped (empty until then; see ``Controller``).
        self.decision: dict[str, float] = {}

    def ablation_C(self, k: int) -> float:
        """Input while ablating at step ``k``."""
        plan = self.context.plan_C
        return self.params.level_C if plan is None else float(plan[k])

    def too_hot(self, belief: Gaussian | None, u_now_C: float) -> bool:
        """Whether the temperature calls for a stop now, ablating at ``u_now_C`` (none: never)."""
        return False

    def act(self, t_s: float, belief: Gaussian | None, y: np.ndarray) -> float:
        """Off once stopped; else a stop check, then the ablation input."""
        if self.stop_reason != NO_STOP:
            return OFF_C
        k = round(t_s / self.context.dt_s)
        u_now = self.ablation_C(k)
        target = self.params.cem_target_min
        if target > 0 and y[0] >= target:
            self.stop_reason = NECROSIS
        elif self.too_hot(belief, u_now):
            self.stop_reason = TEMPERATURE
        return OFF_C if self.stop_reason != NO_STOP else u_now


class NecrosisStop(SafetyStop):
    """Necrosis feedback alone: switch off when the measured dose reaches the target."""


class PaperStop(SafetyStop):
    """The paper's stop (eq. 6): the estimated temperature reaches ``T_limit - buffer``."""

    params: PaperParams

    def __init__(self, context: ControlContext, params: PaperParams) -> None:
        super().__init__(context, params)
        self._i_T = context.layout.index("T_C")

    def too_hot(self, belief: Gaussian | None, u_now_C: float) -> bool:
        assert belief is not None
        return paper_rule(belief.mean[self._i_T], self.params.T_limit_C, self.params.buffer_C)


class PredictiveStop(SafetyStop):
    """Stop while the forecast peak after a stop (mean + z sd) is still below the limit."""

    params: PredictiveParams

    def __init__(self, context: ControlContext, params: PredictiveParams) -> None:
        super().__init__(context, params)
        self._horizon_steps = round(params.horizon_s / context.dt_s)

    def too_hot(self, belief: Gaussian | None, u_now_C: float) -> bool:
        assert belief is not None
        p = self.params
        stop, _ = predictive_rule(
            self.context.dynamics,
            belief,
            u_now_C=u_now_C,
            T_limit_C=p.T_limit_C,
            margin_C=p.margin_C,
            z=p.z,
            horizon_steps=self._horizon_steps,
        )
        if stop:
            # What switching off now (not after one more step) will give: the forecast
            # the true post-stop peak is judged against.
            now = forecast_peak(
                self.context.dynamics,
                belief,
                u_now_C=OFF_C,
                horizon_steps=self._horizon_steps,
                continue_steps=0,
            )
            self.decision = {"forecast_peak_C": now.mean_C, "forecast_peak_std_C": now.std_C}
        return stop
