"""One simulation loop for open and closed loop: plant, sensor, estimator, controller.

Each step ``k``: the controller decides ``u[k]`` from the belief and the
measurement at ``k``; the plant advances to ``k + 1``; the sensor observes the
new truth; the estimator takes ``u[k]`` and ``y[k + 1]``. Open loop is the same
loop with a controller that plays a protocol; the oracle is a controller handed
the true plant and no estimator.

A sensor that delivers late (``latency_steps > 0`` and ``acquires(k)``, as
:class:`plant.sensor_timing.TimedSensor`) hands over at step ``a`` the reading it
took at ``c = a - latency_steps``. With ``late="own_time"`` and a replayable
estimator the loop applies it at ``c``: it keeps a copy of the estimator from just
before each acquisition and, when the reading arrives, steps the copy through ``c``
with it and on to ``a`` with the inputs applied since (exact: the same filter as if
the reading had come on time, known only from ``a`` on). Otherwise, and with
``late="on_arrival"``, the estimator takes it at ``a`` as a reading of the present.

A :class:`RecordedPlant` replays the truth of a record: the rows of an open-loop
run play the same inputs, so one rollout of the plant serves them all.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from control.interfaces import NO_STOP, Controller, Plant
from estimators import Estimator, Gaussian
from plant.sensors import Sensor
from plant.target import Truth

__all__ = ["LATE_MODES", "RecordedPlant", "SimulationRecord", "simulate"]

#: How a late reading reaches the estimator: at the step it was taken, or on arrival.
LATE_MODES = ("own_time", "on_arrival")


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
    noise_scale
        For an estimator that learns the sensor's noise level (one with a
        ``noise_scale``, :class:`estimators.NoiseAdaptive`): the scale of the assumed
        noise variance after each step ``(K+1,)``; None for any other.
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
    noise_scale: np.ndarray | None = None


class RecordedPlant:
    """The truth of a record, replayed: a plant for inputs it has already seen.

    ``step(u_C)`` returns the record's next truth (without ``profile_C``) and raises
    ``ValueError`` if ``u_C`` is not the input the record applied there, or past its
    end: the replay is exact only for the same inputs, as an open-loop protocol gives
    every row of a run.

    Parameters
    ----------
    record
        A simulation's record (its ``u_C``, ``T_true_C`` and ``cem_true_min``).
    dt_s
        The time step (s) of the plant it recorded.
    """

    def __init__(self, record: SimulationRecord, dt_s: float) -> None:
        self.dt_s = float(dt_s)
        self._u = np.asarray(record.u_C, dtype=float)
        self._T = np.asarray(record.T_true_C, dtype=float)
        self._cem = np.asarray(record.cem_true_min, dtype=float)
        self._k = 0

    def reset(self) -> Truth:
        """Back to the start; the record's first truth."""
        self._k = 0
        return Truth(float(self._T[0]), float(self._cem[0]))

    def step(self, u_C: float) -> Truth:
        """The record's next truth, for the input it applied."""
        k = self._k
        if k + 1 >= self._T.size:
            raise ValueError(f"the record ends after {k} steps")
        if float(u_C) != self._u[k]:
            raise ValueError(
                f"the record applied {self._u[k]!r} C at step {k}, not {u_C!r}: "
                "a replay holds only for the inputs it saw"
            )
        self._k = k + 1
        return Truth(float(self._T[k + 1]), float(self._cem[k + 1]))


def simulate(
    plant: Plant,
    sensor: Sensor,
    estimator: Estimator | None,
    controller: Controller,
    steps: int,
    rng: np.random.Generator,
    prior: Gaussian | None = None,
    late: str = "own_time",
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
    late
        ``"own_time"``: a late reading is applied at the step it was taken (where
        the estimator is ``replayable``); ``"on_arrival"``: when it arrives.
    """
    if late not in LATE_MODES:
        raise ValueError(f"late must be one of {', '.join(LATE_MODES)}, got {late!r}")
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
    scale = None
    if estimator is not None and getattr(estimator, "noise_scale", None) is not None:
        scale = np.full(steps + 1, np.nan)
        scale[0] = estimator.noise_scale
    latency = int(getattr(sensor, "latency_steps", 0))
    replay = latency > 0 and estimator is not None and late == "own_time" and estimator.replayable
    # Per acquisition step: the estimator as it was just before it, to replay from.
    before: dict[int, Estimator] = {}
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
            if replay:
                estimator, step_nis = _step_replaying(estimator, sensor, before, u, y, k, latency)
                belief = estimator.estimate
            else:
                # the step's own estimate: a particle filter's costs a pass over its particles
                belief = estimator.step(u[k : k + 1], y[k + 1])
                step_nis = estimator.last_step.nis
            mean[k + 1], cov[k + 1] = belief.mean, belief.cov
            nis[k + 1] = step_nis
            if scale is not None:
                scale[k + 1] = estimator.noise_scale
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
        scale,
    )


def _step_replaying(
    estimator: Estimator,
    sensor: Sensor,
    before: dict[int, Estimator],
    u: np.ndarray,
    y: np.ndarray,
    k: int,
    latency: int,
) -> tuple[Estimator, float]:
    """Step ``k -> k + 1`` applying a late reading at the step it was taken.

    Returns the estimator to carry on with (a replayed copy when a reading arrived)
    and the NIS of the reading's update (NaN when none arrived).
    """
    a = k + 1
    if sensor.acquires(a):  # type: ignore[attr-defined]
        # Copy before the step that a reading taken now belongs to; the models are shared.
        memo = {id(estimator.dynamics): estimator.dynamics}
        memo[id(estimator.measurement)] = estimator.measurement
        before[a] = copy.deepcopy(estimator, memo)
    nothing = np.full(y.shape[1], np.nan)
    c = a - latency
    replayed = before.pop(c, None) if np.all(np.isfinite(y[a])) else None
    for stale in [j for j in before if j <= c]:  # frames that delivered nothing
        del before[stale]
    # A frame taken at step 0 has no copy: like y[0] without latency, no estimator sees it.
    if replayed is None:  # nothing arrived: a step without a measurement
        estimator.step(u[k : k + 1], nothing)
        return estimator, float("nan")
    replayed.step(u[c - 1 : c], y[a])
    step_nis = replayed.last_step.nis
    for j in range(c + 1, a + 1):
        replayed.step(u[j - 1 : j], nothing)
    return replayed, step_nis
