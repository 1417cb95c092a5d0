"""Process-noise estimate from one-step validation residuals."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from nss.layout import slices
from plant.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from nss.model import NSSNet
    from nss.training import Trajectories

__all__ = ["DEFAULT_PARAMETER_STD", "ProcessNoise", "estimate_process_noise"]

#: Default random walk of the parameter states: standard deviation per step.
DEFAULT_PARAMETER_STD = 1e-4
#: Fields a model without parameter states leaves out of its record.
_PARAMETER_FIELDS = ("n_parameters", "parameter_std")


@dataclass(frozen=True, slots=True, kw_only=True)
class ProcessNoise:
    """Additive process noise of the NSS, per step.

    ``Q(x, u) = diag(T_std_C**2, (cem_rel_std * dCEM)**2 + cem_abs_std_min**2,
    latent_std**2 ..., parameter_std**2 ...)`` where ``dCEM = f(x, u)[1] - x[1]`` is
    the predicted dose increment: the dose error of one step is relative to that
    increment (the dose rate is learned in log coordinates), with a small absolute
    floor so ``Q`` stays positive definite at rest.

    ``T_std_C`` and ``cem_rel_std`` are the standard deviations of one-step
    residuals on the validation episodes with the physical states set to the
    truth and the latent states carried by the model. Latent residuals cannot
    be observed; ``latent_std`` is the temperature residual on the latent
    (normalised-temperature) scale.

    The ``n_parameters`` parameter states (after the latent states) are constant
    under the map; ``parameter_std`` is their random walk per step, which lets a
    filter keep adapting them (a setting, not estimated: the training data hold
    each parameter constant; default :data:`DEFAULT_PARAMETER_STD`).
    """

    T_std_C: float
    cem_rel_std: float
    cem_abs_std_min: float
    latent_std: float
    n_latent: int
    n_parameters: int = 0
    parameter_std: float = DEFAULT_PARAMETER_STD

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("n_latent", "n_parameters"):
                if int(v) != v or v < 0:
                    raise ConfigError(f"{f.name} must be a non-negative integer, got {v}")
                object.__setattr__(self, f.name, int(v))
                continue
            v = float(v)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"process noise {f.name} must be finite and > 0, got {v}")
            object.__setattr__(self, f.name, v)

    def matrix(self, dcem_min: NDArray[np.float64]) -> NDArray[np.float64]:
        """``Q (..., n, n)`` given the predicted dose increments ``dcem_min (...)``."""
        d = np.asarray(dcem_min, dtype=np.float64)
        s = slices(self.n_latent)  # the parameter states follow the latent ones
        dim = s.dim + self.n_parameters
        Q = np.zeros((*d.shape, dim, dim))
        Q[..., s.T, s.T] = self.T_std_C**2
        Q[..., s.CEM, s.CEM] = (self.cem_rel_std * d) ** 2 + self.cem_abs_std_min**2
        z = np.arange(s.dim)[s.latent]
        Q[..., z, z] = self.latent_std**2
        p = np.arange(s.dim, dim)
        Q[..., p, p] = self.parameter_std**2
        return Q

    def to_dict(self) -> dict[str, float | int]:
        """JSON-ready record; without parameter states, their fields are left out."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        if not self.n_parameters:
            for name in _PARAMETER_FIELDS:
                del d[name]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ProcessNoise:
        """Rebuild from :meth:`to_dict`; missing or unknown keys are rejected.

        ``n_parameters`` and ``parameter_std`` may be missing (a record written
        before parameter states, or of a model without them).
        """
        names = {f.name for f in fields(cls)}
        required = names - set(_PARAMETER_FIELDS)
        if not required <= set(d) <= names:
            raise ConfigError(f"process-noise keys differ from {sorted(names)}: {sorted(d)}")
        return cls(**d)


def estimate_process_noise(
    net: NSSNet,
    data: Trajectories | Sequence[Trajectories],
    parameter_std: float = DEFAULT_PARAMETER_STD,
) -> ProcessNoise:
    """Fit :class:`ProcessNoise` to the one-step residuals of ``net`` on ``data``.

    Parameters
    ----------
    net
        Trained model.
    data
        Validation episodes (each under its own parameter values for a model with
        parameter states, which are set to them), or groups of them of different
        lengths (the residuals of all are pooled).
    parameter_std
        Random walk of the parameter states (not estimated: constant in the data).
    """
    from nss.training import _as_groups  # not at the top: nss.training imports this module

    groups = _as_groups(data)
    parts = [_residuals(net, g) for g in groups]
    rT_all = np.concatenate([p[0] for p in parts])
    rc_all = np.concatenate([p[1] for p in parts])
    t_std = max(float(np.sqrt(np.mean(rT_all**2))), 1e-6)
    rel = max(float(np.sqrt(np.mean(rc_all**2))), 1e-6)
    # Floor of the dose noise: a thousandth of the smallest increment seen at rest.
    smallest = min(float(np.min(np.diff(g.cem_min, axis=1))) for g in groups)
    floor = max(smallest * 1e-3, 1e-12)
    return ProcessNoise(
        T_std_C=t_std,
        cem_rel_std=rel,
        cem_abs_std_min=floor,
        latent_std=t_std / net.norm.T_std_C,
        n_latent=net.arch.n_latent,
        n_parameters=len(net.arch.parameters),
        parameter_std=parameter_std,
    )


def _residuals(net: NSSNet, data: Trajectories) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One-step residuals of T and of the log dose increment on ``data``'s episodes."""
    import torch

    from nss.training import start_parameters

    dtype = net.mlp[0].weight.dtype
    u = torch.as_tensor(data.u_C, dtype=dtype)
    T = torch.as_tensor(data.T_C, dtype=dtype)
    c = torch.as_tensor(data.cem_min, dtype=dtype)
    E, K = u.shape
    s = net.arch.slices
    rT, rc = [], []
    with torch.no_grad():
        x = net.rest_state(E)
        x[:, s.parameters] = start_parameters(net, data)
        for k in range(K):
            x[:, s.T] = T[:, k]
            x[:, s.CEM] = c[:, k]
            x_next = net(x, u[:, k])
            rT.append((T[:, k + 1] - x_next[:, s.T]).double().numpy())
            d_pred = (x_next[:, s.CEM] - c[:, k]).double().numpy()
            d_true = (c[:, k + 1] - c[:, k]).double().numpy()
            ok = (d_pred > 0) & (d_true > 0)
            rc.append(np.log(d_true[ok] / d_pred[ok]))
            x = x_next
    return np.concatenate(rT), np.concatenate(rc)
