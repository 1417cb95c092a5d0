"""Estimators: one interface and every estimator behind it.

The package knows nothing of ablation: it sees a :class:`Dynamics` and a
:class:`Measurement`. Estimators are built by name through :func:`create`;
:func:`available` lists them (built-ins and plug-ins of the entry-point group
``necrotherm.estimators``). A model's parameter states (its layout's ``parameters``
group) are estimated jointly by every estimator, or hypothesised on a grid by
``mm`` (:class:`MultipleModelEstimator`, a likelihood-weighted bank of EKFs).
Modules that need filterpy (``ukf``) or gtsam (``fixed_lag``) are imported only
when those estimators are first used.
"""

from __future__ import annotations

from estimators.base import Estimator, StepInfo
from estimators.batch import BatchEKF
from estimators.ekf import EKFConfig, ExtendedKalmanFilter
from estimators.errors import EstimatorConfigError, EstimatorError
from estimators.gaussian import Gaussian, Trajectory
from estimators.interfaces import Dynamics, Measurement
from estimators.layout import LATENT, PARAMETERS, PHYSICAL, StateLayout
from estimators.linear import LinearDynamics, LinearMeasurement
from estimators.multiple_model import MMConfig, MultipleModelEstimator
from estimators.noise_adaptive import NoiseAdaptive, NoiseScaleConfig
from estimators.openloop import OpenLoop, OpenLoopConfig
from estimators.particle import ParticleFilter, PFConfig
from estimators.registry import (
    ENTRY_POINT_GROUP,
    Registration,
    available,
    create,
    get,
    make_config,
    register,
)

__all__ = [
    "ENTRY_POINT_GROUP",
    "LATENT",
    "PARAMETERS",
    "PHYSICAL",
    "BatchEKF",
    "Dynamics",
    "EKFConfig",
    "Estimator",
    "EstimatorConfigError",
    "EstimatorError",
    "ExtendedKalmanFilter",
    "Gaussian",
    "LinearDynamics",
    "LinearMeasurement",
    "MMConfig",
    "Measurement",
    "MultipleModelEstimator",
    "NoiseAdaptive",
    "NoiseScaleConfig",
    "OpenLoop",
    "OpenLoopConfig",
    "PFConfig",
    "ParticleFilter",
    "Registration",
    "StateLayout",
    "StepInfo",
    "Trajectory",
    "available",
    "create",
    "get",
    "make_config",
    "register",
]
