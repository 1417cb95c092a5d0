"""Wiring: the dynamics the estimators assume, built from a model name and tuning.

Truth and assumption stay apart: the plant gets the true parameters
(``studies.runs``); the estimators get the learned model, with the process noise
tuned here.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from estimators.augment import ConstantStates
from estimators.gaussian import Gaussian
from estimators.interfaces import (
    f_and_jacobians,
    linearize_dynamics,
    linearized_rollout,
    process_noise_diagonal,
    rollout,
)
from estimators.layout import LATENT, PARAMETERS, StateLayout
from plant.errors import ConfigError
from plant.protocols import DEVICE_MAX_C, DEVICE_MIN_C
from plant.tissue import BRAIN

__all__ = [
    "LATENT_DRIVES",
    "SENSOR_SHIFT",
    "InflatedNoise",
    "assumed_dynamics",
    "build_dynamics",
    "check_latent_drive",
    "heating_drive",
    "prior_belief",
    "with_sensor_shift",
]

#: Name of the sensor's relative shift as a state.
SENSOR_SHIFT = "sensor_shift"

#: How the latent process noise follows the input (see :class:`InflatedNoise`).
LATENT_DRIVES = ("constant", "heating")


def heating_drive(u_C: Any) -> np.ndarray:
    """The device's heating drive in [0, 1]: 0 when off (at body temperature), 1 at full.

    ``(u_C - 37) / (70 - 37)``, clipped: the surface's excess over the body's
    temperature, to which the heat flux into the tissue is proportional (and, as
    :class:`InflatedNoise` takes it, a learned model's error in a step).
    """
    u = np.asarray(u_C, dtype=np.float64)
    return np.clip((u - DEVICE_MIN_C) / (DEVICE_MAX_C - DEVICE_MIN_C), 0.0, 1.0)


def check_latent_drive(name: str, value: object) -> str:
    """A latent noise's drive: one of :data:`LATENT_DRIVES` (else one ConfigError line)."""
    if value not in LATENT_DRIVES:
        raise ConfigError(f"{name} must be one of {', '.join(LATENT_DRIVES)}, got {value!r}")
    return str(value)


class InflatedNoise:
    """A ``Dynamics`` with more process noise than the wrapped model's.

    ``Q = scale * Q_model + latent_std^2`` on the diagonal of the latent states
    (the layout's ``latent`` group; physical and parameter states get none). The learned model's Q
    comes from its validation residuals on nominal data, and its latent states
    (the unseen temperature profile) get none; a filter facing modelling errors
    the model never saw must be allowed to move them, or it keeps a bias (about
    0.2 C for the EKF and 1 C for a particle filter under Table II, measured).

    With ``latent_drive = "heating"`` the latent standard deviation is
    ``latent_std`` times :func:`heating_drive` of the step's input: the model's
    error is that of the heat it is told of, so a step with the device off adds
    none. A filter then stays as confident while the tissue cools as its
    parameters make it, instead of widening by a random walk the model does not
    need there (measured in the ``joint`` conditions nearer the nominal tissue, 100
    runs each: with the constant walk the mean NEES of T of the EKF, FLS and ``mm``
    after 150 s was 0.2-1.0, the exact posterior's 0.8-1.4).
    """

    #: ``f`` is the wrapped model's (what :mod:`control.symbolic` reads).
    noise_only = True

    def __init__(
        self,
        base: Any,
        scale: float = 1.0,
        latent_std: float = 0.0,
        latent_drive: str = "constant",
    ) -> None:
        check_latent_drive("latent_drive", latent_drive)
        self._base = base
        self.scale = float(scale)
        self.latent_drive = latent_drive
        self.state_names = base.state_names
        self.dt_s = base.dt_s
        self.layout = StateLayout.of(base)
        self.state_groups = dict(self.layout.groups)
        self._extra = np.diag(self.layout.per_group({LATENT: latent_std**2}))
        self._extra_diag = np.diagonal(self._extra).copy()

    @property
    def base(self) -> Any:
        """The wrapped model."""
        return self._base

    @property
    def dim(self) -> int:
        """State dimension."""
        return self._base.dim

    def f(self, x: np.ndarray, u: Any) -> np.ndarray:
        """Next state (the wrapped model's)."""
        return self._base.f(x, u)

    def jacobian(self, x: np.ndarray, u: Any) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians (the wrapped model's)."""
        return self._base.jacobian(x, u)

    def f_and_jacobian(self, x: np.ndarray, u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Next state and Jacobians in one pass, when the wrapped model has it."""
        return f_and_jacobians(self._base, x, u)  # type: ignore[no-any-return]

    def linearize(self, x: np.ndarray, u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``f``, ``F`` and this model's ``Q`` in one pass (see ``Dynamics.linearize``)."""
        fx, F, Q = linearize_dynamics(self._base, x, u)
        return fx, F, self._noise(Q, u)

    def linearized_rollout(
        self, x0: np.ndarray, u: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The wrapped model's path (see :func:`estimators.interfaces.linearized_rollout`),
        with this model's ``Q``."""
        X, F, G, Q = linearized_rollout(self._base, x0, u)
        return X, F, G, self._noise(Q, u)

    def rollout(self, x0: np.ndarray, u: Any) -> np.ndarray:
        """The wrapped model's path (see :func:`estimators.interfaces.rollout`)."""
        return rollout(self._base, x0, u)

    def process_noise(self, x: np.ndarray, u: Any) -> np.ndarray:
        """The wrapped model's Q, scaled, plus the latent-state noise."""
        return self._noise(np.asarray(self._base.process_noise(x, u)), u)

    def process_noise_diagonal(self, x: np.ndarray, u: Any) -> np.ndarray | None:
        """The diagonal of :meth:`process_noise` when the wrapped model's ``Q`` is
        diagonal, else None: the same floats (the latent noise is diagonal)."""
        diag = process_noise_diagonal(self._base, x, u)
        if diag is None:
            return None
        drive2 = self._drive_squared(u, diag.shape[:-1])
        if drive2 is None:
            return self.scale * diag + self._extra_diag
        if isinstance(drive2, float):
            return self.scale * diag + self._extra_diag * drive2
        return self.scale * diag + self._extra_diag * drive2[..., None]

    def _noise(self, Q: np.ndarray, u: Any) -> np.ndarray:
        """``scale * Q`` plus the latent noise of the inputs ``u`` (one, or one per ``Q``)."""
        drive2 = self._drive_squared(u, Q.shape[:-2])
        if drive2 is None:
            return self.scale * Q + self._extra
        if isinstance(drive2, float):
            return self.scale * Q + self._extra * drive2
        return self.scale * Q + self._extra * drive2[..., None, None]

    def _drive_squared(self, u: Any, lead: tuple[int, ...]) -> float | np.ndarray | None:
        """The squared heating drive of the inputs ``u``: None for the constant walk, a
        float for one input (a filter's step: numpy's clip costs more than the rest),
        else an array of shape ``lead`` (one input per noise matrix)."""
        if self.latent_drive == "constant":
            return None
        ua = np.asarray(u, dtype=np.float64)
        if ua.size == 1:
            v = (float(ua.reshape(())) - DEVICE_MIN_C) / (DEVICE_MAX_C - DEVICE_MIN_C)
            d = min(max(v, 0.0), 1.0)
            return d * d
        drive = heating_drive(ua).ravel()
        if drive.size != int(np.prod(lead)):
            raise ValueError(f"{drive.size} inputs for process noise of {lead} states")
        return (drive**2).reshape(lead)


def build_dynamics(
    model: str,
    q_scale: float = 1.0,
    latent_std: float = 0.0,
    body_walk_std_C: float | None = None,
    latent_drive: str = "constant",
) -> Any:
    """The NSS model ``model`` (name or path) with tuned process noise
    (:class:`InflatedNoise`); with ``body_walk_std_C``, the body temperature's
    offset as the state ``body_offset_C`` (:class:`nss.body.BodyOffset`, that random
    walk per step, inside the tuning)."""
    from nss import load_dynamics
    from nss.body import BodyOffset

    base: Any = load_dynamics(model)
    if body_walk_std_C is not None:
        if base.dose_law is None:
            raise ConfigError(
                f"model {model!r} learns its dose rate outright: it cannot carry a body offset"
            )
        base = BodyOffset(base, base.dose_law, body_walk_std_C)
    if q_scale == 1.0 and latent_std == 0.0:
        return base
    return InflatedNoise(base, q_scale, latent_std, latent_drive)


#: :func:`build_dynamics`, memoised: loading a checkpoint is pure, so each Monte
#: Carlo worker process loads a model once.
assumed_dynamics = functools.lru_cache(maxsize=8)(build_dynamics)


def with_sensor_shift(dynamics: Any, walk_std: float) -> Any:
    """``dynamics`` with the state ``sensor_shift`` appended (unless it has one already)."""
    if SENSOR_SHIFT in StateLayout.of(dynamics).names:
        return dynamics
    return ConstantStates(dynamics, (SENSOR_SHIFT,), walk_std)


def prior_belief(
    layout: StateLayout,
    *,
    T_mean_C: float,
    T_std_C: float,
    cem_std_min: float,
    parameter_stds: dict[str, float],
    parameter_std: float,
    latent_var: float,
) -> Gaussian:
    """The estimators' initial belief, by state name and group.

    ``T_C ~ N(T_mean_C, T_std_C^2)``, ``CEM_min ~ N(0, cem_std_min^2)``, latent
    states at rest with variance ``latent_var``, parameter states at their
    nominal 0 with the standard deviation ``parameter_stds`` gives by name, or
    ``parameter_std``; independent, but for the body offset ``body_offset_C``
    (from the model's rest temperature, 37 C): a body at rest is at its own
    temperature, so ``T_C = 37 + offset``, the offset ``N(T_mean_C - 37,
    T_std_C^2)`` (``T_C`` keeps a variance of ``(0.01 T_std_C)^2`` of its own, so
    the covariance stays positive definite).
    """
    mean = np.zeros(layout.dim)
    mean[layout.index("T_C")] = T_mean_C
    var = layout.per_group({LATENT: latent_var, PARAMETERS: parameter_std**2}, default=latent_var)
    var[layout.index("T_C")] = T_std_C**2
    var[layout.index("CEM_min")] = cem_std_min**2
    for name, std in parameter_stds.items():
        if name in layout.group(PARAMETERS):
            var[layout.index(name)] = std**2
    from nss.body import BODY_OFFSET  # (nss loads its kernels: only when needed)

    cov = np.diag(var)
    if BODY_OFFSET in layout.names:
        iT, iB = layout.index("T_C"), layout.index(BODY_OFFSET)
        mean[iB] = T_mean_C - BRAIN.T_blood_C
        cov[iB, iB] = cov[iT, iB] = cov[iB, iT] = T_std_C**2
        cov[iT, iT] = T_std_C**2 * (1.0 + 1e-4)
    return Gaussian(mean, cov)
