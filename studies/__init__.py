"""Monte Carlo studies of the estimators and controllers, from a script or the CLI.

A study is a :class:`Study` (conditions, estimators, controllers); :func:`run_study`
runs it and writes its directory, :func:`load_results` reads a finished one back, and
the results come as pandas data frames::

    from studies import Condition, EstimatorSpec, Study, run_study

    study = Study(
        name="alpha-sweep",
        runs=10,
        steps=300,
        conditions=[Condition(d_alpha=a, random_halfwidth=0.2) for a in (-0.2, 0, 0.2)],
        estimators=[EstimatorSpec(name="ekf"), EstimatorSpec(name="ukf")],
    )
    results = run_study(study, "results/alpha-sweep", executor="process")
    runs = results.runs_frame()          # one row per (condition, run, estimator)
    print(runs.groupby(["condition", "estimator"])["max_err_C"].mean())

The names below are the public API (docs/scripting.md); they are imported on first
use, so ``import studies`` stays cheap.

Study, Condition, EstimatorSpec, ControllerSpec, StopRule, MeasurementModel,
PriorSpec, PlantSpec
    The configuration (:mod:`studies.config`); ``Study`` is ``StudyConfig``.
load_study, study_from_dict, preset_names
    A preset or TOML file (a list of studies), a study from a dict as TOML gives it,
    the presets.
run_study, load_results
    Run a study into a directory; read a directory back (:mod:`studies.api`).
StudyResults
    A finished study: ``runs``, ``summary``, ``runs_frame()``, ``series_frame()``,
    ``summary_frame()`` (:mod:`studies.aggregate`, :mod:`studies.frames`).
make_executor
    ``"local"``, ``"process"`` or ``"ray"`` (:mod:`studies.executors`).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from studies.aggregate import StudyResults
    from studies.api import load_results, run_study
    from studies.config import (
        Condition,
        ControllerSpec,
        EstimatorSpec,
        MeasurementModel,
        PlantSpec,
        PriorSpec,
        StopRule,
        load_study,
        preset_names,
        study_from_dict,
    )
    from studies.config import StudyConfig as Study
    from studies.executors import make_executor

__all__ = [
    "Condition",
    "ControllerSpec",
    "EstimatorSpec",
    "MeasurementModel",
    "PlantSpec",
    "PriorSpec",
    "StopRule",
    "Study",
    "StudyResults",
    "load_results",
    "load_study",
    "make_executor",
    "preset_names",
    "run_study",
    "study_from_dict",
]

#: Where each public name lives: (module, name there).
_PUBLIC = {
    "Condition": ("studies.config", "Condition"),
    "ControllerSpec": ("studies.config", "ControllerSpec"),
    "EstimatorSpec": ("studies.config", "EstimatorSpec"),
    "MeasurementModel": ("studies.config", "MeasurementModel"),
    "PlantSpec": ("studies.config", "PlantSpec"),
    "PriorSpec": ("studies.config", "PriorSpec"),
    "StopRule": ("studies.config", "StopRule"),
    "Study": ("studies.config", "StudyConfig"),
    "StudyResults": ("studies.aggregate", "StudyResults"),
    "load_results": ("studies.api", "load_results"),
    "load_study": ("studies.config", "load_study"),
    "make_executor": ("studies.executors", "make_executor"),
    "preset_names": ("studies.config", "preset_names"),
    "run_study": ("studies.api", "run_study"),
    "study_from_dict": ("studies.config", "study_from_dict"),
}


def __getattr__(name: str) -> Any:
    try:
        module, attr = _PUBLIC[name]
    except KeyError:
        raise AttributeError(f"module 'studies' has no attribute {name!r}") from None
    return getattr(importlib.import_module(module), attr)


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
