"""One simulation loop for open and closed loop: plant, sensor, estimator, controller.

Each step ``k``: the controller decides ``u[k]`` from the belief and the
measurement at ``k``; the plant advances to ``k + 1``; the sensor observes the
new truth; the estimator takes ``u[k]`` and ``y[k + 1]``. Open loop is the same
loop with a controller that plays a protocol; the oracle is a controller handed
the true plant and no estimator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.interfaces import NO_STOP, Controller, Plant
from estimators import Estimator, Gaussian
from plant.sensors import Sensor

__all__ = ["SimulationRecord", "simulate"]


@dataclass(frozen=True)
class SimulationRecord:
    """Everything one simulation produced, one entry per sample ``k = 0..K``.

    Attributes
    ----------
    t_s, u_C
        Time and the controller's input (``u_C[k]`` acts from ``k`` to ``k + 1``;
        the last one is the decision at the end).
    T_true_C, cem_true_min
        The truth at the target.
    y
        Measurements ``(K+1, p)``; NaN where nothing arrived.
    mean, cov
        The estimator's belief over every state ``(K+1, n)``, ``(K+1, n, n)``;
        None without an estimator.
    nis
        Normalised innovation squared of each update (NaN where none).
    state_names
        Names of the belief's states.
    stop_index, stop_reason
        The first sample whose decision switched the device off for good (None:
        never) and the controller's reason.
    profile_C
        Temperatures at the plant's profile depths ``(K+1, D)``, when it reads them.
    decision
        The controller's ``decision`` once it stopped (empty for one without).
    """

    t_s: np.ndarray
    u_C: np.ndarray
    T_true_C: np.ndarray
    cem_true_min: np.ndarray
    y: np.ndarray
    mean: np.ndarray | None
    cov: np.ndarray | None
    nis: np.ndarray
    state_names: tuple[str, ...]
    stop_index: int | None
    stop_reason: str
    profile_C: np.ndarray | None = None
    decision: dict[str, float] = field(default_factory=dict)


def simulate(
    plant: Plant,
    sensor: Sensor,
    estimator: Estimator | None,
    controller: Controller,
    steps: int,
    rng: np.random.Generator,
    prior: Gaussian | None = None,
) -> SimulationRecord:
    """Run ``steps`` steps of the loop from the plant's start.

    Parameters
    ----------
    plant
        ``reset() -> truth`` and ``step(u_C) -> truth`` (a :class:`plant.target.TargetPlant`);
        a truth has ``T_C``, ``CEM_min`` and optionally ``profile_C``.
    sensor
        ``observe(truth, k, rng) -> y (p,)``.
    estimator
        An :class:`estimators.Estimator`, reset to ``prior`` here; or None.
    controller
        ``act(t_s, belief, y) -> u_C`` and ``stop_reason``.
    steps
        Steps K.
    rng
        Generator handed to the sensor each step.
    prior
        The estimator's initial belief (required with an estimator).
    """
    truth = plant.reset()
    dt = float(plant.dt_s)
    t = np.arange(steps + 1) * dt
    y0 = np.atleast_1d(sensor.observe(truth, 0, rng))
    y = np.full((steps + 1, y0.size), np.nan)
    y[0] = y0
    u = np.empty(steps + 1)
    T = np.empty(steps + 1)
    cem = np.empty(steps + 1)
    T[0], cem[0] = truth.T_C, truth.CEM_min
    profile = None
    if truth.profile_C is not None:
        profile = np.empty((steps + 1, truth.profile_C.size))
        profile[0] = truth.profile_C
    mean = cov = None
    nis = np.full(steps + 1, np.nan)
    belief = None
    names: tuple[str, ...] = ()
    if estimator is not None:
        if prior is None:
            raise ValueError("simulate needs the estimator's prior")
        estimator.reset(prior)
        belief = estimator.estimate
        names = tuple(estimator.dynamics.state_names)
        mean = np.empty((steps + 1, belief.mean.size))
        cov = np.empty((steps + 1, belief.mean.size, belief.mean.size))
        mean[0], cov[0] = belief.mean, belief.cov
    stop_index = None
    for k in range(steps + 1):
        u[k] = controller.act(float(t[k]), belief, y[k])
        if stop_index is None and controller.stop_reason != NO_STOP:
            stop_index = k
        if k == steps:
            break
        truth = plant.step(u[k])
        T[k + 1], cem[k + 1] = truth.T_C, truth.CEM_min
        if profile is not None:
            profile[k + 1] = truth.profile_C
        y[k + 1] = sensor.observe(truth, k + 1, rng)
        if estimator is not None:
            belief = estimator.step(u[k : k + 1], y[k + 1])
            mean[k + 1], cov[k + 1] = belief.mean, belief.cov
            nis[k + 1] = estimator.last_step.nis
    return SimulationRecord(
        t,
        u,
        T,
        cem,
        y,
        mean,
        cov,
        nis,
        names,
        stop_index,
        controller.stop_reason,
        profile,
        dict(getattr(controller, "decision", {})),
    )
