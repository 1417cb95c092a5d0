"""Study configuration: frozen dataclasses loaded from TOML, unknown keys rejected.

A study file looks like::

    name = "fig6"
    kind = "open_loop"            # or "closed_loop"
    runs = 20
    seed = 6
    steps = 500

    [grid]                        # every combination becomes a condition ...
    d_alpha = [-0.2, -0.1, 0.1, 0.2]

    [[conditions]]                # ... and/or conditions listed one by one
    name = "nominal"

    [[estimators]]
    name = "ekf"
    [[estimators]]
    name = "pf"
    settings = { n_particles = 1000 }

    [stop]                        # closed loop: the stop rules and their defaults
    rules = ["paper", "predictive"]

    [[controllers]]               # closed loop: or controllers listed by name
    name = "predictive"
    settings = { z = 3.0 }
    estimators = ["ekf"]          # over these estimators only (default: all)

A condition applies the paper's errors by field (``d_alpha``, ``d_R``, ``shift``,
``random_halfwidth``, ``noise``, ``dropout_prob``) and any registered error model
by name: ``errors = [{ model = "shift", shift = 0.5 }]``.

Every error is a :class:`plant.errors.ConfigError` with one line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from control.interfaces import T_LIMIT_C
from control.oracle import ORACLE
from control.registry import CONTROLLERS, needs_estimator
from control.simulation import LATE_MODES
from plant.bioheat import TimeScheme
from plant.dataset import PlantConfig
from plant.dose import ABLATION_THRESHOLD_MIN
from plant.error_models import (
    Diffusivity,
    DoseConstant,
    Dropout,
    ErrorModel,
    RandomSensorError,
    SensorShift,
    apply_errors,
    error_model,
)
from plant.errors import ConfigError
from plant.geometry import Domain
from plant.protocols import DEVICE_MAX_C, check_device_level
from plant.protocols import parse as parse_protocol
from plant.sensors import CemSensor
from plant.validation import (
    check_count,
    check_finite,
    check_nonnegative,
    check_positive,
    check_positive_std,
    check_seed,
    check_std,
)
from studies.spread import TRUNCATION_SD, Spread, as_spread_or_value, bounds, draw, mean_of
from studies.wiring import check_latent_drive

__all__ = [
    "BAYES",
    "Condition",
    "ControllerSpec",
    "EstimatorSpec",
    "MeasurementModel",
    "PlantSpec",
    "PriorSpec",
    "Row",
    "StopRule",
    "StudyConfig",
    "load_study",
    "preset_names",
    "preset_path",
]

_PRESETS = Path(__file__).parent / "presets"
# Bounds that keep one run's arrays and one study's files within a workstation's means.
_MAX_STEPS = 1_000_000
_MAX_RUNS = 1_000_000
_MAX_CELLS = 5_000
_MAX_CONDITIONS = 100_000
_RUN_KINDS = ("open_loop", "closed_loop")


def _fmt_pct(v: float) -> str:
    return f"{v * 100:+g}pct"


def _fmt_value(v: float | Spread) -> str:
    """``+20pct``, or ``+20pct-sd5pct`` for a spread."""
    if isinstance(v, Spread):
        return f"{_fmt_pct(v.mean)}-sd{v.sd * 100:g}pct"
    return _fmt_pct(v)


def _given(v: float | Spread) -> bool:
    """Whether a condition's field applies an error (a spread always does)."""
    return isinstance(v, Spread) or bool(v)


#: Fields added to a section since its first version, left out of the fingerprint at
#: their defaults (their defaults give the numbers of before).
_ADDED_DEFAULTS = {
    "prior": (
        "parameter_std",
        "d_alpha_halfwidth",
        "d_R_halfwidth",
        "sensor_shift_halfwidth",
        "estimate_body_offset",
        "body_walk_std_C",
    ),
    "measurement": (
        "estimate_shift",
        "shift_walk_std",
        "late",
        "estimate_noise",
        "noise_prior_readings",
    ),
}

#: Label of the exact Bayesian reference's row (:mod:`studies.bayes`).
BAYES = "bayes"

#: Condition fields that may be given as a spread over runs.
_SPREAD_FIELDS = ("d_alpha", "d_R", "shift")


def _error_specs(raw: Any, where: str) -> tuple[tuple[str, tuple[tuple[str, Any], ...]], ...]:
    """``errors = [{ model = NAME, setting = value, ... }, ...]`` as (name, settings) pairs."""
    if not isinstance(raw, list | tuple):
        raise ConfigError(
            f"{where}.errors must be an array of tables such as "
            '[{ model = "shift", shift = 0.5 }]'
        )
    specs = []
    for i, e in enumerate(raw):
        if isinstance(e, tuple) and len(e) == 2 and isinstance(e[0], str):
            e = {"model": e[0], **dict(e[1])}
        if not isinstance(e, Mapping) or not isinstance(e.get("model"), str):
            raise ConfigError(f"{where}.errors[{i}] must be a table with a model name")
        settings = {k: v for k, v in e.items() if k != "model"}
        specs.append((e["model"], tuple(sorted(settings.items(), key=lambda kv: repr(kv[0])))))
    return tuple(specs)


#: The largest scale of the learned model's process noise: beyond it the filters' beliefs
#: are wider than any temperature (and overflow in the particle filter's noise).
MAX_Q_SCALE = 1e6

#: The longest name that becomes a file or directory name (a study's directory, a
#: condition's run directory): the file system's 255 bytes less the temporaries' suffixes.
MAX_NAME_LENGTH = 200


def _check_path_name(what: str, name: object) -> None:
    """A name that becomes a path component: letters, digits and ``_.+-=``, not starting
    with a dot (``..`` would leave the study's directory), at most MAX_NAME_LENGTH."""
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_+=-][A-Za-z0-9_.+=-]*", name):
        raise ConfigError(
            f"{what} {name!r} may use letters, digits and _.+-= only, not starting with '.'"
        )
    if len(name) > MAX_NAME_LENGTH:
        raise ConfigError(
            f"{what} {name[:20]}... is {len(name)} characters, more than {MAX_NAME_LENGTH}"
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class Condition:
    """One combination of modelling and sensing errors (applied to the truth only).

    Parameters
    ----------
    name
        Identifier; derived from the errors when empty.
    d_alpha
        Relative error of the plant's thermal diffusivity: a value, or a
        :class:`studies.spread.Spread` (``{mean = 0.2, sd = 0.05}``) that each run
        draws from.
    d_R
        Relative error of the plant's R_high in CEM43 (a value or a spread).
    random_halfwidth
        Half-width r of the sensor's random relative error.
    shift
        Constant relative shift of the sensor (a value or a spread).
    noise
        ``"uniform"`` or ``"gaussian"``.
    dropout_prob
        Probability of a missing measurement.
    protocol
        Ablation input in :func:`plant.protocols.parse` syntax. Open loop: the
        input played (empty: :data:`OPEN_LOOP_PROTOCOL`); closed loop: what the
        stop controllers play until they stop (empty: ``[stop] level_C``).
    errors
        More error models by registry name (:data:`plant.error_models.ERROR_MODELS`),
        each ``(name, ((setting, value), ...))``; applied after the fields above.
    runs
        Monte Carlo runs of this condition; 0: the study's ``runs``.
    """

    name: str = ""
    d_alpha: float | Spread = 0.0
    d_R: float | Spread = 0.0
    random_halfwidth: float = 0.0
    shift: float | Spread = 0.0
    noise: str = "uniform"
    dropout_prob: float = 0.0
    protocol: str = ""
    errors: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    runs: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "errors", _error_specs(self.errors, "condition"))
        check_count("condition runs", self.runs, minimum=0, maximum=_MAX_RUNS)
        for name in _SPREAD_FIELDS:
            object.__setattr__(self, name, as_spread_or_value(name, getattr(self, name)))
        # The error models' own checks, and the combined sensor law's: one place per
        # concept, at every corner of the range that spreads can draw from.
        corners = itertools.product(*(bounds(getattr(self, n)) for n in _SPREAD_FIELDS))
        for values in dict.fromkeys(corners):
            try:
                apply_errors(self._models(*values), PlantConfig(), CemSensor())
            except ConfigError as exc:
                if not self.has_spreads:
                    raise
                raise ConfigError(
                    f"{exc} (at a value the condition's spreads can draw, "
                    f"mean +- {TRUNCATION_SD:g} sd)"
                ) from None
        if not isinstance(self.protocol, str):
            raise ConfigError(f"protocol must be a string, got {self.protocol!r}")
        if self.protocol:
            parse_protocol(self.protocol)
        if not isinstance(self.name, str):
            raise ConfigError(f"condition name must be a string, got {self.name!r}")
        if not self.name:
            object.__setattr__(self, "name", self.default_name())
        _check_path_name("condition name", self.name)

    @property
    def has_spreads(self) -> bool:
        """Whether runs draw some of the errors (see :meth:`drawn`)."""
        return any(isinstance(getattr(self, n), Spread) for n in _SPREAD_FIELDS)

    def drawn(self, rng: np.random.Generator) -> Condition:
        """The condition one run sees: each spread replaced by a draw from ``rng``.

        Draws ``d_alpha``, ``d_R``, ``shift`` in that order, and nothing for a
        value given as a number, so a condition without spreads uses no random
        numbers and returns itself.
        """
        if not self.has_spreads:
            return self
        return dataclasses.replace(self, **{n: draw(getattr(self, n), rng) for n in _SPREAD_FIELDS})

    def error_models(self) -> tuple[ErrorModel, ...]:
        """The condition's errors as error models, in the order they apply.

        Spreads enter at their means; a run applies :meth:`drawn`'s values.
        """
        return self._models(*(mean_of(getattr(self, n)) for n in _SPREAD_FIELDS))

    def _models(self, d_alpha: float, d_R: float, shift: float) -> tuple[ErrorModel, ...]:
        models: list[ErrorModel] = []
        if d_alpha:
            models.append(Diffusivity(d_alpha))
        if d_R:
            models.append(DoseConstant(d_R))
        if self.random_halfwidth or self.noise != "uniform":
            models.append(RandomSensorError(self.random_halfwidth, self.noise))
        if shift:
            models.append(SensorShift(shift))
        if self.dropout_prob:
            models.append(Dropout(self.dropout_prob))
        for name, settings in self.errors:
            models.append(error_model(name, dict(settings)))
        return tuple(models)

    def default_name(self) -> str:
        """A readable identifier such as ``alpha+20pct_random20pct``."""
        parts = []
        if _given(self.d_alpha):
            parts.append(f"alpha{_fmt_value(self.d_alpha)}")
        if _given(self.d_R):
            parts.append(f"R{_fmt_value(self.d_R)}")
        if self.random_halfwidth:
            parts.append(f"random{self.random_halfwidth * 100:g}pct")
            if self.noise == "gaussian":
                parts.append("gaussian")
        if _given(self.shift):
            parts.append(f"shift{_fmt_value(self.shift)}")
        if self.dropout_prob:
            parts.append(f"dropout{self.dropout_prob * 100:g}pct")
        for model, settings in self.errors:
            values = "".join(f"_{k}={v:g}" if _is_number(v) else f"_{k}={v}" for k, v in settings)
            parts.append(re.sub(r"[^A-Za-z0-9_.+=-]", "-", model + values))
        return "_".join(parts) or "nominal"


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def settings_tuple(settings: Any, what: str) -> tuple[tuple[str, Any], ...]:
    """A spec's settings as ``((name, value), ...)``, sorted by name, from a mapping too.

    So ``EstimatorSpec(name="pf", settings={"n_particles": 500})`` reads as it would
    in TOML, and equal settings give equal specs (and fingerprints) whatever their order.
    """
    if isinstance(settings, Mapping):
        items = list(settings.items())
    elif isinstance(settings, list | tuple) and all(
        isinstance(kv, list | tuple) and len(kv) == 2 for kv in settings
    ):
        items = [tuple(kv) for kv in settings]
    else:
        raise ConfigError(f"{what} must be a table of name = value, got {settings!r}")
    return tuple(sorted(items, key=lambda kv: repr(kv[0])))


@dataclass(frozen=True, slots=True, kw_only=True)
class EstimatorSpec:
    """An estimator by registry name, with settings for its config dataclass.

    ``label`` tells two specs of one estimator apart (default: the name).
    ``latent_std``, when given, replaces the study's ``latent_std`` for this
    estimator only: the process noise on the model's latent states is a tuning of
    the filter as much as of the model, and approximations differ in what they
    need (the ``joint`` preset's particle filter needs five times what its
    Gaussian filters need). ``latent_drive``, when given, replaces the study's
    ``latent_drive`` likewise, and ``estimate_noise`` the study's ``[measurement]
    estimate_noise`` (``mm`` should not learn the noise: see
    :mod:`estimators.noise_adaptive`).
    """

    name: str
    settings: tuple[tuple[str, Any], ...] = ()
    label: str = ""
    latent_std: float | None = None
    latent_drive: str | None = None
    estimate_noise: bool | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "settings", settings_tuple(self.settings, "estimator settings"))
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"estimator name must be a registered name, got {self.name!r}")
        if not isinstance(self.label, str):
            raise ConfigError(f"estimator label must be a string, got {self.label!r}")
        if not self.label:
            object.__setattr__(self, "label", self.name)
        if self.latent_std is not None:
            what = f"estimator {self.label!r} latent_std"
            object.__setattr__(self, "latent_std", check_std(what, self.latent_std))
        if self.latent_drive is not None:
            check_latent_drive(f"estimator {self.label!r} latent_drive", self.latent_drive)
        if self.estimate_noise is not None and not isinstance(self.estimate_noise, bool):
            raise ConfigError(
                f"estimator {self.label!r} estimate_noise must be true or false, "
                f"got {self.estimate_noise!r}"
            )

    @property
    def settings_dict(self) -> dict[str, Any]:
        """Settings as a dict."""
        return dict(self.settings)


@dataclass(frozen=True, slots=True, kw_only=True)
class StopRule:
    """Closed-loop control: necrosis feedback plus temperature safety stops.

    Parameters
    ----------
    rules
        Temperature rules to run, each as its own controller: ``"paper"`` (eq. 6:
        stop when T_est >= T_limit - buffer) and/or ``"predictive"`` (stop when the
        upper bound of the forecast peak after a stop reaches T_limit - margin).
    T_limit_C, buffer_C
        Safety limit and the paper's buffer (Table II: 46 C and 1.5 C).
    margin_C
        Margin of the predictive rule below T_limit.
    z
        Upper-bound quantile of the predictive forecast in standard deviations.
    horizon_s
        How far the predictive rule forecasts after a stop.
    cem_target_min
        Necrosis feedback: stop when the measured CEM reaches it (0 disables).
    level_C
        Surface temperature while ablating.
    """

    rules: tuple[str, ...] = ("paper", "predictive")
    T_limit_C: float = T_LIMIT_C
    buffer_C: float = 1.5
    margin_C: float = 0.0
    z: float = 2.0
    horizon_s: float = 60.0
    cem_target_min: float = ABLATION_THRESHOLD_MIN
    level_C: float = DEVICE_MAX_C

    def __post_init__(self) -> None:
        if not isinstance(self.rules, tuple | list):
            raise ConfigError(f'[stop] rules must be a list such as ["paper"], got {self.rules!r}')
        rules = [
            name
            for name, reg_summary in CONTROLLERS.available().items()
            if name != "protocol"
            and not reg_summary.startswith("(broken)")
            and needs_estimator(name)
        ]
        bad = [r for r in self.rules if r not in rules]
        if bad or not self.rules:
            raise ConfigError(f"stop rules must be from {', '.join(rules)}, got {bad}")
        if not 30.0 <= check_finite("[stop] T_limit_C", self.T_limit_C) <= 100.0:
            raise ConfigError(
                f"[stop] T_limit_C must lie in [30, 100] C (a tissue temperature), "
                f"got {self.T_limit_C:g}"
            )
        for name in ("buffer_C", "margin_C", "z", "cem_target_min"):
            check_nonnegative(f"[stop] {name}", getattr(self, name))
        horizon = check_positive("[stop] horizon_s", self.horizon_s)
        if horizon > _MAX_STEPS:
            # Each closed-loop run simulates its steps plus the horizon.
            raise ConfigError(
                f"[stop] horizon_s must be at most {_MAX_STEPS} s (as long as the longest run), "
                f"got {horizon:g}"
            )
        check_device_level("[stop] level_C", self.level_C)


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerSpec:
    """A controller by registry name (:data:`control.CONTROLLERS`), with its settings.

    Settings the controller has but does not give here come from the study's
    ``[stop]`` table (``T_limit_C``, ``level_C``, ``cem_target_min``, ...). ``label``
    tells two specs of one controller apart (default: the name). ``estimators``
    (labels) limits the rows of a controller that acts on a belief to those
    estimators (empty: every estimator of the study), e.g. the stop rules over the
    EKF alone beside an MPC over three filters.
    """

    name: str
    settings: tuple[tuple[str, Any], ...] = ()
    label: str = ""
    estimators: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "settings", settings_tuple(self.settings, "controller settings"))
        labels = (self.estimators,) if isinstance(self.estimators, str) else self.estimators
        if not isinstance(labels, list | tuple) or not all(
            isinstance(x, str) and x for x in labels
        ):
            raise ConfigError(
                f"controller estimators must be a list of estimator labels, got {labels!r}"
            )
        object.__setattr__(self, "estimators", tuple(labels))
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"controller name must be a registered name, got {self.name!r}")
        CONTROLLERS.get(self.name)
        if not isinstance(self.label, str):
            raise ConfigError(f"controller label must be a string, got {self.label!r}")
        if not self.label:
            object.__setattr__(self, "label", self.name)
        _check_path_name("controller label", self.label)

    def settings_with(self, stop: StopRule) -> dict[str, Any]:
        """Settings, with the ``[stop]`` table's values for the ones not given."""
        fields_ = {f.name for f in dataclasses.fields(CONTROLLERS.get(self.name).params_type)}
        defaults = {f.name: getattr(stop, f.name) for f in dataclasses.fields(stop)}
        return {k: v for k, v in defaults.items() if k in fields_} | dict(self.settings)

    @property
    def needs_estimator(self) -> bool:
        """Whether the controller acts on an estimator's belief (the oracle does not)."""
        return needs_estimator(self.name)


@dataclass(frozen=True, slots=True)
class Row:
    """One row of a study's results: an estimator paired with a controller.

    ``estimator`` is None for a controller that needs none (the oracle).
    """

    label: str
    estimator: EstimatorSpec | None
    controller: ControllerSpec


def _spec_items(items: Any, what: str, spec_type: type) -> tuple[Any, ...]:
    """``items`` as a tuple of ``spec_type``; a name stands for a spec of that name."""
    if not isinstance(items, list | tuple):
        raise ConfigError(f"{what} must be a list, got {type(items).__name__}")
    out = []
    for item in items:
        if isinstance(item, str) and spec_type is not Condition:
            item = spec_type(name=item)
        if not isinstance(item, spec_type):
            raise ConfigError(f"{what} must hold {spec_type.__name__}s, got {item!r}")
        out.append(item)
    return tuple(out)


#: The input an open-loop condition plays unless it names another.
OPEN_LOOP_PROTOCOL = "step-off:100"
_ORACLE = ControllerSpec(name=ORACLE)
_PLAYBACK = ControllerSpec(name="protocol")


@dataclass(frozen=True, slots=True, kw_only=True)
class MeasurementModel:
    """The sensor model the estimators assume (the same in every condition).

    With ``estimate_shift`` the sensor's relative shift is a state ``sensor_shift``
    after the model's own (``h = CEM (1 + sensor_shift)``), estimated jointly with
    the rest from the prior ``[prior] sensor_shift_halfwidth``, with a random walk
    of ``shift_walk_std`` per step.

    ``late`` says how a reading that arrives late (the ``timing`` error model)
    reaches the estimators: ``"own_time"`` at the step it was taken, where the
    estimator can replay (every built-in but ``fls``, which takes it on arrival);
    ``"on_arrival"`` as a reading of the present.

    With ``estimate_noise`` every estimator that reads the sensor learns the scale
    of ``rel_std``'s variance from the readings
    (:class:`estimators.noise_adaptive.NoiseAdaptive`), with a prior that weighs
    ``rel_std`` like ``noise_prior_readings`` readings.
    """

    rel_std: float = 0.2 / 3**0.5
    floor_min: float = 0.005
    estimate_shift: bool = False
    shift_walk_std: float = 1e-4
    late: str = "own_time"
    estimate_noise: bool = False
    noise_prior_readings: float = 10.0

    def __post_init__(self) -> None:
        if self.late not in LATE_MODES:
            raise ConfigError(
                f"[measurement] late must be one of {', '.join(LATE_MODES)}, got {self.late!r}"
            )
        check_positive_std("[measurement] rel_std", self.rel_std)
        check_positive_std("[measurement] floor_min", self.floor_min)
        if not isinstance(self.estimate_shift, bool):
            raise ConfigError(
                f"[measurement] estimate_shift must be true or false, got {self.estimate_shift!r}"
            )
        check_std("[measurement] shift_walk_std", self.shift_walk_std)
        if not isinstance(self.estimate_noise, bool):
            raise ConfigError(
                f"[measurement] estimate_noise must be true or false, got {self.estimate_noise!r}"
            )
        check_positive("[measurement] noise_prior_readings", self.noise_prior_readings)


@dataclass(frozen=True, slots=True, kw_only=True)
class PriorSpec:
    """Initial belief: body temperature and zero dose, with these standard deviations.

    A model's parameter states (its ``parameters`` group) start at their nominal
    value 0. ``d_alpha``, ``d_R`` and ``sensor_shift`` are known by name: each is
    assumed uniform within +- its ``*_halfwidth`` (what ``bayes`` takes), which
    the Gaussian estimators see as its standard deviation ``halfwidth / sqrt(3)``;
    any other parameter state gets ``parameter_std``.

    With ``truth_from_prior`` (the default) each run's truth draws its body
    temperature from this prior, ``N(T_blood, T_std_C^2)``, so the estimators'
    prior is the truth's distribution and their consistency can be judged from
    the first step; false starts every run at the blood temperature.

    With ``estimate_body_offset`` the estimators carry the body temperature's
    offset from 37 C as the state ``body_offset_C`` (:class:`nss.body.BodyOffset`:
    the learned model assumes a body at 37 C), with this same prior, fully
    correlated with the initial T (a body at rest), and a random walk of
    ``body_walk_std_C`` per step.
    """

    T_std_C: float = 0.5
    cem_std_min: float = 0.01
    parameter_std: float = 0.1
    truth_from_prior: bool = True
    d_alpha_halfwidth: float = 0.3
    d_R_halfwidth: float = 0.3
    sensor_shift_halfwidth: float = 0.6
    estimate_body_offset: bool = False
    body_walk_std_C: float = 1e-4

    def __post_init__(self) -> None:
        check_std("[prior] T_std_C", self.T_std_C)
        check_std("[prior] body_walk_std_C", self.body_walk_std_C)
        if not isinstance(self.estimate_body_offset, bool):
            raise ConfigError(
                "[prior] estimate_body_offset must be true or false, "
                f"got {self.estimate_body_offset!r}"
            )
        check_std("[prior] cem_std_min", self.cem_std_min)
        check_std("[prior] parameter_std", self.parameter_std)
        for name in ("d_alpha_halfwidth", "d_R_halfwidth", "sensor_shift_halfwidth"):
            if check_std(f"[prior] {name}", getattr(self, name)) >= 1.0:
                # a relative error of -100 % or beyond: no tissue, no dose, no signal
                raise ConfigError(f"[prior] {name} must be < 1, got {getattr(self, name):g}")
        if not isinstance(self.truth_from_prior, bool):
            raise ConfigError(
                f"[prior] truth_from_prior must be true or false, got {self.truth_from_prior!r}"
            )

    def parameter_stds(self) -> dict[str, float]:
        """The standard deviation the Gaussian estimators assume, per named parameter."""
        return {
            "d_alpha": self.d_alpha_halfwidth / math.sqrt(3.0),
            "d_R": self.d_R_halfwidth / math.sqrt(3.0),
            "sensor_shift": self.sensor_shift_halfwidth / math.sqrt(3.0),
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class PlantSpec:
    """Truth plant: FEM dimension and resolution, target depth."""

    dim: int = 2
    cells_x: int = 200
    depth_m: float = 0.005

    def __post_init__(self) -> None:
        check_count("[plant] dim", self.dim, minimum=1, maximum=2)
        check_count("[plant] cells_x", self.cells_x, minimum=2, maximum=_MAX_CELLS)
        check_positive("[plant] depth_m", self.depth_m)
        domain_m = Domain().depth_m
        if self.depth_m > domain_m:
            raise ConfigError(
                f"[plant] depth_m must lie inside the {domain_m:g} m deep tissue, "
                f"got {self.depth_m:g}"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class StudyConfig:
    """A whole Monte Carlo study.

    Parameters
    ----------
    name
        Study name (directory names, recording id).
    kind
        ``"open_loop"``: one plant rollout per run under the protocol, every
        estimator fed the same measurements; ``"closed_loop"``: each estimator
        drives its own plant rollout through the stop rules.
    conditions, estimators
        What to compare.
    runs, seed, steps
        Monte Carlo runs per condition, study seed, steps of 1 s per run.
    model
        NSS model: shipped name (``default``, ``paper``) or a checkpoint path.
    q_scale
        Factor on the model's process noise seen by the estimators (tuning for
        modelling errors the model's validation residuals do not contain).
    latent_std
        Process-noise standard deviation added to the model's latent states (the
        unseen profile behind the target's temperature), which the learned Q
        leaves at zero; lets the filters absorb modelling errors.
    latent_drive
        ``"constant"``: that noise at every step; ``"heating"``: scaled by the
        device's heating drive of the step, none with the device off
        (:class:`studies.wiring.InflatedNoise`).
    eval_until_s
        Open loop: the window "before the stop" of the metrics (the paper: 100 s).
    representative_runs
        Runs per condition whose full series go into the recording.
    stop
        Closed loop: the stop rules (each a controller) and the defaults of
        every controller's settings.
    controllers
        Closed loop: controllers by name; when empty, those of ``stop.rules``.
        The oracle is always added as a reference.
    measurement, prior, plant
        The sensor model and prior the estimators assume; the truth plant.
    bayes
        Open loop: add the row ``bayes``, the exact posterior over the physics
        plant family (:mod:`studies.bayes`), the accuracy limit every estimator is
        shown beside (``--no-bayes`` skips it).
    """

    name: str
    kind: str = "open_loop"
    conditions: tuple[Condition, ...] = (Condition(),)
    estimators: tuple[EstimatorSpec, ...] = (EstimatorSpec(name="openloop"),)
    runs: int = 20
    seed: int = 0
    steps: int = 500
    model: str = "default"
    q_scale: float = 1.0
    latent_std: float = 0.01
    latent_drive: str = "constant"
    eval_until_s: float = 100.0
    representative_runs: int = 3
    stop: StopRule = field(default_factory=StopRule)
    controllers: tuple[ControllerSpec, ...] = ()
    measurement: MeasurementModel = field(default_factory=MeasurementModel)
    prior: PriorSpec = field(default_factory=PriorSpec)
    plant: PlantSpec = field(default_factory=PlantSpec)
    bayes: bool = True

    def __post_init__(self) -> None:
        # From a script: lists for the tuples, and estimators and controllers by name.
        for name, spec_type in (
            ("conditions", Condition),
            ("estimators", EstimatorSpec),
            ("controllers", ControllerSpec),
        ):
            object.__setattr__(self, name, _spec_items(getattr(self, name), name, spec_type))
        if not isinstance(self.bayes, bool):
            raise ConfigError(f"bayes must be true or false, got {self.bayes!r}")
        _check_path_name("study name", self.name)
        if self.kind not in _RUN_KINDS:
            raise ConfigError(f"kind must be open_loop or closed_loop, got {self.kind!r}")
        if not isinstance(self.model, str) or not self.model:
            raise ConfigError(f"model must be a shipped name or a path, got {self.model!r}")
        check_count("runs", self.runs, minimum=1, maximum=_MAX_RUNS)
        check_seed("seed", self.seed)
        check_count("steps", self.steps, minimum=2, maximum=_MAX_STEPS)
        check_count("representative_runs", self.representative_runs, minimum=0)
        if check_positive("q_scale", self.q_scale) > MAX_Q_SCALE:
            raise ConfigError(f"q_scale must be <= {MAX_Q_SCALE:g}, got {self.q_scale:g}")
        check_std("latent_std", self.latent_std)
        check_latent_drive("latent_drive", self.latent_drive)
        check_nonnegative("eval_until_s", self.eval_until_s)
        if not self.conditions or not self.estimators:
            raise ConfigError("a study needs at least one condition and one estimator")
        dt_s = TimeScheme().dt_s  # a study's plant steps at the scheme's default
        for c in self.controllers:
            params = CONTROLLERS.params(c.name, c.settings_with(self.stop))
            check_time_step = getattr(params, "check_time_step", None)
            if check_time_step is not None:
                check_time_step(dt_s)
        for what, items in (
            ("condition", [c.name for c in self.conditions]),
            ("estimator label", [e.label for e in self.estimators]),
            ("controller label", [c.label for c in self.controllers]),
        ):
            dup = {n for n in items if items.count(n) > 1}
            if dup:
                raise ConfigError(f"duplicate {what} {sorted(dup)[0]!r}")
        labels = [e.label for e in self.estimators]
        for c in self.controllers:
            if c.estimators and not c.needs_estimator:
                raise ConfigError(
                    f"controller {c.label!r} acts on no estimator: estimators does not apply"
                )
            missing = [x for x in c.estimators if x not in labels]
            if missing:
                raise ConfigError(
                    f"controller {c.label!r} names estimator {missing[0]!r}, which the study "
                    f"does not have (its estimators: {', '.join(labels)})"
                )
        if self.kind == "closed_loop" and self.controllers:
            paired = {
                e for c in self.controllers if c.needs_estimator for e in (c.estimators or labels)
            }
            alone = [x for x in labels if x not in paired]
            if alone and any(c.needs_estimator for c in self.controllers):
                raise ConfigError(
                    f"estimator {alone[0]!r} runs with no controller: every controller "
                    "that acts on a belief names other estimators"
                )
        if self.has_bayes and BAYES in labels:
            raise ConfigError(
                f"estimator label {BAYES!r} is the exact reference's row; label it otherwise"
            )

    @property
    def has_bayes(self) -> bool:
        """Whether runs add the ``bayes`` reference row (open loop, unless ``bayes = false``)."""
        return self.bayes and self.kind == "open_loop"

    def with_runs(self, runs: int) -> StudyConfig:
        """Copy with ``runs`` runs of every condition (a condition's own count included)."""
        conditions = tuple(dataclasses.replace(c, runs=0) for c in self.conditions)
        return dataclasses.replace(self, runs=runs, conditions=conditions)

    def runs_of(self, condition: Condition) -> int:
        """Monte Carlo runs of ``condition``: its own count, else the study's."""
        return condition.runs or self.runs

    @property
    def total_runs(self) -> int:
        """Monte Carlo runs over every condition."""
        return sum(self.runs_of(c) for c in self.conditions)

    def learns_noise(self, spec: EstimatorSpec) -> bool:
        """Whether the row ``spec`` learns the sensor's noise level by the variational
        scale (its own ``estimate_noise``, else ``[measurement] estimate_noise``)."""
        own = spec.estimate_noise
        return self.measurement.estimate_noise if own is None else own

    def runs_text(self) -> str:
        """``20 runs per condition``, or the counts of conditions that differ."""
        counts = [self.runs_of(c) for c in self.conditions]
        if len(set(counts)) == 1:
            return f"{counts[0]} runs per condition"
        return "runs per condition: " + ", ".join(
            f"{c.name} {n}" for c, n in zip(self.conditions, counts, strict=True)
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-data record (JSON-compatible)."""
        d = dataclasses.asdict(self)
        # An estimator's own latent noise only where it has one: the records (and
        # fingerprints) of studies without it are those of before.
        d["estimators"] = [
            {"name": e.name, "label": e.label, "settings": dict(e.settings)}
            | ({} if e.latent_std is None else {"latent_std": e.latent_std})
            | ({} if e.latent_drive is None else {"latent_drive": e.latent_drive})
            | ({} if e.estimate_noise is None else {"estimate_noise": e.estimate_noise})
            for e in self.estimators
        ]
        d["controllers"] = [
            {"name": c.name, "label": c.label, "settings": dict(c.settings)}
            | ({"estimators": list(c.estimators)} if c.estimators else {})
            for c in self.controllers
        ]
        for c in d["conditions"]:
            c["errors"] = [{"model": m, **dict(s)} for m, s in c["errors"]]
        return d

    def fingerprint(self) -> str:
        """Hash of everything that affects results (runs excluded: resume may extend).

        Fields added since a study was first written are left out while they
        hold their defaults, so the directories of earlier versions still resume.
        """
        d = self.to_dict()
        d.pop("runs")
        d.pop("representative_runs")
        if not d["controllers"]:
            d.pop("controllers")
        if d["latent_drive"] == "constant":
            d.pop("latent_drive")
        for section, defaults in (("prior", PriorSpec()), ("measurement", MeasurementModel())):
            for key in _ADDED_DEFAULTS[section]:
                if d[section][key] == getattr(defaults, key):
                    d[section].pop(key)
        # ``truth_from_prior`` stays in at its default: runs that draw their truth
        # differ from those of the versions before it, which must not be resumed.
        for c in d["conditions"]:
            c.pop("runs")
            if not c["errors"]:
                c.pop("errors")
            if not c["protocol"] and self.kind == "open_loop":
                c["protocol"] = OPEN_LOOP_PROTOCOL
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()

    def controller_specs(self) -> tuple[ControllerSpec, ...]:
        """The controllers each estimator is paired with (the oracle excluded)."""
        if self.kind == "open_loop":
            return (_PLAYBACK,)
        if self.controllers:
            return tuple(c for c in self.controllers if c.needs_estimator)
        return tuple(ControllerSpec(name=r) for r in self.stop.rules)

    def rows(self) -> list[Row]:
        """Every (estimator, controller) row of the results, labelled.

        Open loop: one row per estimator, labelled by it. Closed loop: the
        controllers that need no estimator first (the oracle, labelled by the
        controller), then each estimator with each controller (``ekf/paper``), or
        with those naming it in their ``estimators``.
        """
        if self.kind == "open_loop":
            return [Row(e.label, e, _PLAYBACK) for e in self.estimators]
        alone = [c for c in self.controllers if not c.needs_estimator]
        if not any(c.name == _ORACLE.name for c in alone):
            alone.insert(0, _ORACLE)
        rows = [Row(c.label, None, c) for c in alone]
        rows += [
            Row(f"{e.label}/{c.label}", e, c)
            for e in self.estimators
            for c in self.controller_specs()
            if not c.estimators or e.label in c.estimators
        ]
        return rows


# ----------------------------------------------------------------- TOML loading
#: TOML integers are 64-bit; a larger one cannot come from a valid document.
_TOML_INT_RANGE = (-(2**63), 2**63 - 1)


def _key_name(key: object) -> str:
    """A key as messages show it: as is, or quoted when it is not printable text."""
    return key if isinstance(key, str) and key.isprintable() else repr(key)


def _unknown(keys: object, allowed: set[str]) -> list[Any]:
    """Keys outside ``allowed``, sorted (keys of any type: a dict need not come from TOML)."""
    return sorted((k for k in keys if k not in allowed), key=repr)  # type: ignore[attr-defined]


def _check_toml_ints(value: Any, where: str) -> None:
    """Reject integers outside TOML's 64-bit range anywhere in ``value`` (they overflow floats)."""
    if isinstance(value, bool):
        return
    if isinstance(value, int):
        lo, hi = _TOML_INT_RANGE
        if not lo <= value <= hi:
            raise ConfigError(
                f"{where or 'study'}: an integer of {value.bit_length()} bits is outside "
                "TOML's 64-bit range"
            )
    elif isinstance(value, Mapping):
        for k, v in value.items():
            _check_toml_ints(v, f"{where}.{_key_name(k)}" if where else _key_name(k))
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_toml_ints(v, f"{where}[{i}]")


def _build(cls: type, data: Mapping[str, Any], where: str) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} must be a table")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = _unknown(data, names)
    if unknown:
        raise ConfigError(
            f"unknown key {unknown[0]!r} in {where}; allowed: {', '.join(sorted(names))}"
        )
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        v = data[f.name]
        if isinstance(v, list):
            v = tuple(v)
        values[f.name] = v
    try:
        return cls(**values)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _conditions(raw: Mapping[str, Any]) -> tuple[Condition, ...]:
    listed = raw.get("conditions", [])
    if not isinstance(listed, list | tuple):
        raise ConfigError("conditions must be an array of tables ([[conditions]])")
    conds: list[Condition] = []
    for i, c in enumerate(listed):
        conds.append(_build(Condition, c, f"conditions[{i}]"))
    grid = raw.get("grid")
    base = raw.get("grid_base", {})
    if not isinstance(base, Mapping):
        raise ConfigError("grid_base must be a table of condition fields")
    if grid is None and base:
        raise ConfigError("grid_base sets the fields of [grid] conditions, but there is no [grid]")
    if grid is not None:
        if not isinstance(grid, Mapping) or not grid:
            raise ConfigError("[grid] must map condition fields to lists of values")
        fields_ = {f.name for f in dataclasses.fields(Condition)} - {"name", "runs"}
        unknown = _unknown(grid, fields_)
        if unknown:
            raise ConfigError(
                f"unknown key {unknown[0]!r} in [grid]; allowed: {', '.join(sorted(fields_))}"
            )
        keys = list(grid)
        lists = [v if isinstance(v, list) else [v] for v in grid.values()]
        for key, values in zip(keys, lists, strict=True):
            if not values:
                raise ConfigError(f"[grid] {key} is an empty list: the grid has no conditions")
        check_count("[grid] combinations", math.prod(map(len, lists)), maximum=_MAX_CONDITIONS)
        for combo in itertools.product(*lists):
            conds.append(
                _build(Condition, {**base, **dict(zip(keys, combo, strict=True))}, "[grid]")
            )
    return tuple(conds) if conds else (Condition(),)


def _named_specs(raw: Any, what: str, spec_type: type) -> tuple[Any, ...]:
    """``[[estimators]]`` or ``[[controllers]]``: tables of name, label, settings (or names)."""
    if not isinstance(raw, list | tuple):
        raise ConfigError(f"{what} must be an array of tables ([[{what}]])")
    specs = []
    for i, e in enumerate(raw):
        if isinstance(e, str):
            e = {"name": e}
        where = f"{what}[{i}]"
        if not isinstance(e, Mapping):
            raise ConfigError(f"{where} must be a table or a name")
        allowed = {"name", "settings", "label"} | (
            {"latent_std", "latent_drive", "estimate_noise"}
            if spec_type is EstimatorSpec
            else {"estimators"}
        )
        unknown = _unknown(e, allowed)
        if unknown:
            raise ConfigError(
                f"unknown key {unknown[0]!r} in {where}; allowed: {', '.join(sorted(allowed))}"
            )
        if "name" not in e:
            raise ConfigError(f"{where} needs a name")
        settings = e.get("settings", {})
        if not isinstance(settings, Mapping):
            raise ConfigError(f"{where}.settings must be a table")
        own = ("latent_std", "latent_drive", "estimate_noise", "estimators")
        extra = {k: e[k] for k in own if k in e}
        specs.append(
            spec_type(name=e["name"], label=e.get("label", ""), settings=settings, **extra)
        )
    return tuple(specs)


def _estimators(raw: Any) -> tuple[EstimatorSpec, ...]:
    if raw is None:
        return (EstimatorSpec(name="openloop"),)
    return _named_specs(raw, "estimators", EstimatorSpec)


def _controllers(raw: Any) -> tuple[ControllerSpec, ...]:
    if raw is None:
        return ()
    return _named_specs(raw, "controllers", ControllerSpec)


_NESTED = {"conditions", "estimators", "controllers", "stop", "measurement", "prior", "plant"}
_SCALAR_KEYS = tuple(f.name for f in dataclasses.fields(StudyConfig) if f.name not in _NESTED)
_TOP_KEYS = {*_SCALAR_KEYS, *_NESTED, "grid", "grid_base", "description"}


def study_from_dict(raw: Mapping[str, Any], default_name: str = "study") -> StudyConfig:
    """Build a :class:`StudyConfig` from parsed TOML; unknown keys are errors.

    Parameters
    ----------
    raw
        The document, as :mod:`tomllib` returns it.
    default_name
        The study's name when ``raw`` has none.

    Raises
    ------
    ConfigError
        An unknown key, a value of the wrong type or outside its range, or an
        integer outside TOML's 64-bit range.
    """
    if not isinstance(raw, Mapping):
        raise ConfigError(f"a study must be a table, got {type(raw).__name__}")
    _check_toml_ints(raw, "")
    unknown = _unknown(raw, _TOP_KEYS)
    if unknown:
        raise ConfigError(
            f"unknown key {unknown[0]!r} in study; allowed: {', '.join(sorted(_TOP_KEYS))}"
        )
    scalars = {k: raw[k] for k in _SCALAR_KEYS if k in raw}
    for k in ("runs", "seed", "steps", "representative_runs"):
        if k in scalars and not isinstance(scalars[k], int):
            raise ConfigError(f"{k} must be an integer, got {scalars[k]!r}")
    scalars.setdefault("name", default_name)
    try:
        return StudyConfig(
            **scalars,
            conditions=_conditions(raw),
            estimators=_estimators(raw.get("estimators")),
            controllers=_controllers(raw.get("controllers")),
            stop=_build(StopRule, raw.get("stop", {}), "[stop]"),
            measurement=_build(MeasurementModel, raw.get("measurement", {}), "[measurement]"),
            prior=_build(PriorSpec, raw.get("prior", {}), "[prior]"),
            plant=_build(PlantSpec, raw.get("plant", {}), "[plant]"),
        )
    except TypeError as exc:
        raise ConfigError(f"study: {exc}") from None


def preset_names() -> list[str]:
    """Names of the shipped presets."""
    return sorted(p.stem for p in _PRESETS.glob("*.toml"))


def preset_path(name: str) -> Path:
    """Path of a shipped preset."""
    path = _PRESETS / f"{name}.toml"
    if not path.is_file():
        raise ConfigError(f"unknown study {name!r}; presets: {', '.join(preset_names())}")
    return path


def load_study(name_or_path: str | Path) -> list[StudyConfig]:
    """Load a preset by name or a TOML file; a file may ``include`` other presets.

    A relative ``.toml`` path in ``include`` is read beside the including file (or,
    when there is none there, from the working directory). An include file's ``set``
    table applies to every study it includes (``set =
    { model = "parametric", measurement = { estimate_shift = true } }``): the
    sections ``stop``, ``measurement``, ``prior`` and ``plant`` are merged key by
    key, any other key replaces the study's.

    Parameters
    ----------
    name_or_path
        A preset name (``fig6``) or a path ending in ``.toml``.

    Returns
    -------
    list of StudyConfig
        One study, or several for a file with ``include = ["fig6", ...]`` (the
        ``paper`` preset).

    Raises
    ------
    ConfigError
        An unknown preset, an unreadable, non-UTF-8 or invalid TOML file, an
        include that is not a list of names or that includes itself, or an
        invalid study (:func:`study_from_dict`).
    """
    return _load_study(name_or_path, (), {})


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read study file {path}: {exc.strerror or exc}") from None
    skip = 3 if data.startswith(b"\xef\xbb\xbf") else 0  # a UTF-8 byte-order mark
    try:
        text = data[skip:].decode("utf-8")
    except UnicodeDecodeError as exc:
        bad = skip + exc.start
        raise ConfigError(
            f"{path} is not UTF-8 text (byte 0x{data[bad]:02x} at offset {bad})"
        ) from None
    try:
        return tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError, or an integer of more than 4300 digits
        raise ConfigError(f"{path} is not valid TOML: {exc}") from None


#: Sections of a study that ``set`` merges key by key rather than replaces.
_MERGED_SECTIONS = ("stop", "measurement", "prior", "plant")


def _with_settings(raw: Mapping[str, Any], settings: Mapping[str, Any]) -> dict[str, Any]:
    """``raw`` with an include file's ``set`` applied: its sections merged, the rest replaced."""
    out = dict(raw)
    for key, value in settings.items():
        if key in _MERGED_SECTIONS and isinstance(value, Mapping):
            base = out.get(key, {})
            out[key] = {**(base if isinstance(base, Mapping) else {}), **value}
        else:
            out[key] = value
    return out


def _beside(including: Path, name: str) -> str | Path:
    """An included ``.toml`` file's path: a relative one is read beside the file that
    includes it (where it was written), or else from the working directory."""
    given = Path(name)
    if given.suffix != ".toml" or given.is_absolute():
        return name
    beside = including.parent / given
    return beside if beside.exists() else name


def _load_study(
    name_or_path: object, chain: tuple[Path, ...], settings: Mapping[str, Any]
) -> list[StudyConfig]:
    if not isinstance(name_or_path, str | Path) or not str(name_or_path):
        raise ConfigError(f"a study is a preset name or a .toml file, got {name_or_path!r}")
    if "\0" in str(name_or_path):
        raise ConfigError(f"a study name or path cannot contain NUL: {str(name_or_path)!r}")
    text_path = Path(name_or_path)
    path = text_path if text_path.suffix == ".toml" else preset_path(str(name_or_path))
    key = path.resolve()
    if key in chain:
        cycle = " -> ".join(str(p) for p in (*chain[chain.index(key) :], key))
        raise ConfigError(f"{path} includes itself ({cycle})")
    raw = _read_toml(path)
    if "include" in raw:
        extra = _unknown(raw, {"include", "description", "set"})
        if extra:
            raise ConfigError(f"unknown key {extra[0]!r} beside include in {path}")
        names = raw["include"]
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise ConfigError(
                f"include in {path} must be a list of preset names or .toml files, got {names!r}"
            )
        own = raw.get("set", {})
        if not isinstance(own, Mapping):
            raise ConfigError(f"set in {path} must be a table of study settings")
        if "name" in own or "include" in own:
            raise ConfigError(f"set in {path} cannot set a study's name or include")
        # The outer file's settings win over an inner one's.
        merged = _with_settings(own, settings)
        return [
            s for name in names for s in _load_study(_beside(path, name), (*chain, key), merged)
        ]
    return [study_from_dict(_with_settings(raw, settings), default_name=path.stem)]
