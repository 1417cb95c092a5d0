"""One Monte Carlo run as a pure function: ``RunSpec -> RunResult``.

Every row of a study is an (estimator, controller) pair run through one loop,
:func:`control.simulate`, on its own plant rollout: open loop pairs each
estimator with protocol playback (every estimator then sees the same plant and
measurements), closed loop with each stop controller, plus the oracle, which
needs no estimator. All rows of a run see the same sensor errors (common random
numbers).

Workers hold no state between runs except memoised pure computations (the
loaded NSS model and the plant's step responses), so any executor gives the
same numbers.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from control import ControlContext, RecordedPlant, SimulationRecord, make_controller, simulate
from control.mpc import OK as PLAN_OK
from control.oracle import ORACLE
from control.registry import has_own_belief, needs_family
from estimators import (
    PARAMETERS,
    Gaussian,
    NoiseAdaptive,
    NoiseScaleConfig,
    StateLayout,
    create,
)
from plant import BRAIN, CemMeasurement, CemSensor, PlantConfig
from plant.dose import ABLATION_THRESHOLD_MIN, CemParameters
from plant.error_models import apply_errors, build_plant, wrap_sensor
from plant.protocols import parse as parse_protocol
from plant.sensor_timing import at_capture_time, latency_steps
from plant.sensors import SampledSensor
from plant.target import TargetPlant
from studies.bayes import BayesGrid, BayesPosterior, condition_posterior, nominal_plant
from studies.bayes_stop import PlantFamily
from studies.config import BAYES, OPEN_LOOP_PROTOCOL, Condition, Row, StudyConfig
from studies.metrics import RunSeries, run_metrics
from studies.wiring import SENSOR_SHIFT, assumed_dynamics, prior_belief, with_sensor_shift

__all__ = [
    "ORACLE",
    "PROFILE_DEPTHS_M",
    "SENSOR_SHIFT",
    "STOP_REASONS",
    "TRUE_PARAMETER",
    "TRUTH_KEYS",
    "RunResult",
    "RunSpec",
    "execute_run",
    "make_specs",
    "row_has_belief",
    "run_dynamics",
    "study_plant",
    "study_truth",
]


def row_has_belief(pair: tuple[str, str]) -> bool:
    """Whether a row of this ``(estimator label, controller)`` shows a belief (an
    estimator's, or its controller's own: the ``bayes`` stop), not the truth (the oracle,
    the governor)."""
    return bool(pair[0]) or has_own_belief(pair[1])


#: Why a closed-loop controller switched the device off (a name, never averaged):
#: not at all, a temperature rule, or the measured dose reaching the target.
STOP_REASONS = ("none", "temperature", "necrosis")
#: Depths of the temperature profile kept for the representative runs (0-20 mm).
PROFILE_DEPTHS_M = tuple(np.linspace(0.0, 0.020, 41))
#: What a run's truth draws, as recorded in :attr:`RunResult.truth` (and runs.csv).
TRUTH_KEYS = ("T0_C", "d_alpha", "d_R", "shift", "body_offset_C")
#: The truth (a :data:`TRUTH_KEYS` key) that each known parameter state estimates.
TRUE_PARAMETER = {
    "d_alpha": "d_alpha",
    "d_R": "d_R",
    "sensor_shift": "shift",
    "body_offset_C": "body_offset_C",
}
#: Where :mod:`studies.bayes`'s posterior holds each known parameter's mean and sd.
_BAYES_MOMENTS = {
    "d_alpha": ("d_alpha_mean", "d_alpha_std"),
    "d_R": ("d_R_mean", "d_R_std"),
    "sensor_shift": ("shift_mean", "shift_std"),
    "body_offset_C": ("delta_mean_C", "delta_std_C"),
}
#: Prior variance of the latent states: a model's latent states start at rest, known well.
_LATENT_PRIOR_VAR = 1e-6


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
    series
        Per row label: arrays ``u_C``, ``T_true_C``, ``cem_true_min``,
        ``y_cem_min``, ``T_mean_C``, ``T_std_C``, ``cem_mean_min``, ``cem_std_min``,
        ``cov`` (K+1, 2, 2) of (T, CEM), ``nis`` (K+1,), and ``x_mean``, ``x_std``
        (K+1, n) of every state of the model (n = 0 for a row without an
        estimator). The first row of a representative run also has
        ``profile_C`` (K+1, len(PROFILE_DEPTHS_M)), and a planning controller's
        row of a representative run its plans (:func:`plan_arrays`).
    metrics
        Per row label: :func:`studies.metrics.run_metrics` plus
        ``stop_reason``, one of :data:`STOP_REASONS`.
    t_s
        Time of each sample (K+1,).
    pairs
        Per row label: the (estimator label, controller name) pair it stands for;
        the estimator is ``""`` for a controller that needs none (the oracle).
    state_names
        Names of the columns of ``x_mean`` and ``x_std``.
    truth
        What the run drew for its truth (:data:`TRUTH_KEYS`): the initial
        temperature at the target and the condition's errors.
    parameter_names
        The model's parameter states (its layout's ``parameters`` group), a
        subset of ``state_names``.
    """

    condition: str
    run: int
    series: dict[str, dict[str, np.ndarray]]
    metrics: dict[str, dict[str, float | str]]
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pairs: dict[str, tuple[str, str]] = field(default_factory=dict)
    state_names: tuple[str, ...] = ()
    truth: dict[str, float] = field(default_factory=dict)
    parameter_names: tuple[str, ...] = ()


def make_specs(study: StudyConfig) -> list[RunSpec]:
    """All runs of a study, condition-major."""
    return [
        RunSpec(study, c, r)
        for c, cond in enumerate(study.conditions)
        for r in range(study.runs_of(cond))
    ]


def study_truth(study: StudyConfig, cond: Condition) -> tuple[PlantConfig, CemSensor]:
    """The truth of a condition: the study's domain and brain tissue, and the sensor's
    error law, under the condition's error models."""
    p = study.plant
    nominal = build_plant(dim=p.dim, cells_x=p.cells_x, tissue=BRAIN)
    return apply_errors(cond.error_models(), nominal, CemSensor())


def study_plant(study: StudyConfig, cond: Condition) -> PlantConfig:
    """The truth plant of a condition (see :func:`study_truth`)."""
    return study_truth(study, cond)[0]


def _prior(study: StudyConfig, layout: StateLayout) -> Gaussian:
    """Body temperature and no dose; latent states at rest; parameters at their nominal 0,
    with the spread ``[prior]`` gives each by name (``parameter_std`` for the others)."""
    p = study.prior
    return prior_belief(
        layout,
        T_mean_C=BRAIN.T_blood_C,
        T_std_C=p.T_std_C,
        cem_std_min=p.cem_std_min,
        parameter_stds=p.parameter_stds(),
        parameter_std=p.parameter_std,
        latent_var=_LATENT_PRIOR_VAR,
    )


def _measurement(study: StudyConfig, layout: StateLayout) -> CemMeasurement:
    """The assumed sensor; shifted by the ``sensor_shift`` state when the model has one."""
    m = study.measurement
    return CemMeasurement(
        rel_std=m.rel_std,
        floor_min=m.floor_min,
        dose_index=layout.index("CEM_min"),
        shift_index=layout.index(SENSOR_SHIFT) if SENSOR_SHIFT in layout.names else None,
    )


def run_dynamics(
    study: StudyConfig, latent_std: float | None = None, latent_drive: str | None = None
) -> Any:
    """The dynamics the study's estimators assume: the tuned learned model, with the
    body offset when ``[prior] estimate_body_offset`` asks for it and the
    ``sensor_shift`` state when ``[measurement] estimate_shift`` does.

    ``latent_std`` and ``latent_drive`` replace the study's (an estimator's own, see
    :class:`studies.config.EstimatorSpec`); the state layout is the same either way.
    """
    p = study.prior
    body_walk = p.body_walk_std_C if p.estimate_body_offset else None
    latent = study.latent_std if latent_std is None else latent_std
    drive = study.latent_drive if latent_drive is None else latent_drive
    dynamics = assumed_dynamics(study.model, study.q_scale, latent, body_walk, drive)
    m = study.measurement
    return with_sensor_shift(dynamics, m.shift_walk_std) if m.estimate_shift else dynamics


def check_estimators_on_model(study: StudyConfig) -> None:
    """Build every estimator row once over the study's model, so that a setting only
    the model can check (a state that it does not have, say) fails with the
    estimator's one-line error before a run starts or anything is written."""
    dynamics = run_dynamics(study)
    measurement = _measurement(study, StateLayout.of(dynamics))
    for e in study.estimators:
        create(e.name, dynamics, measurement, e.settings_dict, np.random.default_rng(0))


def _horizon_steps(study: StudyConfig, dt_s: float) -> int:
    """The longest forecast any controller of the study makes after its last step."""
    horizons = [study.stop.horizon_s]
    for row in study.rows():
        horizons.append(float(row.controller.settings_with(study.stop).get("horizon_s", 0.0)))
    return round(max(horizons) / dt_s)


#: What a controller's own belief (``belief_series()``) gives a row's series.
_OWN_BELIEF = ("T_mean_C", "T_std_C", "cem_mean_min", "cem_std_min", "cov")


def _arrays(
    rec: SimulationRecord, layout: StateLayout | None, own: dict[str, np.ndarray] | None = None
) -> dict[str, np.ndarray]:
    """A row's series from its simulation record; ``own`` is the belief series of a
    controller that holds one without an estimator (the ``bayes`` stop)."""
    K1 = rec.t_s.size
    if own is not None:
        arrays = {key: np.asarray(own[key], dtype=float) for key in _OWN_BELIEF}
        arrays.update(x_mean=np.zeros((K1, 0)), x_std=np.zeros((K1, 0)))
    elif rec.mean is None or layout is None:
        # No estimator: the "estimate" is the truth, known exactly.
        arrays = {
            "T_mean_C": rec.T_true_C.copy(),
            "T_std_C": np.zeros(K1),
            "cem_mean_min": rec.cem_true_min.copy(),
            "cem_std_min": np.zeros(K1),
            "cov": np.tile(np.diag([1e-12, 1e-12]), (K1, 1, 1)),
            "x_mean": np.zeros((K1, 0)),
            "x_std": np.zeros((K1, 0)),
        }
    else:
        i_T, i_c = layout.index("T_C"), layout.index("CEM_min")
        pair = np.ix_(range(K1), [i_T, i_c], [i_T, i_c])
        std = np.sqrt(np.maximum(np.diagonal(rec.cov, axis1=1, axis2=2), 0))
        arrays = {
            "T_mean_C": rec.mean[:, i_T].copy(),
            "T_std_C": std[:, i_T].copy(),
            "cem_mean_min": rec.mean[:, i_c].copy(),
            "cem_std_min": std[:, i_c].copy(),
            "cov": rec.cov[pair],
            "x_mean": rec.mean,
            "x_std": std,
        }
    arrays.update(
        nis=rec.nis,
        u_C=rec.u_C,
        T_true_C=rec.T_true_C,
        cem_true_min=rec.cem_true_min,
        y_cem_min=rec.y[:, 0],
    )
    if rec.profile_C is not None:
        arrays["profile_C"] = rec.profile_C
    if rec.noise_scale is not None:
        arrays["noise_scale"] = rec.noise_scale
    return arrays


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


#: The forecast a predictive stop made at its stop is judged by this band (mean +- z sd).
FORECAST_BAND_Z = 2.0


def _control_metrics(
    arrays: dict, dt_s: float, cem_target_min: float, decision: dict[str, float]
) -> dict[str, float]:
    """Closed loop: whether the run ablated the target and when, and the solver's times.

    ``ablated`` is 1 when the true dose at the target reached ``cem_target_min`` (the
    study's ``[stop] cem_target_min``; 0 there, which turns the necrosis feedback off,
    means the ablation threshold of 70 min) by the end of the run,
    ``time_to_ablation_s`` the first time it did (NaN if never); ``median_solve_ms`` and
    ``worst_solve_ms`` are a planning controller's (``mpc``; NaN for the others).
    """
    target = cem_target_min if cem_target_min > 0 else ABLATION_THRESHOLD_MIN
    reached = np.flatnonzero(np.asarray(arrays["cem_true_min"], dtype=float) >= target)
    return {
        "ablated": float(reached.size > 0),
        "time_to_ablation_s": float(reached[0] * dt_s) if reached.size else math.nan,
        "median_solve_ms": float(decision.get("median_solve_ms", math.nan)),
        "worst_solve_ms": float(decision.get("worst_solve_ms", math.nan)),
    }


def _forecast_metrics(decision: dict[str, float], m: dict[str, Any]) -> dict[str, float]:
    """A stop's forecast of the post-stop peak and whether its band held the true peak.

    ``forecast_peak_C``, ``forecast_peak_std_C`` and ``forecast_band_holds`` (1 when
    the true ``peak_T_after_stop_C`` lies within mean +- :data:`FORECAST_BAND_Z` sd,
    else 0); NaN for a row whose controller made no forecast.
    """
    mean = float(decision.get("forecast_peak_C", math.nan))
    std = float(decision.get("forecast_peak_std_C", math.nan))
    peak = float(m["peak_T_after_stop_C"])
    holds = math.nan
    if math.isfinite(mean) and math.isfinite(peak):
        holds = float(abs(peak - mean) <= FORECAST_BAND_Z * std)
    return {"forecast_peak_C": mean, "forecast_peak_std_C": std, "forecast_band_holds": holds}


def _bayes_arrays(
    posterior: BayesPosterior, shared: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """The ``bayes`` row's series: the posterior's moments on the run's shared rollout."""
    K1 = posterior.T_mean_C.size
    cov = np.zeros((K1, 2, 2))
    cov[:, 0, 0] = posterior.T_std_C**2
    cov[:, 1, 1] = posterior.cem_std_min**2
    arrays = {
        "T_mean_C": np.array(posterior.T_mean_C),
        "T_std_C": np.array(posterior.T_std_C),
        "cem_mean_min": np.array(posterior.cem_mean_min),
        "cem_std_min": np.array(posterior.cem_std_min),
        "cov": cov,
        "nis": np.full(K1, np.nan),
        "x_mean": np.zeros((K1, 0)),
        "x_std": np.zeros((K1, 0)),
    }
    for key in ("u_C", "T_true_C", "cem_true_min", "y_cem_min"):
        arrays[key] = shared[key]
    return arrays


def _bayes_parameter_metrics(
    posterior: BayesPosterior, layout: StateLayout, stop_index: int | None
) -> dict[str, float]:
    """The exact posterior's parameters under the model's parameter-state names."""
    out: dict[str, float] = {}
    end = posterior.T_mean_C.size - 1
    at = {"stop": end if stop_index is None else stop_index, "end": end}
    for name in layout.group(PARAMETERS):
        moments = _BAYES_MOMENTS.get(name)
        if moments is None:
            continue
        mean, std = (getattr(posterior, m) for m in moments)
        for when, k in at.items():
            out[f"{name}_mean_{when}"] = float(mean[k])
            out[f"{name}_std_{when}"] = float(std[k])
    return out


def _parameter_metrics(
    arrays: dict[str, np.ndarray], layout: StateLayout, stop_index: int | None
) -> dict[str, float]:
    """Each parameter state's posterior mean and sd at the stop and at the end.

    ``{name}_mean_stop``, ``{name}_std_stop``, ``{name}_mean_end``, ``{name}_std_end``;
    NaN for a row without an estimator (the same columns on every row). At the
    stop means at ``stop_index`` (the end of the evaluation window in open loop),
    or at the end when there was none.
    """
    out: dict[str, float] = {}
    x_mean, x_std = arrays["x_mean"], arrays["x_std"]
    known = x_mean.shape[1] == layout.dim
    end = x_mean.shape[0] - 1
    at = {"stop": end if stop_index is None else stop_index, "end": end}
    for name in layout.group(PARAMETERS):
        i = layout.index(name)
        for when, k in at.items():
            out[f"{name}_mean_{when}"] = float(x_mean[k, i]) if known else math.nan
            out[f"{name}_std_{when}"] = float(x_std[k, i]) if known else math.nan
    return out


def _run_row(
    spec: RunSpec,
    cond: Condition,
    row: Row,
    plant: TargetPlant,
    law: CemSensor,
    plan_C: np.ndarray | None,
    dynamics: Any,
    layout: StateLayout,
) -> tuple[SimulationRecord, Any]:
    """Simulate one row on its own rollout of the plant, over the assumed ``dynamics``.

    Returns the record and the controller (whose ``plans``, for a planning one, the
    representative runs keep)."""
    study = spec.study
    family = None
    if needs_family(row.controller.name):  # it knows the physics, not the truth
        family = PlantFamily(
            nominal=nominal_plant(study),
            depth_m=study.plant.depth_m,
            grid=BayesGrid.for_study(study),
            law=law,
            latency_steps=latency_steps(cond.error_models()),
        )
    context = ControlContext(
        dt_s=plant.dt_s,
        steps=study.steps,
        dynamics=dynamics,
        plan_C=plan_C,
        plant=None if row.estimator is not None or family is not None else plant,
        family=family,
    )
    controller = make_controller(
        row.controller.name, context, row.controller.settings_with(study.stop)
    )
    estimator = None
    if row.estimator is not None:
        # The stream depends on the label, so adding a row changes no other numbers.
        rng = np.random.default_rng(spec.seed(1, zlib.crc32(row.label.encode())))
        e = row.estimator
        estimator = create(e.name, dynamics, _measurement(study, layout), e.settings_dict, rng)
        if study.learns_noise(e) and estimator.uses_measurements:
            prior_readings = study.measurement.noise_prior_readings
            estimator = NoiseAdaptive(estimator, NoiseScaleConfig(prior_readings=prior_readings))
    # Drawn once per run from stream 0: every row sees the same sensor errors.
    sampled = SampledSensor(law, study.steps, np.random.default_rng(spec.seed(0)))
    sensor = wrap_sensor(cond.error_models(), sampled)
    record = simulate(
        plant,
        sensor,
        estimator,
        controller,
        study.steps,
        np.random.default_rng(spec.seed(2)),
        prior=_prior(study, layout) if estimator is not None else None,
        late=study.measurement.late,
    )
    return record, controller


def plan_arrays(controller: Any) -> dict[str, np.ndarray]:
    """A planning controller's plans as arrays (none for another controller).

    ``plan_t_s (S,)`` the time of each solve, ``plan_T_C (S, H)`` and
    ``plan_T_std_C (S, H)`` the predicted target temperature over the plan and the
    coast after it and its sd, ``plan_ok (S,)`` 1 where the solve found a safe plan.
    """
    plans = getattr(controller, "plans", None)
    if not plans:
        return {}
    return {
        "plan_t_s": np.array([p[0] for p in plans], dtype=np.float64),
        "plan_T_C": np.stack([p[2] for p in plans]).astype(np.float32),
        "plan_T_std_C": np.stack([p[3] for p in plans]).astype(np.float32),
        "plan_ok": np.array([p[4] == PLAN_OK for p in plans], dtype=np.float64),
    }


def _applied_truth(config: PlantConfig, law: CemSensor, offset_C: float) -> dict[str, float]:
    """The run's truth as the plant and sensor apply it, whichever error models set it."""
    return {
        "T0_C": config.tissue.T_blood_C + offset_C,
        "body_offset_C": offset_C,
        "d_alpha": config.tissue.k_W_per_m_C / BRAIN.k_W_per_m_C - 1.0,
        "d_R": config.cem.R_high / CemParameters().R_high - 1.0,
        "shift": law.shift,
    }


def run_truth(spec: RunSpec) -> tuple[Condition, float]:
    """What one run draws for its truth: its condition's errors and its body offset (C).

    From their own streams, so one draw never shifts the other: the body
    temperature's offset from the prior (``[prior] T_std_C``, unless
    ``truth_from_prior`` is false), the condition's spreads in field order.
    """
    study = spec.study
    offset_C = 0.0
    if study.prior.truth_from_prior:
        offset_C = float(np.random.default_rng(spec.seed(3, 0)).normal(0.0, study.prior.T_std_C))
    cond = spec.condition.drawn(np.random.default_rng(spec.seed(3, 1)))
    return cond, offset_C


def execute_run(spec: RunSpec) -> RunResult:
    """Run one Monte Carlo run (pure: same spec, same result, on any executor)."""
    study = spec.study
    cond, offset_C = run_truth(spec)
    K = study.steps
    plant_config, law = study_truth(study, cond)
    dt = plant_config.scheme.dt_s
    open_loop = study.kind == "open_loop"
    protocol = cond.protocol or (OPEN_LOOP_PROTOCOL if open_loop else "")
    plan = parse_protocol(protocol).values(K + 1, dt) if protocol else None
    steps = K if open_loop else K + _horizon_steps(study, dt) + 1
    t = np.arange(K + 1) * dt
    eval_index = int(np.searchsorted(t, study.eval_until_s, side="right") - 1)
    dynamics = run_dynamics(study)
    layout = StateLayout.of(dynamics)
    series, metrics, pairs = {}, {}, {}
    replay: RecordedPlant | None = None
    for i, row in enumerate(study.rows()):
        profile = PROFILE_DEPTHS_M if i == 0 and spec.run_index < study.representative_runs else ()
        plant: Any = replay  # open loop: every row plays the same inputs
        if replay is None or row.estimator is None:
            plant = TargetPlant(plant_config, steps, study.plant.depth_m, profile, offset_C)
        row_dynamics = dynamics
        own = row.estimator
        if own is not None and (own.latent_std is not None or own.latent_drive is not None):
            row_dynamics = run_dynamics(study, own.latent_std, own.latent_drive)
        rec, controller = _run_row(spec, cond, row, plant, law, plan, row_dynamics, layout)
        if open_loop and replay is None:
            replay = RecordedPlant(rec, dt)
        own = controller.belief_series() if has_own_belief(row.controller.name) else None
        arrays = _arrays(rec, layout if row.estimator is not None else None, own)
        if spec.run_index < study.representative_runs:
            arrays.update(plan_arrays(controller))
        stop_index = eval_index if open_loop else rec.stop_index
        series[row.label] = arrays
        metrics[row.label] = _metrics(t, arrays, stop_index, study.stop.T_limit_C, rec.stop_reason)
        metrics[row.label].update(_parameter_metrics(arrays, layout, stop_index))
        metrics[row.label].update(_forecast_metrics(rec.decision, metrics[row.label]))
        if "noise_scale" in arrays:  # the sensor's noise level it learned
            metrics[row.label]["noise_scale_end"] = float(arrays["noise_scale"][-1])
        if not open_loop:
            metrics[row.label].update(
                _control_metrics(arrays, dt, study.stop.cem_target_min, rec.decision)
            )
        pairs[row.label] = (
            "" if row.estimator is None else row.estimator.label,
            row.controller.label,
        )
    if study.has_bayes:
        first = series[study.rows()[0].label]
        # The exact posterior takes every reading at the step it was taken.
        y_taken = at_capture_time(first["y_cem_min"], latency_steps(cond.error_models()))
        posterior = condition_posterior(study, cond, first["u_C"], y_taken)
        arrays = _bayes_arrays(posterior, first)
        series[BAYES] = arrays
        metrics[BAYES] = _metrics(t, arrays, eval_index, study.stop.T_limit_C, "none")
        metrics[BAYES].update(_parameter_metrics(arrays, layout, eval_index))
        metrics[BAYES].update(_bayes_parameter_metrics(posterior, layout, eval_index))
        metrics[BAYES].update(_forecast_metrics({}, metrics[BAYES]))
        pairs[BAYES] = (BAYES, study.rows()[0].controller.label)
    truth = _applied_truth(plant_config, law, offset_C)
    return RunResult(
        cond.name,
        spec.run_index,
        series,
        metrics,
        t,
        pairs,
        tuple(dynamics.state_names),
        truth,
        layout.group(PARAMETERS),
    )
