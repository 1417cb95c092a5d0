"""One Monte Carlo run as a pure function: ``RunSpec -> RunResult``.

Open loop: one plant rollout under the condition's protocol; every estimator is
fed the same measurements. Closed loop: each controller (estimator x stop rule,
plus an oracle that knows the true plant) drives its own plant rollout; all of
them see the same sensor noise draws (common random numbers).

Workers hold no state between runs except memoised pure computations (the
loaded NSS model and the plant's step responses), so any executor gives the
same numbers.
"""

from __future__ import annotations

import functools
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimators import Gaussian, create
from plant import BRAIN, CemMeasurement, CemSensor, Domain, PlantConfig, ResponseStepper
from plant.bioheat import step_response
from plant.dose import CemParameters, cem43_increment, cumulative_cem43
from plant.protocols import parse as parse_protocol
from studies.config import Condition, StudyConfig, controller_label
from studies.metrics import RunSeries, run_metrics
from studies.safety import paper_rule, predictive_rule
from studies.wiring import assumed_dynamics

__all__ = ["ORACLE", "STOP_REASONS", "RunResult", "RunSpec", "execute_run", "make_specs"]

#: Label of the closed-loop reference that stops on the true plant's forecast.
ORACLE = "oracle"
#: Why a closed-loop controller switched the device off (a name, never averaged):
#: not at all, a temperature rule, or the measured dose reaching the target.
STOP_REASONS = ("none", "temperature", "necrosis")
_OFF_C = 37.0


@dataclass(frozen=True, slots=True)
class RunSpec:
    """Everything one run needs; picklable.

    ``seed_key`` = (condition index, run index) under the study seed: the run's
    numbers do not depend on how many runs or conditions the study has.
    """

    study: StudyConfig
    condition_index: int
    run_index: int

    @property
    def condition(self) -> Condition:
        """The run's condition."""
        return self.study.conditions[self.condition_index]

    def seed(self, *stream: int) -> np.random.SeedSequence:
        """Seed of a named stream of this run."""
        return np.random.SeedSequence(
            self.study.seed, spawn_key=(self.condition_index, self.run_index, *stream)
        )


@dataclass(frozen=True)
class RunResult:
    """Series and metrics of one run.

    Attributes
    ----------
    condition, run
        Which run.
    t_s, u_C, T_true_C, cem_true_min, y_cem_min
        Shared truth (open loop) or the oracle's truth (closed loop), (K+1,).
    series
        Per controller label: arrays ``u_C``, ``T_true_C``, ``cem_true_min``,
        ``y_cem_min``, ``T_mean_C``, ``T_std_C``, ``cem_mean_min``, ``cem_std_min``,
        ``cov`` (K+1, 2, 2), ``nis`` (K+1,).
    metrics
        Per controller label: :func:`studies.metrics.run_metrics` plus
        ``stop_reason``, one of :data:`STOP_REASONS`.
    t_s
        Time of each sample (K+1,).
    pairs
        Per row label: the (estimator label, controller name) pair it stands for;
        the estimator is ``""`` for a controller that needs none (the oracle).
    """

    condition: str
    run: int
    series: dict[str, dict[str, np.ndarray]]
    metrics: dict[str, dict[str, float | str]]
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pairs: dict[str, tuple[str, str]] = field(default_factory=dict)


def make_specs(study: StudyConfig) -> list[RunSpec]:
    """All runs of a study, condition-major."""
    return [RunSpec(study, c, r) for c in range(len(study.conditions)) for r in range(study.runs)]


# ------------------------------------------------------------- memoised pieces
@functools.lru_cache(maxsize=32)
def _responses(plant: PlantConfig, steps: int, depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    free, unit = step_response(plant.operator(), steps, (depth_m,))
    free.setflags(write=False)
    unit.setflags(write=False)
    return free, unit


def _plant(study: StudyConfig, cond: Condition) -> PlantConfig:
    p = study.plant
    return PlantConfig(
        domain=Domain(dim=p.dim, cells_x=p.cells_x),
        tissue=BRAIN.with_errors(cond.d_alpha),
        cem=CemParameters().with_errors(cond.d_R),
    )


def _prior(study: StudyConfig, dim: int) -> Gaussian:
    mean = np.zeros(dim)
    mean[0] = BRAIN.T_blood_C
    var = np.full(dim, 1e-6)  # latent states start at rest, known well
    var[0] = study.prior.T_std_C**2
    var[1] = study.prior.cem_std_min**2
    return Gaussian(mean, np.diag(var))


def _measurement(study: StudyConfig) -> CemMeasurement:
    m = study.measurement
    return CemMeasurement(rel_std=m.rel_std, floor_min=m.floor_min)


def _estimator(spec: RunSpec, label: str, name: str, settings: dict, dynamics: Any) -> Any:
    # The stream depends on the label, so adding an estimator changes no other numbers.
    rng = np.random.default_rng(spec.seed(1, zlib.crc32(label.encode())))
    return create(name, dynamics, _measurement(spec.study), settings, rng)


def _sensor_factors(spec: RunSpec, steps: int) -> np.ndarray:
    """Multiplicative factors (1 + shift + e), NaN where dropped; shape (K+1,)."""
    c = spec.condition
    sensor = CemSensor(
        random_halfwidth=c.random_halfwidth,
        shift=c.shift,
        noise=c.noise,
        dropout_prob=c.dropout_prob,
    )
    return sensor.sample(np.ones(steps + 1), np.random.default_rng(spec.seed(0)))


class _Recorder:
    def __init__(self, steps: int, n_phys: int = 2) -> None:
        self.mean = np.full((steps + 1, n_phys), np.nan)
        self.cov = np.full((steps + 1, n_phys, n_phys), np.nan)
        self.nis = np.full(steps + 1, np.nan)

    def record(self, k: int, est: Gaussian, nis: float = np.nan) -> None:
        self.mean[k] = est.mean[:2]
        self.cov[k] = est.cov[:2, :2]
        self.nis[k] = nis

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "T_mean_C": self.mean[:, 0],
            "T_std_C": np.sqrt(np.maximum(self.cov[:, 0, 0], 0)),
            "cem_mean_min": self.mean[:, 1],
            "cem_std_min": np.sqrt(np.maximum(self.cov[:, 1, 1], 0)),
            "cov": self.cov,
            "nis": self.nis,
        }


def _estimate_series(est: Any, prior: Gaussian, u: np.ndarray, y: np.ndarray) -> dict:
    """Run ``est`` over inputs ``u`` (K,) and measurements ``y`` (K+1,; y[0] unused)."""
    est.reset(prior)
    traj = est.run(u[:, None], y[1:, None])
    rec = _Recorder(u.size)
    rec.mean[:] = traj.means[:, :2]
    rec.cov[:] = traj.covs[:, :2, :2]
    rec.nis[:] = traj.nis
    return rec.arrays()


def _metrics(
    t: np.ndarray, arrays: dict, stop_index: int | None, T_limit_C: float, reason: str
) -> dict[str, float | str]:
    metrics = run_metrics(
        RunSeries(
            t,
            arrays["T_true_C"],
            arrays["cem_true_min"],
            arrays["T_mean_C"],
            arrays["cem_mean_min"],
            arrays["cov"],
            arrays["nis"],
            stop_index,
            T_limit_C,
        )
    )
    m: dict[str, float | str] = dict(metrics)
    m["stop_reason"] = reason
    return m


def _open_loop(spec: RunSpec) -> RunResult:
    study, cond = spec.study, spec.condition
    K = study.steps
    plant = _plant(study, cond)
    free, unit = _responses(plant, K, study.plant.depth_m)
    u = parse_protocol(cond.protocol).values(K + 1, plant.scheme.dt_s)
    truth = ResponseStepper.from_responses(free, unit, 1, plant.tissue.T_blood_C)
    T_true = np.concatenate([[free[0, 0]], [truth.step(u[k])[0, 0] for k in range(K)]])
    cem_true = cumulative_cem43(T_true, plant.scheme.dt_s, plant.cem)
    y = cem_true * _sensor_factors(spec, K)
    dynamics = assumed_dynamics(study.model, study.q_scale, study.latent_std)
    prior = _prior(study, dynamics.dim)
    t = np.arange(K + 1) * plant.scheme.dt_s
    stop_index = int(np.searchsorted(t, study.eval_until_s, side="right") - 1)
    series, metrics = {}, {}
    for e, _ in study.controllers():
        est = _estimator(spec, e.label, e.name, e.settings_dict, dynamics)
        arrays = _estimate_series(est, prior, u[:K], y)
        arrays.update(u_C=u, T_true_C=T_true, cem_true_min=cem_true, y_cem_min=y)
        series[e.label] = arrays
        metrics[e.label] = _metrics(t, arrays, stop_index, study.stop.T_limit_C, reason="none")
    pairs = {e.label: (e.label, "protocol") for e, _ in study.controllers()}
    return RunResult(cond.name, spec.run_index, series, metrics, t, pairs)


def _closed_loop_controller(
    spec: RunSpec,
    label: str,
    est: Any,
    rule: str,
    responses: tuple,
    plant: PlantConfig,
    factors: np.ndarray,
    dynamics: Any,
) -> tuple[dict[str, np.ndarray], int | None, str]:
    """Drive one plant rollout; returns arrays, stop index and stop reason."""
    study = spec.study
    stop_cfg = study.stop
    K, dt = study.steps, plant.scheme.dt_s
    horizon = round(stop_cfg.horizon_s / dt)
    free, unit = responses
    truth = ResponseStepper.from_responses(free, unit, 1, plant.tissue.T_blood_C)
    T = np.empty(K + 1)
    cem = np.zeros(K + 1)
    u = np.full(K + 1, _OFF_C)
    y = np.full(K + 1, np.nan)
    T[0] = free[0, 0]
    y[0] = 0.0
    rec = _Recorder(K) if est is not None else None
    if est is not None:
        est.reset(_prior(study, dynamics.dim))
        rec.record(0, est.estimate)
    stopped, stop_index, reason = False, None, "none"
    for k in range(K):
        u[k] = _OFF_C if stopped else stop_cfg.level_C
        T[k + 1] = truth.step(u[k])[0, 0]
        cem[k + 1] = cem[k] + cem43_increment(0.5 * (T[k] + T[k + 1]), dt, plant.cem)
        y[k + 1] = cem[k + 1] * factors[k + 1]
        if est is not None:
            g = est.step(np.array([u[k]]), np.array([y[k + 1]]))
            rec.record(k + 1, g, est.last_step.nis)
        if stopped:
            continue
        if stop_cfg.cem_target_min > 0 and y[k + 1] >= stop_cfg.cem_target_min:
            stopped, reason = True, "necrosis"
        elif rule == "paper":
            stopped = paper_rule(g.mean[0], stop_cfg.T_limit_C, stop_cfg.buffer_C)
        elif rule == "predictive":
            stopped, _ = predictive_rule(
                dynamics,
                g,
                u_now_C=stop_cfg.level_C,
                T_limit_C=stop_cfg.T_limit_C,
                margin_C=stop_cfg.margin_C,
                z=stop_cfg.z,
                horizon_steps=horizon,
            )
        elif rule == ORACLE:
            # One more step at the level, then off: would the true peak stay below the limit?
            plan = np.array([stop_cfg.level_C] + [_OFF_C] * horizon)
            # No margin: the oracle delivers the most dose that keeps the truth at the limit.
            future = truth.forecast(plan[: truth.max_steps - truth.k])[0, :, 0]
            stopped = future.max() >= stop_cfg.T_limit_C
        if stopped:
            if reason == "none":
                reason = "temperature"
            stop_index = k + 1
    u[K] = _OFF_C if stopped else stop_cfg.level_C
    arrays = (
        rec.arrays()
        if rec is not None
        else {
            "T_mean_C": T.copy(),
            "T_std_C": np.zeros(K + 1),
            "cem_mean_min": cem.copy(),
            "cem_std_min": np.zeros(K + 1),
            "cov": np.tile(np.diag([1e-12, 1e-12]), (K + 1, 1, 1)),
            "nis": np.full(K + 1, np.nan),
        }
    )
    arrays.update(u_C=u, T_true_C=T, cem_true_min=cem, y_cem_min=y)
    return arrays, stop_index, reason


def _closed_loop(spec: RunSpec) -> RunResult:
    study, cond = spec.study, spec.condition
    K = study.steps
    plant = _plant(study, cond)
    horizon = round(study.stop.horizon_s / plant.scheme.dt_s)
    responses = _responses(plant, K + horizon + 1, study.plant.depth_m)
    factors = _sensor_factors(spec, K)
    dynamics = assumed_dynamics(study.model, study.q_scale, study.latent_std)
    t = np.arange(K + 1) * plant.scheme.dt_s
    runs = [(ORACLE, None, ORACLE)] + [
        (controller_label(e, r), e, r) for e, r in study.controllers()
    ]
    series, metrics = {}, {}
    for label, e, rule in runs:
        est = None if e is None else _estimator(spec, label, e.name, e.settings_dict, dynamics)
        arrays, stop_index, reason = _closed_loop_controller(
            spec, label, est, rule, responses, plant, factors, dynamics
        )
        series[label] = arrays
        metrics[label] = _metrics(t, arrays, stop_index, study.stop.T_limit_C, reason)
    pairs = {label: ("" if e is None else e.label, rule) for label, e, rule in runs}
    return RunResult(cond.name, spec.run_index, series, metrics, t, pairs)


def execute_run(spec: RunSpec) -> RunResult:
    """Run one Monte Carlo run (pure: same spec, same result, on any executor)."""
    if spec.study.kind == "open_loop":
        return _open_loop(spec)
    return _closed_loop(spec)
