"""Normalisation of states, input and increments, carried inside the model."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from plant.errors import ConfigError

__all__ = ["Normalizer"]

_TINY_RATE = 1e-300


@dataclass(frozen=True, slots=True, kw_only=True)
class Normalizer:
    """Affine maps between physical units and the MLP's unit scale.

    Features fed to the MLP::

        t = (T_C - T_mean_C) / T_std_C
        c = (log(CEM_min + cem_eps_min) - logc_mean) / logc_std     (if used)
        v = (u_C - u_mean_C) / u_std_C

    Outputs of the MLP are scaled back as::

        T_next  = T_C + dT_scale_C * o_T
        z_next  = z + (dT_scale_C / T_std_C) * o_z
        CEM_next = CEM_min + dt_min * exp(lograte_mean + lograte_std * o_r)

    so the dose increment is positive and its logarithm (which spans about
    eight decades over the data) is what the network learns.
    """

    T_mean_C: float
    T_std_C: float
    dT_scale_C: float
    u_mean_C: float
    u_std_C: float
    cem_eps_min: float
    logc_mean: float
    logc_std: float
    lograte_mean: float
    lograte_std: float

    def __post_init__(self) -> None:
        for f in fields(self):
            v = float(getattr(self, f.name))
            if not math.isfinite(v):
                raise ConfigError(f"normaliser field {f.name} is not finite: {v}")
            object.__setattr__(self, f.name, v)
        for name in ("T_std_C", "dT_scale_C", "u_std_C", "cem_eps_min", "logc_std", "lograte_std"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"normaliser field {name} must be > 0")

    @property
    def z_scale(self) -> float:
        """Scale of the latent increments (latent states live on the scale of ``t``)."""
        return self.dT_scale_C / self.T_std_C

    @classmethod
    def from_data(
        cls,
        T_C: ArrayLike | Sequence[ArrayLike],
        cem_min: ArrayLike | Sequence[ArrayLike],
        u_C: ArrayLike | Sequence[ArrayLike],
        dt_s: float,
        cem_eps_min: float = 0.1,
    ) -> Normalizer:
        """Fit the normaliser to trajectories.

        Parameters
        ----------
        T_C, cem_min
            ``(E, K+1)`` temperature [C] and thermal dose [min], or a list of such
            arrays, one per group of episodes of one length ``K`` (the statistics
            are those of all their steps).
        u_C
            ``(E, K)`` input [C], or a list of them (the groups of ``T_C``).
        dt_s
            Step [s].
        cem_eps_min
            Offset of the log-dose feature [min].
        """
        T_parts, c_parts, u_parts = (_groups(a) for a in (T_C, cem_min, u_C))
        T = np.concatenate([a.ravel() for a in T_parts])
        c = np.concatenate([a.ravel() for a in c_parts])
        u = np.concatenate([a.ravel() for a in u_parts])
        dT = np.concatenate([np.diff(a, axis=-1).ravel() for a in T_parts])
        dc = np.concatenate([np.diff(a, axis=-1).ravel() for a in c_parts])
        rate = np.maximum(dc, 0.0) / (dt_s / 60.0)
        lograte = np.log(np.maximum(rate, _TINY_RATE))
        logc = np.log(c + cem_eps_min)
        return cls(
            T_mean_C=T.mean(),
            T_std_C=max(T.std(), 1e-6),
            dT_scale_C=max(dT.std(), 1e-9),
            u_mean_C=u.mean(),
            u_std_C=max(u.std(), 1e-6),
            cem_eps_min=cem_eps_min,
            logc_mean=logc.mean(),
            logc_std=max(logc.std(), 1e-6),
            lograte_mean=lograte.mean(),
            lograte_std=max(lograte.std(), 1e-6),
        )

    def to_dict(self) -> dict[str, float]:
        """JSON-ready record (Python floats, exact round trip through ``repr``)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        """Rebuild from :meth:`to_dict`; missing or unknown keys are rejected."""
        names = {f.name for f in fields(cls)}
        if set(d) != names:
            raise ConfigError(
                f"normaliser keys differ: missing {sorted(names - set(d))}, "
                f"unknown {sorted(set(d) - names)}"
            )
        return cls(**d)


def _groups(a: ArrayLike | Sequence[ArrayLike]) -> list[np.ndarray]:
    """``a`` as a list of float arrays: a list of numpy arrays (groups), or one array."""
    if isinstance(a, (list, tuple)) and a and all(isinstance(x, np.ndarray) for x in a):
        return [np.asarray(x, float) for x in a]
    return [np.asarray(a, float)]
