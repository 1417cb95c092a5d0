"""The NSS as a torch module, in physical units at its boundary."""

from __future__ import annotations

import torch
from torch import nn

from nss.architecture import NSSArchitecture
from nss.normalization import Normalizer
from plant.tissue import BRAIN

__all__ = ["NSSNet"]


class NSSNet(nn.Module):
    """Residual neural state-space map in physical units.

    With ``x = [T_C, CEM_min, z1..zm, p...]`` (``arch.state_groups``) and input ``u_C``::

        a = [t, (c), z, (d_alpha / s_a), v]      normalised features (Normalizer)
        o = MLP(a) + L a                         hidden widths arch.hidden, tanh;
                                                 L the optional linear bypass
        T_next   = T + s (dT_scale * o[0])
        z_next   = z + s (z_scale * o[1:1+m])
        CEM_next = CEM + dt_min * exp(g + lograte_std * o[-1])
        p_next   = p

    where ``g = (43 - Tm) log R(Tm)`` at ``Tm = (T + T_next) / 2`` with learned
    ``log R`` (``arch.dose_structure``), else ``g = lograte_mean``. With the
    parameter state ``d_R``, ``log R`` at or above the breakpoint is the learned
    one plus ``log(1 + d_R)`` (``R_high (1 + d_R)``, as the plant's dose-constant
    error); ``s_a`` is ``arch.parameter_scale``; ``s = 1 + d_alpha`` with
    ``arch.alpha_time_scale`` (time runs that much faster), else 1.

    The MLP's output layer starts near zero, so the map starts near the
    identity in ``T`` and ``z``. Trained in float32; ``.double()`` gives the
    float64 reference for tests.

    Parameters
    ----------
    arch
        Sizes and structure.
    norm
        Normalisation fitted to the training data.
    dt_s
        Step [s].
    generator
        Source of the initial weights (deterministic for a seed).
    """

    def __init__(
        self,
        arch: NSSArchitecture,
        norm: Normalizer,
        dt_s: float,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.arch = arch
        self.norm = norm
        self.dt_s = float(dt_s)
        s = arch.slices
        # Where the states lie, as (B, 1) columns and the latent block.
        self._T = slice(s.T, s.T + 1)
        self._CEM = slice(s.CEM, s.CEM + 1)
        self._latent = s.latent
        self._params = s.parameters
        self._alpha = None if s.d_alpha is None else slice(s.d_alpha, s.d_alpha + 1)
        self._dR = s.d_R
        self._time_scale = self._alpha if arch.time_scaled else None
        layers: list[nn.Module] = []
        for i, (n_out, n_in) in enumerate(arch.layer_shapes()):
            lin = nn.Linear(n_in, n_out)
            last = i == len(arch.hidden)
            with torch.no_grad():
                if last:
                    lin.weight.normal_(0.0, arch.init_scale, generator=generator)
                else:
                    bound = (6.0 / (n_in + n_out)) ** 0.5  # Glorot uniform
                    lin.weight.uniform_(-bound, bound, generator=generator)
                lin.bias.zero_()
            layers.append(lin)
            if not last:
                layers.append(nn.Tanh())
        self.mlp = nn.Sequential(*layers)
        self.log_R: nn.Parameter | None = None
        if arch.dose_structure:
            self.log_R = nn.Parameter(torch.log(torch.tensor([0.25, 0.5])))
        self.bypass: nn.Linear | None = None
        if arch.linear_bypass:
            self.bypass = nn.Linear(arch.n_features, arch.n_outputs, bias=False)
            nn.init.zeros_(self.bypass.weight)

    @property
    def n_state(self) -> int:
        """Dimension of the public state."""
        return self.arch.n_state

    def features(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Normalised MLP input ``(B, n_features)`` from ``x (B, n)``, ``u (B,)``."""
        nm = self.norm
        cols = [(x[:, self._T] - nm.T_mean_C) / nm.T_std_C]
        if self.arch.dose_input:
            cols.append((torch.log(x[:, self._CEM] + nm.cem_eps_min) - nm.logc_mean) / nm.logc_std)
        if self.arch.n_latent:
            cols.append(x[:, self._latent])
        if self._alpha is not None:
            cols.append(x[:, self._alpha] / self.arch.parameter_scale)
        cols.append(((u - nm.u_mean_C) / nm.u_std_C).unsqueeze(1))
        return torch.cat(cols, dim=1)

    def step_with_rate(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step; also returns the unit-scale log dose rate ``(B,)``.

        The unit scale is ``(log(rate_min_per_min) - lograte_mean) / lograte_std``.
        """
        nm = self.norm
        a = self.features(x, u)
        o = self.mlp(a) if self.bypass is None else self.mlp(a) + self.bypass(a)
        T = x[:, self._T]
        dT = nm.dT_scale_C * o[:, :1]
        dz = nm.z_scale * o[:, 1:-1]
        if self._time_scale is not None:
            sa = 1.0 + x[:, self._time_scale]
            dT, dz = sa * dT, sa * dz
        T_next = T + dT
        lograte = nm.lograte_std * o[:, -1:]
        if self.log_R is not None:
            Tm = 0.5 * (T + T_next)
            log_R_high = self.log_R[1]
            if self._dR is not None:
                log_R_high = log_R_high + torch.log1p(x[:, self._dR : self._dR + 1])
            log_R = torch.where(Tm >= self.arch.dose_breakpoint_C, log_R_high, self.log_R[0])
            lograte = lograte + (self.arch.dose_breakpoint_C - Tm) * log_R
        else:
            lograte = lograte + nm.lograte_mean
        c_next = x[:, self._CEM] + (self.dt_s / 60.0) * torch.exp(lograte)
        parts = [T_next, c_next]  # in state order: physical, latent, parameters
        if self.arch.n_latent:
            parts.append(x[:, self._latent] + dz)
        if self.arch.parameters:
            parts.append(x[:, self._params])
        unit = (lograte[:, 0] - nm.lograte_mean) / nm.lograte_std
        return torch.cat(parts, dim=1), unit

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x_next (B, n)`` from ``x (B, n)`` and ``u (B,)`` in physical units."""
        return self.step_with_rate(x, u)[0]

    def rollout(self, x0: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Simulate from ``x0 (B, n)`` under ``u (B, K)``.

        Returns
        -------
        states
            ``(B, K+1, n)``, ``states[:, 0] = x0``.
        lograte
            ``(B, K)`` unit-scale log dose-rate outputs.
        """
        xs = [x0]
        rs = []
        x = x0
        for k in range(u.shape[1]):
            x, r = self.step_with_rate(x, u[:, k])
            xs.append(x)
            rs.append(r)
        return torch.stack(xs, dim=1), torch.stack(rs, dim=1)

    def rest_state(self, batch: int, T_C: float = BRAIN.T_blood_C) -> torch.Tensor:
        """``(batch, n)`` initial state at rest: ``T_C``, zero dose, zero latents and
        parameters (the nominal model)."""
        x0 = torch.zeros(batch, self.n_state, dtype=self.mlp[0].weight.dtype)
        x0[:, self._T] = T_C
        return x0
