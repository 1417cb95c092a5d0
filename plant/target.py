"""The truth at the target depth, stepped one input at a time: the ``Plant`` of a simulation.

:class:`TargetPlant` advances the FEM plant exactly through its step responses
(:class:`plant.bioheat.ResponseStepper`) and accumulates the CEM43 dose at the
target with the trapezoid rule, so open and closed loop share one truth. It can
also read a depth profile (for recordings) and forecast the temperature that a
plan of inputs would give (for a controller handed the true plant).

A body that is not at the tissue's blood temperature is exact by linearity: the
plant is linear with insulated far edges, so tissue and blood at ``T_b + delta``
under the surface input ``u`` are at ``delta + T(u - delta)``, where ``T`` is the
nominal body's response (a Monte Carlo run draws ``delta`` from the estimators'
prior on the initial temperature).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from plant.bioheat import ResponseStepper, step_response
from plant.dataset import PlantConfig
from plant.dose import cem43_increment_scalar
from plant.errors import ConfigError

__all__ = ["TargetPlant", "Truth", "plant_responses"]


@dataclass(frozen=True, slots=True)
class Truth:
    """The true state after a step.

    Attributes
    ----------
    T_C, CEM_min
        Temperature and CEM43 dose at the target depth.
    profile_C
        Temperatures at the plant's profile depths, or None when it reads none.
    """

    T_C: float
    CEM_min: float
    profile_C: np.ndarray | None = None


@functools.lru_cache(maxsize=32)
def plant_responses(
    plant: PlantConfig, steps: int, depths_m: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Free and unit-step responses of ``plant`` at ``depths_m`` (memoised, read-only).

    Computing them is one FEM solve per plant; Monte Carlo runs of one condition
    share them.
    """
    free, unit = step_response(plant.operator(), steps, depths_m)
    free.setflags(write=False)
    unit.setflags(write=False)
    return free, unit


class TargetPlant:
    """The FEM plant read at one target depth, stepped by surface temperature.

    Parameters
    ----------
    config
        Tissue, dose constants, domain and time step of the truth.
    steps
        How many steps it can advance (including any forecast beyond them).
    depth_m
        Target depth (m).
    profile_depths_m
        Depths (m) whose temperatures each :class:`Truth` carries; empty for none.
    body_offset_C
        The body's (tissue's and blood's) temperature above ``config``'s blood
        temperature at the start (C).
    """

    def __init__(
        self,
        config: PlantConfig,
        steps: int,
        depth_m: float,
        profile_depths_m: tuple[float, ...] = (),
        body_offset_C: float = 0.0,
    ) -> None:
        self.config = config
        self.body_offset_C = float(body_offset_C)
        if not np.isfinite(self.body_offset_C):
            raise ConfigError(f"body_offset_C must be finite, got {body_offset_C!r}")
        self.dt_s = config.scheme.dt_s
        free, unit = plant_responses(config, steps, (depth_m,))
        self._target = ResponseStepper.from_responses(free, unit, 1, config.tissue.T_blood_C)
        self._profile = None
        if profile_depths_m:
            pf, pu = plant_responses(config, steps, tuple(profile_depths_m))
            self._profile = ResponseStepper.from_responses(pf, pu, 1, config.tissue.T_blood_C)
        self._T0_C = float(free[0, 0]) + self.body_offset_C
        self.reset()

    @property
    def max_steps(self) -> int:
        """Steps the plant can advance in all."""
        return self._target.max_steps

    @property
    def steps_left(self) -> int:
        """Steps it can still advance (or forecast)."""
        return self._target.max_steps - self._target.k

    def reset(self) -> Truth:
        """Back to the start; returns the initial truth."""
        self._target.reset()
        profile = None
        if self._profile is not None:
            self._profile.reset()
            profile = self._profile.readout()[0] + self.body_offset_C
        self.truth = Truth(self._T0_C, 0.0, profile)
        return self.truth

    def step(self, u_C: float) -> Truth:
        """Advance one step with surface temperature ``u_C``; returns the new truth."""
        delta = self.body_offset_C
        v_C = float(u_C) - delta
        T_C = float(self._target.step(v_C)[0, 0]) + delta
        mean_C = 0.5 * (self.truth.T_C + T_C)
        cem = self.truth.CEM_min + cem43_increment_scalar(mean_C, self.dt_s, self.config.cem)
        profile = None if self._profile is None else self._profile.step(v_C)[0] + delta
        self.truth = Truth(T_C, cem, profile)
        return self.truth

    def forecast_T_C(self, u_future_C: np.ndarray) -> np.ndarray:
        """Target temperatures after each input of a plan (the plant is left unchanged)."""
        u = np.asarray(u_future_C, dtype=float)[: self.steps_left]
        delta = self.body_offset_C
        return self._target.forecast(u - delta)[0, :, 0] + delta
