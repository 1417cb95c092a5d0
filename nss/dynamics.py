"""``NSSDynamics``: the learned model as a float64 numpy ``Dynamics`` (no torch)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nss.architecture import NSSArchitecture
from nss.noise import ProcessNoise
from nss.normalization import Normalizer
from plant.errors import DataError

__all__ = ["NSSDynamics"]

FloatArray = NDArray[np.float64]


class NSSDynamics:
    """The NSS map ``x[k+1] = f(x[k], u[k])`` in float64 numpy.

    Satisfies the estimators' ``Dynamics`` protocol structurally: ``state_names``
    (``("T_C", "CEM_min", "z1", ...)``: the physical states first, then the
    dimensionless latent states, zero at rest), ``dt_s``, ``dim``, ``f``,
    ``jacobian`` (analytic) and ``process_noise``. The equations are those of
    :class:`nss.model.NSSNet`; every method is vectorised over leading axes.

    Parameters
    ----------
    arch, norm
        Architecture and normaliser of the trained net.
    layers
        ``[(W (out, in), b (out,)), ...]`` of the MLP, input to output.
    bypass
        ``(n_outputs, n_features)`` linear-bypass weight, or ``None``.
    log_R
        ``(2,)`` learned ``log R`` below and above the breakpoint, or ``None``.
    dt_s
        Step [s].
    noise
        Process-noise model.
    """

    def __init__(
        self,
        arch: NSSArchitecture,
        norm: Normalizer,
        layers: Sequence[tuple[ArrayLike, ArrayLike]],
        bypass: ArrayLike | None,
        log_R: ArrayLike | None,
        dt_s: float,
        noise: ProcessNoise,
    ) -> None:
        shapes = arch.layer_shapes()
        if len(layers) != len(shapes):
            raise DataError(f"expected {len(shapes)} layers, got {len(layers)}")
        self.arch = arch
        self.norm = norm
        self.noise = noise
        self.dt_s = float(dt_s)
        self.state_names: tuple[str, ...] = arch.state_names
        self._WT: list[FloatArray] = []  # transposed (in, out), C-contiguous
        self._W: list[FloatArray] = []
        self._b: list[FloatArray] = []
        for (W, b), shape in zip(layers, shapes, strict=True):
            W = np.array(W, dtype=np.float64)
            b = np.array(b, dtype=np.float64)
            if W.shape != shape or b.shape != (shape[0],):
                raise DataError(f"layer shape {W.shape}/{b.shape} does not match {shape}")
            self._W.append(W)
            self._WT.append(np.ascontiguousarray(W.T))
            self._b.append(b)
        self._LT: FloatArray | None = None
        self._L: FloatArray | None = None
        if arch.linear_bypass:
            if bypass is None:
                raise DataError("architecture has a linear bypass but no bypass weight was given")
            L = np.array(bypass, dtype=np.float64)
            if L.shape != (arch.n_outputs, arch.n_features):
                raise DataError(f"bypass shape {L.shape} does not match the architecture")
            self._L, self._LT = L, np.ascontiguousarray(L.T)
        self._log_R: FloatArray | None = None
        if arch.dose_structure:
            if log_R is None:
                raise DataError("architecture has a structured dose but no log_R was given")
            self._log_R = np.array(log_R, dtype=np.float64).reshape(2)
        m = arch.n_latent
        self._i_c = 1 if arch.dose_input else -1
        self._i_z = slice(1 + int(arch.dose_input), 1 + int(arch.dose_input) + m)
        self._dt_min = self.dt_s / 60.0

    # -- protocol -----------------------------------------------------------------
    @property
    def dim(self) -> int:
        """State dimension ``n = 2 + n_latent``."""
        return self.arch.n_state

    def rest_state(self, T_C: float = 37.0) -> FloatArray:
        """State ``(n,)`` at rest: ``T_C``, zero dose, zero latent states."""
        x = np.zeros(self.dim)
        x[0] = T_C
        return x

    def f(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """Next state ``(..., n)`` from ``x (..., n)`` and ``u`` (``(...)`` or ``(..., 1)``) [C]."""
        X, U, lead = self._flat(x, u)
        return self._forward(X, U, jac=False)[0].reshape(*lead, self.dim)

    def jacobian(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Analytic ``F = df/dx (..., n, n)`` and ``G = df/du (..., n, 1)``."""
        X, U, lead = self._flat(x, u)
        _, F, G = self._forward(X, U, jac=True)
        n = self.dim
        return F.reshape(*lead, n, n), G.reshape(*lead, n, 1)

    def f_and_jacobian(
        self, x: ArrayLike, u: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F`` and ``G`` in one pass (what an EKF predict needs)."""
        X, U, lead = self._flat(x, u)
        xn, F, G = self._forward(X, U, jac=True)
        n = self.dim
        return xn.reshape(*lead, n), F.reshape(*lead, n, n), G.reshape(*lead, n, 1)

    def process_noise(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """Process-noise covariance ``Q (..., n, n)`` (see :class:`nss.noise.ProcessNoise`)."""
        X, U, lead = self._flat(x, u)
        xn = self._forward(X, U, jac=False)[0]
        n = self.dim
        return self.noise.matrix(xn[:, 1] - X[:, 1]).reshape(*lead, n, n)

    def rollout(self, x0: ArrayLike, u_C: ArrayLike) -> FloatArray:
        """States ``(..., K+1, n)`` from ``x0 (..., n)`` under ``u_C (..., K)``."""
        x = np.asarray(x0, dtype=np.float64)
        u = np.asarray(u_C, dtype=np.float64)
        lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        out = np.empty((*lead, u.shape[-1] + 1, self.dim))
        out[..., 0, :] = x
        for k in range(u.shape[-1]):
            out[..., k + 1, :] = self.f(out[..., k, :], u[..., k])
        return out

    # -- internals ---------------------------------------------------------------
    def _flat(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, tuple[int, ...]]:
        X = np.asarray(x, dtype=np.float64)
        U = np.asarray(u, dtype=np.float64)
        n = self.dim
        if X.shape[-1:] != (n,):
            raise ValueError(f"x must have shape (..., {n}), got {X.shape}")
        if U.ndim and U.shape[-1] == 1 and U.shape[:-1] == X.shape[:-1]:
            U = U[..., 0]
        lead = X.shape[:-1]
        if U.shape != lead:
            lead = np.broadcast_shapes(lead, U.shape)
            X = np.broadcast_to(X, (*lead, n))
            U = np.broadcast_to(U, lead)
        return X.reshape(-1, n), U.reshape(-1), lead

    def _forward(
        self, X: FloatArray, U: FloatArray, jac: bool
    ) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
        nm, arch = self.norm, self.arch
        N, n = X.shape
        m = arch.n_latent
        a = np.empty((N, arch.n_features))
        a[:, 0] = (X[:, 0] - nm.T_mean_C) * (1.0 / nm.T_std_C)
        if arch.dose_input:
            a[:, 1] = (np.log(X[:, 1] + nm.cem_eps_min) - nm.logc_mean) * (1.0 / nm.logc_std)
        a[:, self._i_z] = X[:, 2:]
        a[:, -1] = (U - nm.u_mean_C) * (1.0 / nm.u_std_C)
        hs = []
        h = a
        for WT, b in zip(self._WT[:-1], self._b[:-1], strict=True):
            h = np.tanh(h @ WT + b)
            hs.append(h)
        o = h @ self._WT[-1] + self._b[-1]
        if self._LT is not None:
            o += a @ self._LT
        xn = np.empty((N, n))
        xn[:, 0] = X[:, 0] + nm.dT_scale_C * o[:, 0]
        lograte = nm.lograte_std * o[:, -1]
        if self._log_R is not None:
            Tm = 0.5 * (X[:, 0] + xn[:, 0])
            log_R = np.where(Tm >= arch.dose_breakpoint_C, self._log_R[1], self._log_R[0])
            lograte += (arch.dose_breakpoint_C - Tm) * log_R
        else:
            lograte += nm.lograte_mean
        inc = self._dt_min * np.exp(lograte)
        xn[:, 1] = X[:, 1] + inc
        if m:
            xn[:, 2:] = X[:, 2:] + nm.z_scale * o[:, 1:-1]
        if not jac:
            return xn, None, None
        # d o / d a, from the output side (few outputs): (N, out, n_features).
        D = np.broadcast_to(self._W[-1], (N, *self._W[-1].shape))
        for W, h in zip(self._W[-2::-1], hs[::-1], strict=True):
            D = (D * (1.0 - h * h)[:, None, :]) @ W
        if self._L is not None:
            D = D + self._L
        # Chain through the features: columns for T, CEM, z and u.
        Jx = np.zeros((N, arch.n_outputs, n))
        Jx[:, :, 0] = D[:, :, 0] * (1.0 / nm.T_std_C)
        if arch.dose_input:
            Jx[:, :, 1] = D[:, :, 1] / ((X[:, 1, None] + nm.cem_eps_min) * nm.logc_std)
        Jx[:, :, 2:] = D[:, :, self._i_z]
        Ju = D[:, :, -1] * (1.0 / nm.u_std_C)
        F = np.zeros((N, n, n))
        G = np.zeros((N, n))
        F[:, 0, :] = nm.dT_scale_C * Jx[:, 0, :]
        F[:, 0, 0] += 1.0
        G[:, 0] = nm.dT_scale_C * Ju[:, 0]
        dlr_x = nm.lograte_std * Jx[:, -1, :]
        dlr_u = nm.lograte_std * Ju[:, -1]
        if self._log_R is not None:
            dTm_x = 0.5 * F[:, 0, :]
            dTm_x[:, 0] += 0.5
            dlr_x = dlr_x - log_R[:, None] * dTm_x
            dlr_u = dlr_u - log_R * (0.5 * G[:, 0])
        F[:, 1, :] = inc[:, None] * dlr_x
        F[:, 1, 1] += 1.0
        G[:, 1] = inc * dlr_u
        if m:
            F[:, 2:, :] = nm.z_scale * Jx[:, 1:-1, :]
            F[:, 2:, 2:] += np.eye(m)
            G[:, 2:] = nm.z_scale * Ju[:, 1:-1]
        return xn, F, G
