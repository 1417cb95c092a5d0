"""The NSS architecture record: sizes and structure of the learned state map."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from nss.layout import (
    D_ALPHA,
    D_R,
    PHYSICAL_STATES,
    StateSlices,
    check_parameters,
    slices,
    state_groups,
)
from plant.errors import ConfigError

__all__ = ["ACTIVATIONS", "NSSArchitecture"]

#: Activations with an analytic derivative in :mod:`nss.dynamics`.
ACTIVATIONS = ("tanh",)

#: Bounds of the network's size: far above what the dynamics at one depth need (the
#: shipped models: 32, 64, 32), and below what runs out of memory before training.
MAX_HIDDEN_LAYERS = 16
MAX_HIDDEN_WIDTH = 4096


@dataclass(frozen=True, slots=True, kw_only=True)
class NSSArchitecture:
    """Structure of the neural state-space map ``x[k+1] = f(x[k], u[k])``.

    The public state is ``[T_C, CEM_min, z1 .. zm, p...]`` with ``m = n_latent``
    latent states (dimensionless, zero at rest) and the parameter states ``p``
    (:attr:`parameters`, zero at the nominal model), declared by group in
    :attr:`state_groups` (see :mod:`nss.layout`). One MLP maps the normalised
    features ``[t, (c), z, (a), v]`` (temperature, optionally the log dose, latent
    states, optionally the diffusivity error, input) to ``1 + m + 1`` outputs: the
    temperature increment, the latent increments and the log dose rate. The
    parameter states are constant under the map.

    Parameters
    ----------
    hidden
        Hidden-layer widths; the paper's MLP is ``(32, 64, 32)``.
    activation
        Hidden activation; only ``"tanh"`` (bounded, so every increment is
        bounded and rollouts cannot blow up).
    n_latent
        Number of latent states carrying the temperature profile behind the
        target depth.
    dose_input
        Feed ``log(CEM + eps)`` to the MLP. The paper's two-state model needs
        it (the dose is its only memory of the heating history); with latent
        states it is off, so the temperature does not depend on the dose, as in
        the physics.
    linear_bypass
        Add a linear map of the features to the MLP output (deepSI's
        ``feed_forward_nn`` habit). Heat conduction is linear, so the bypass
        learns the bulk of the temperature dynamics at once and the MLP the
        rest (the dose rate's kink at 43 C, the residual nonlinearity).
    dose_structure
        Give the log dose rate the Sapareto-Dewey form
        ``(breakpoint - Tm) * log R(Tm)`` at the step-mean temperature
        ``Tm = (T + T_next) / 2``, with ``log R`` below and above the breakpoint
        learned (started at log 0.25 and log 0.5), plus the MLP's output as a
        learned correction. Without it the MLP learns the whole log rate.
    dose_breakpoint_C
        Breakpoint of the structured dose rate [C].
    init_scale
        Standard deviation of the output layer's initial weights: the map
        starts near the identity (residual form).
    parameters
        Uncertain parameters carried as states, after the latent states, from
        :data:`nss.layout.PARAMETER_STATES`: ``d_alpha``, the relative error of the
        thermal diffusivity, enters the MLP as the feature ``a = d_alpha /
        parameter_scale`` (the net learns what the diffusivity does; see also
        :attr:`alpha_time_scale`); ``d_R``, the
        relative error of CEM43's ``R_high``, enters the structured dose rate as
        physics: ``log R`` above the breakpoint gains ``log(1 + d_R)``, as the
        plant's ``DoseConstant`` error scales ``R_high`` (``R_low`` unchanged).
        Nothing else depends on ``d_R``: the dose does not feed back into the
        temperature. Empty (the default) for a nominal model.
    parameter_scale
        Scale of the ``d_alpha`` feature (about the standard deviation of the
        training range).
    alpha_time_scale
        With ``d_alpha``, scale the temperature and latent increments by ``1 +
        d_alpha``: the heat equation with the diffusivity ``alpha (1 + d)`` is the
        nominal one with time running ``1 + d`` times as fast, so this is the
        diffusivity's first-order effect on one step (measured on the FEM: the
        shipped nominal model with its increments so scaled is within 0.15 C of the
        plant at ``d_alpha = +-0.3``, against 2-3 C unscaled); the MLP learns the
        rest from the feature.
    """

    hidden: tuple[int, ...] = (32, 64, 32)
    activation: str = "tanh"
    n_latent: int = 2
    dose_input: bool = False
    linear_bypass: bool = True
    dose_structure: bool = True
    dose_breakpoint_C: float = 43.0
    init_scale: float = 1e-3
    parameters: tuple[str, ...] = ()
    parameter_scale: float = 0.2
    alpha_time_scale: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "parameters", check_parameters(self.parameters))
        if D_R in self.parameters and not self.dose_structure:
            raise ConfigError(f"the parameter state {D_R!r} needs dose_structure=True")
        scale = float(self.parameter_scale)
        if not (math.isfinite(scale) and scale > 0):
            raise ConfigError(f"parameter_scale must be finite and > 0, got {scale}")
        object.__setattr__(self, "parameter_scale", scale)
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError(f"hidden widths must be positive integers, got {self.hidden}")
        if len(self.hidden) > MAX_HIDDEN_LAYERS or max(self.hidden) > MAX_HIDDEN_WIDTH:
            raise ConfigError(
                f"at most {MAX_HIDDEN_LAYERS} hidden layers of at most {MAX_HIDDEN_WIDTH} "
                f"units, got {self.hidden}"
            )
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        if self.n_latent < 0:
            raise ConfigError(f"n_latent must be >= 0, got {self.n_latent}")
        if not self.init_scale >= 0:
            raise ConfigError(f"init_scale must be >= 0, got {self.init_scale}")

    @property
    def n_state(self) -> int:
        """Dimension of the public state ``[T_C, CEM_min, z..., p...]``."""
        return len(PHYSICAL_STATES) + self.n_latent + len(self.parameters)

    @property
    def alpha_feature(self) -> bool:
        """Whether the MLP reads the diffusivity error (``d_alpha`` is a state)."""
        return D_ALPHA in self.parameters

    @property
    def time_scaled(self) -> bool:
        """Whether ``d_alpha`` scales the temperature and latent increments."""
        return self.alpha_feature and self.alpha_time_scale

    @property
    def n_features(self) -> int:
        """Width of the MLP input."""
        return 1 + int(self.dose_input) + self.n_latent + int(self.alpha_feature) + 1

    @property
    def n_outputs(self) -> int:
        """Width of the MLP output: dT, dz (m), log dose rate."""
        return 1 + self.n_latent + 1

    @property
    def state_groups(self) -> dict[str, tuple[str, ...]]:
        """The states by group, in state order: ``physical`` (``T_C``, ``CEM_min``),
        ``latent`` (``z1 .. zm``) and ``parameters`` (:attr:`parameters`). A fresh dict."""
        return state_groups(self.n_latent, self.parameters)

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the public state, units in the names (the groups' names in order)."""
        return tuple(name for names in self.state_groups.values() for name in names)

    @property
    def slices(self) -> StateSlices:
        """Where each group lies in the state (see :class:`nss.layout.StateSlices`)."""
        return slices(self.n_latent, self.parameters)

    def layer_shapes(self) -> list[tuple[int, int]]:
        """``(out, in)`` shape of each linear layer's weight, input to output."""
        widths = [self.n_features, *self.hidden, self.n_outputs]
        return [(widths[i + 1], widths[i]) for i in range(len(widths) - 1)]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record; a model without parameter states leaves their fields out
        (its record is the one written before they existed)."""
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        if self.parameters:
            d["parameters"] = list(self.parameters)
        else:
            del d["parameters"], d["parameter_scale"], d["alpha_time_scale"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NSSArchitecture:
        """Rebuild from :meth:`to_dict`; unknown keys are rejected."""
        known = {
            "hidden",
            "activation",
            "n_latent",
            "dose_input",
            "linear_bypass",
            "dose_structure",
            "dose_breakpoint_C",
            "init_scale",
            "parameters",
            "parameter_scale",
            "alpha_time_scale",
        }
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown architecture keys: {sorted(unknown)}")
        return cls(**{k: (tuple(v) if k in ("hidden", "parameters") else v) for k, v in d.items()})
