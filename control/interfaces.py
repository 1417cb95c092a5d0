"""What a controller is, and what it is built from.

A controller decides the surface temperature of the next step from what is
known now: the time, the estimator's belief and the latest measurement.
:func:`control.simulation.simulate` calls it once per step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from estimators import Gaussian, StateLayout
from plant.protocols import DEVICE_MIN_C
from plant.target import Truth

__all__ = ["NO_STOP", "OFF_C", "T_LIMIT_C", "ControlContext", "Controller", "Plant"]

#: Surface temperature of a device switched off (body temperature, C).
OFF_C = DEVICE_MIN_C
#: The paper's safety limit at the target (Table II, C).
T_LIMIT_C = 46.0
#: ``Controller.stop_reason`` of a controller that has not switched the device off.
NO_STOP = "none"


@runtime_checkable
class Controller(Protocol):
    """Decides each step's input from the belief and the measurement.

    Attributes
    ----------
    stop_reason : str
        Why the device was switched off for good: :data:`NO_STOP` until then,
        else a name such as ``"temperature"`` or ``"necrosis"`` (never a number).

    A controller may also have ``decision``, a ``dict[str, float]`` of the numbers
    behind the decision that stopped (the predictive stop's forecast of the peak,
    say); :func:`control.simulate` keeps it in its record.
    """

    stop_reason: str

    def act(self, t_s: float, belief: Gaussian | None, y: np.ndarray) -> float:
        """Surface temperature (C) for the step that starts at ``t_s``.

        Parameters
        ----------
        t_s
            Time now (s); the step from ``t_s`` to ``t_s + dt`` gets the input.
        belief
            The estimator's belief about the state now, or None when the
            controller runs without an estimator (the oracle).
        y
            The measurement taken now, ``(p,)``; NaN where nothing arrived.
        """
        ...


@runtime_checkable
class Plant(Protocol):
    """The truth a simulation steps (:class:`plant.target.TargetPlant` is one).

    ``reset()`` and ``step(u_C)`` return a truth with ``T_C`` and ``CEM_min`` at the
    target and ``profile_C`` (temperatures at depth, or None).
    """

    dt_s: float

    def reset(self) -> Truth:
        """Back to rest; the initial truth."""
        ...

    def step(self, u_C: float) -> Truth:
        """Advance one step with surface temperature ``u_C``; the new truth."""
        ...


@dataclass(frozen=True, slots=True)
class ControlContext:
    """What a controller may be built from (a registry factory gets it).

    Attributes
    ----------
    dt_s
        Time step (s).
    steps
        Steps of the run.
    dynamics
        The model the estimators assume (forecasts of a model-based controller).
    plan_C
        The condition's input protocol, ``(steps + 1,)``, or None when the
        condition gives none (a stop controller then ablates at its ``level_C``).
    plant
        The true plant, for a controller handed the truth (the oracle); None
        for every other controller.
    family
        The plant family and prior, for a controller that knows the physics up to
        its parameters (:class:`studies.bayes_stop.PlantFamily`, the ``bayes``
        stop); None for every other controller.
    """

    dt_s: float
    steps: int
    dynamics: Any
    plan_C: np.ndarray | None = None
    plant: Any = None
    family: Any = None

    @property
    def layout(self) -> StateLayout:
        """The states of the assumed model, by name."""
        return StateLayout.of(self.dynamics)
