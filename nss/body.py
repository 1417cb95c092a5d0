"""``BodyOffset``: a learned model of a body at 37 C, for a body at 37 + delta C.

The learned models are trained from rest at the blood temperature. A body whose
temperature is ``37 + delta`` C is, by the linearity of the Pennes equation (the
blood term relaxes towards the body's own temperature), exactly the nominal body
driven by the input ``u - delta`` with every temperature shifted by ``delta``.
Only the dose is not linear: it is the Sapareto-Dewey law at the true temperature.

So ``delta`` becomes the state ``body_offset_C``, constant up to a small random
walk, and the model runs on the shifted temperature and input; the dose rate is
moved from the shifted mid-step temperature to the true one with the model's own
``log R``. Every estimator then estimates the body's temperature jointly with the
rest, with no estimator-specific code. The learned residual of the dose rate (the
MLP's output) is the nominal one; the rest is exact.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from nss.kernels import fj_one, forward_into
from nss.layout import PARAMETERS, PHYSICAL
from plant.errors import ConfigError

__all__ = ["BODY_OFFSET", "BodyOffset", "DoseLaw"]

FloatArray = NDArray[np.float64]


#: Name of the body temperature's offset from the model's rest temperature (C).
BODY_OFFSET = "body_offset_C"


@dataclass(frozen=True, slots=True)
class DoseLaw:
    """The Sapareto-Dewey law a learned model applies to its mid-step temperature.

    ``log rate = residual + (breakpoint_C - Tm) log R(Tm)``, ``log R = log_R_low``
    below ``breakpoint_C`` and ``log_R_high + log(1 + d_R)`` at or above it.

    Parameters
    ----------
    log_R_low, log_R_high
        The learned ``log R`` below and above the breakpoint.
    breakpoint_C
        Breakpoint temperature (C).
    """

    log_R_low: float
    log_R_high: float
    breakpoint_C: float

    def log_R(self, Tm_C: FloatArray, d_R: FloatArray | float = 0.0) -> FloatArray:
        """``log R`` at the mid-step temperature ``Tm_C`` under the dose-model error ``d_R``."""
        return np.where(Tm_C >= self.breakpoint_C, self.log_R_high + np.log1p(d_R), self.log_R_low)

    def exponent(self, Tm_C: FloatArray, d_R: FloatArray | float = 0.0) -> FloatArray:
        """``(breakpoint_C - Tm) log R(Tm)``: the temperature's part of the log dose rate."""
        return (self.breakpoint_C - Tm_C) * self.log_R(Tm_C, d_R)


def _with_parameter(base: Any, name: str) -> dict[str, tuple[str, ...]]:
    """``base``'s state groups (plain data) with ``name`` appended to its last group,
    ``parameters`` (created when the model has none)."""
    groups = getattr(base, "state_groups", None)
    if groups is None:
        groups = {PHYSICAL: tuple(base.state_names)}
    out = {g: tuple(n) for g, n in dict(groups).items()}
    if PARAMETERS in out and list(out)[-1] != PARAMETERS:
        raise ConfigError("the parameters group is not last: the offset would not be in it")
    out[PARAMETERS] = (*out.get(PARAMETERS, ()), name)
    return out


class BodyOffset:
    """``base`` (a learned model of a body at rest at its nominal temperature) with the
    state ``body_offset_C`` appended: the body's temperature offset ``delta`` (C).

    With ``x = [x_base, delta]`` and ``x'`` equal to ``x_base`` but for its
    temperature, ``T - delta``::

        y' = f_base(x', u - delta)
        T_next   = y'_T + delta
        CEM_next = CEM + (y'_CEM - CEM) exp(g)
        g = (bp - Tm) log R(Tm) - (bp - Tm') log R(Tm'),  Tm = Tm' + delta
        other states as in y'; delta unchanged

    where ``Tm' = (T' + y'_T) / 2`` is the base model's mid-step temperature.
    ``Q = blockdiag(Q_base(x', u - delta), walk_std^2)``. Vectorised over leading
    axes; Jacobians analytic (the chain rule through the base's).

    Parameters
    ----------
    base
        The model (``f``, ``jacobian`` or ``f_and_jacobian``, ``process_noise``,
        ``state_groups``/``state_names`` with ``T_C`` and ``CEM_min``).
    dose
        The dose law the base applies (``NSSDynamics.dose_law``).
    walk_std
        Standard deviation of the offset's random walk per step (C, >= 0).
    """

    def __init__(self, base: Any, dose: DoseLaw, walk_std: float = 0.0) -> None:
        walk = float(walk_std)
        if not np.isfinite(walk) or walk < 0:
            raise ConfigError(f"walk_std must be finite and >= 0, got {walk_std!r}")
        names = tuple(base.state_names)
        if BODY_OFFSET in names:
            raise ConfigError(f"the model already has the state {BODY_OFFSET!r}")
        self.state_groups = _with_parameter(base, BODY_OFFSET)
        self.state_names = (*names, BODY_OFFSET)
        self.dt_s = getattr(base, "dt_s", None)
        self.walk_std = walk
        self.dose = dose
        self._base = base
        self._n = int(base.dim)
        self._iT = names.index("T_C")
        self._iC = names.index("CEM_min")
        self._idR_or_minus1 = names.index("d_R") if "d_R" in names else -1
        # (iT, iC, i_dR or -1, log R low, log R high, breakpoint, walk variance): one
        # argument, because each argument of a compiled call costs (measured ~0.3 us).
        indices = [self._iT, self._iC, self._idR_or_minus1]
        law = [dose.log_R_low, dose.log_R_high, dose.breakpoint_C]
        self._params = np.array([*indices, *law, walk**2])

    @property
    def base(self) -> Any:
        """The model of the nominal body."""
        return self._base

    @property
    def dim(self) -> int:
        """State dimension: the base's plus one."""
        return self._n + 1

    # -- protocol -----------------------------------------------------------------
    def f(self, x: FloatArray, u: Any) -> FloatArray:
        """Next state (batches too)."""
        x = np.asarray(x, dtype=float)
        xs, us = self._shifted(x, u)
        n = self._n
        y = np.asarray(self._base.f(xs, us), dtype=float)
        return _assemble(x.reshape(-1, n + 1), y.reshape(-1, n), self._params)[0].reshape(x.shape)

    def f_and_jacobian(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F = df/dx (..., n, n)`` and ``G = df/du (..., n, 1)`` in one pass."""
        x = np.asarray(x, dtype=float)
        one = self._one_step(x, u)
        if one is not None:
            X, F, G, _ = one
            return X[1], F[0], G[0, :, None]
        xs, us = self._shifted(x, u)
        out, F, G, _ = self._linear(x, self._base_packed(xs, us, with_Q=False), with_Q=False)
        return out, F, G

    def jacobian(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray]:
        """``F`` and ``G`` (see :meth:`f_and_jacobian`)."""
        _, F, G = self.f_and_jacobian(x, u)
        return F, G

    def linearize(self, x: FloatArray, u: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F`` and ``Q`` in one pass (see ``Dynamics.linearize``)."""
        x = np.asarray(x, dtype=float)
        one = self._one_step(x, u)
        if one is not None:
            X, F, _, Q = one
            return X[1], F[0], Q[0]
        xs, us = self._shifted(x, u)
        out, F, _, Q = self._linear(x, self._base_packed(xs, us, with_Q=True), with_Q=True)
        assert Q is not None
        return out, F, Q

    def linearized_rollout(
        self, x0: FloatArray, u: Any
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The mean's path from ``x0 (n + 1,)`` under ``u (K,)`` and the model linearised
        along it: ``X (K + 1, n + 1)``, ``F``, ``G (K, n + 1, 1)``, ``Q`` (see
        :func:`estimators.interfaces.linearized_rollout`); one compiled call over a
        learned base (``NSSDynamics``), else step by step."""
        path_args = getattr(self._base, "path_args", None)
        if path_args is None:
            return _by_steps(self, x0, u)
        x = np.array(x0, dtype=np.float64)
        if x.shape != (self._n + 1,):
            raise ValueError(f"x0 must have shape ({self._n + 1},), got {x.shape}")
        _, U = path_args(x[: self._n], u)
        X, F, G, Q = _rollout(x, U, *self._base.kernel_args, self._params)
        return X, F, G[:, :, None], Q

    def rollout(self, x0: FloatArray, u: Any) -> FloatArray:
        """The mean's path from ``x0 (n + 1,)`` under ``u (K,)``: ``X (K + 1, n + 1)``
        (the values of :meth:`linearized_rollout`; one compiled call over a learned
        base, else step by step)."""
        path_args = getattr(self._base, "path_args", None)
        if path_args is None:
            return _by_steps(self, x0, u)[0]
        x = np.array(x0, dtype=np.float64)
        if x.shape != (self._n + 1,):
            raise ValueError(f"x0 must have shape ({self._n + 1},), got {x.shape}")
        _, U = path_args(x[: self._n], u)
        return _path(x, U, *self._base.kernel_args, self._params)  # type: ignore[no-any-return]

    def process_noise(self, x: FloatArray, u: Any) -> FloatArray:
        """``blockdiag(Q_base(x', u - delta), walk_std^2)`` (batches too)."""
        xs, us = self._shifted(np.asarray(x, dtype=float), u)
        return self._noise(np.asarray(self._base.process_noise(xs, us), dtype=float))

    def process_noise_diagonal(self, x: FloatArray, u: Any) -> FloatArray | None:
        """The diagonal of :meth:`process_noise` when the base's ``Q`` is diagonal
        (its ``process_noise_diagonal``), else None: the same floats."""
        base = getattr(self._base, "process_noise_diagonal", None)
        if base is None:
            return None
        xs, us = self._shifted(np.asarray(x, dtype=float), u)
        diag_b = base(xs, us)
        if diag_b is None:
            return None
        diag_b = np.asarray(diag_b, dtype=float)
        out = np.empty((*diag_b.shape[:-1], self._n + 1))
        out[..., : self._n] = diag_b
        out[..., self._n] = self.walk_std**2
        return out

    def _one_step(self, x: FloatArray, u: Any) -> tuple[FloatArray, ...] | None:
        """One state's step as a path of one step (:func:`_rollout`, the same arithmetic
        as the shift, the base's kernel and :func:`_linear` apart, in one compiled call:
        an EKF step's linearisation); None for a batch or a base without the kernels."""
        kernel_args = getattr(self._base, "kernel_args", None)
        if x.shape != (self._n + 1,) or kernel_args is None:
            return None
        u1 = np.array(u, dtype=np.float64).reshape(1)
        # writable copies: a read-only array (an estimate's mean) is another type to numba
        x0 = np.array(x, dtype=np.float64)
        return _rollout(x0, u1, *kernel_args, self._params)  # type: ignore[no-any-return]

    # -- the shift and its chain rule (compiled: numpy's per-call cost is most of a step)
    def _shifted(self, x: FloatArray, u: Any) -> tuple[FloatArray, Any]:
        """``x'`` (the base states, the temperature less the offset) and ``u - delta``."""
        if x.ndim == 1:
            d1 = float(x[self._n])
            xs = x[: self._n].copy()
            xs[self._iT] -= d1
            u1 = u if isinstance(u, float) else float(np.asarray(u, dtype=float).reshape(()))
            return xs, u1 - d1
        d = x[..., self._n]
        xs = x[..., : self._n].copy()
        xs[..., self._iT] -= d
        u_arr = np.asarray(u, dtype=float)
        if u_arr.ndim == x.ndim and u_arr.shape[-1] == 1:
            return xs, u_arr - d[..., None]  # inputs given as (..., 1)
        return xs, u_arr - d

    def _base_packed(self, xs: FloatArray, us: Any, with_Q: bool) -> FloatArray:
        """The base's ``[f, F, G^T, Q]`` rows ``(..., 2 n + 2, n)`` (``Q`` rows zero unless
        ``with_Q``); one compiled call when the base has ``packed`` (``NSSDynamics``)."""
        packed = getattr(self._base, "packed", None)
        if packed is not None:
            return np.asarray(packed(xs, us), dtype=float)
        n = self._n
        fj = getattr(self._base, "f_and_jacobian", None)
        if fj is not None:
            y, F, G = fj(xs, us)
        else:
            y = self._base.f(xs, us)
            F, G = self._base.jacobian(xs, us)
        lead = np.shape(y)[:-1]
        P = np.zeros((*lead, 2 * n + 2, n))
        P[..., 0, :] = y
        P[..., 1 : n + 1, :] = F
        P[..., n + 1, :] = np.asarray(G, dtype=float).reshape(*lead, n)
        if with_Q:
            P[..., n + 2 :, :] = self._base.process_noise(xs, us)
        return P

    def _linear(
        self, x: FloatArray, P: FloatArray, with_Q: bool
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray | None]:
        """Next state, ``F``, ``G`` and (``with_Q``) ``Q`` from the base's packed rows, in
        one compiled pass."""
        n = self._n
        lead = x.shape[:-1]
        B = x.size // (n + 1)
        P3 = np.ascontiguousarray(P).reshape(B, 2 * n + 2, n)
        out, F, G, Q = _linear(x.reshape(B, n + 1), P3, with_Q, self._params)
        if not lead:
            return out[0], F[0], G[0, :, None], Q[0] if with_Q else None
        return (
            out.reshape(x.shape),
            F.reshape(*lead, n + 1, n + 1),
            G.reshape(*lead, n + 1, 1),
            Q.reshape(*lead, n + 1, n + 1) if with_Q else None,
        )

    def _noise(self, Qb: Any) -> FloatArray:
        n = self._n
        Qb = np.asarray(Qb, dtype=float)
        Q = _pad_noise(np.ascontiguousarray(Qb).reshape(-1, n, n), self.walk_std**2)
        return Q.reshape(*Qb.shape[:-2], n + 1, n + 1)


@numba.njit(cache=True, inline="always")
def _log_R(Tm: float, d_R: float, low: float, high: float, bp: float) -> float:
    return high + np.log1p(d_R) if Tm >= bp else low


@numba.njit(cache=True, inline="always")
def _assemble_one(x, y, out, p):  # type: ignore[no-untyped-def]  # pragma: no cover
    """``out (n + 1,)``, the next state of ``x`` from the base's ``y (n,)`` at the shifted
    state; returns the log of the dose rate's ratio (the offset's effect on it)."""
    iT, iC, idR = int(p[0]), int(p[1]), int(p[2])
    low, high, bp = p[3], p[4], p[5]
    n = y.shape[0]
    d = x[n]
    dR = x[idR] if idR >= 0 else 0.0
    Tm_s = 0.5 * (x[iT] - d + y[iT])
    Tm = Tm_s + d
    g = (bp - Tm) * _log_R(Tm, dR, low, high, bp) - (bp - Tm_s) * _log_R(Tm_s, dR, low, high, bp)
    for j in range(n):
        out[j] = y[j]
    out[iT] = y[iT] + d
    out[iC] = x[iC] + (y[iC] - x[iC]) * np.exp(g)
    out[n] = d
    return g


@numba.njit(cache=True)
def _assemble(X, Y, p):  # type: ignore[no-untyped-def]  # pragma: no cover
    B, n1 = X.shape
    out = np.empty((B, n1))
    g = np.empty(B)
    for i in range(B):
        g[i] = _assemble_one(X[i], Y[i], out[i], p)
    return out, g


@numba.njit(cache=True)
def _linear(X, P, with_Q, p):  # type: ignore[no-untyped-def]  # pragma: no cover
    """Rows of ``P``: the base's f, F (n), G^T and Q (n) at the shifted state."""
    iT, iC, idR = int(p[0]), int(p[1]), int(p[2])
    low, high, bp, walk2 = p[3], p[4], p[5], p[6]
    B, n1 = X.shape
    n = n1 - 1
    Y = P[:, 0, :]
    Fb = P[:, 1 : n + 1, :]
    Gb = P[:, n + 1, :]
    Qb = P[:, n + 2 :, :]
    out, g = _assemble(X, Y, p)
    F = np.zeros((B, n1, n1))
    G = np.zeros((B, n1))
    Q = np.zeros((B if with_Q else 0, n1, n1))
    dTm_s = np.empty(n1)
    for i in range(B):
        if with_Q:
            for r in range(n):
                for c in range(n):
                    Q[i, r, c] = Qb[i, r, c]
            Q[i, n, n] = walk2
        # dy'/dx: x' = x_base - delta e_T, u' = u - delta, so column n is -F e_T - G.
        for r in range(n):
            for c in range(n):
                F[i, r, c] = Fb[i, r, c]
            F[i, r, n] = -Fb[i, r, iT] - Gb[i, r]
            G[i, r] = Gb[i, r]
        d = X[i, n]
        dR = X[i, idR] if idR >= 0 else 0.0
        Tm_s = 0.5 * (X[i, iT] - d + Y[i, iT])
        Tm = Tm_s + d
        lam_s = _log_R(Tm_s, dR, low, high, bp)
        lam = _log_R(Tm, dR, low, high, bp)
        e = np.exp(g[i])
        dC = Y[i, iC] - X[i, iC]
        for c in range(n1):
            dTm_s[c] = 0.5 * F[i, iT, c]
        dTm_s[iT] += 0.5
        dTm_s[n] -= 0.5
        dlam = lam_s - lam
        G_C = G[i, iC]
        for c in range(n1):
            dg = dlam * dTm_s[c]
            if c == n:
                dg -= lam
            if c == idR:
                above = (bp - Tm) if Tm >= bp else 0.0
                above_s = (bp - Tm_s) if Tm_s >= bp else 0.0
                dg += (above - above_s) / (1.0 + dR)
            ddC = F[i, iC, c] - (1.0 if c == iC else 0.0)
            F[i, iC, c] = e * (ddC + dC * dg) + (1.0 if c == iC else 0.0)
        G[i, iC] = e * (G_C + dC * dlam * 0.5 * G[i, iT])
        F[i, iT, n] += 1.0
        F[i, n, n] = 1.0
    return out, F, G, Q


@numba.njit(cache=True)
def _rollout(x0, U, w, layout, params, hsize, p):  # type: ignore[no-untyped-def]  # pragma: no cover
    """The path from ``x0`` under ``U``: at each step the base's :func:`nss.kernels.fj_one`
    at the shifted state and input, then :func:`_linear` (what ``linearize`` and
    ``f_and_jacobian`` compute for one state, step after step)."""
    K, n1 = U.shape[0], x0.shape[0]
    n = n1 - 1
    iT = int(p[0])
    X = np.empty((K + 1, n1))
    F = np.empty((K, n1, n1))
    G = np.empty((K, n1))
    Q = np.empty((K, n1, n1))
    X[0] = x0
    xs = np.empty(n)
    for k in range(K):
        x = X[k : k + 1]
        d = x[0, n]
        for j in range(n):
            xs[j] = x[0, j]
        xs[iT] -= d
        packed = fj_one(xs, U[k] - d, w, layout, params, hsize)
        out, Fk, Gk, Qk = _linear(x, packed.reshape(1, 2 * n + 2, n), True, p)
        X[k + 1] = out[0]
        F[k] = Fk[0]
        G[k] = Gk[0]
        Q[k] = Qk[0]
    return X, F, G, Q


@numba.njit(cache=True)
def _path(x0, U, w, layout, params, hsize, p):  # type: ignore[no-untyped-def]  # pragma: no cover
    """The states of :func:`_rollout`'s path alone: the base's next state at each shifted
    state and input (:func:`nss.kernels.forward_into`), then :func:`_assemble_one`."""
    K, n1 = U.shape[0], x0.shape[0]
    n = n1 - 1
    iT = int(p[0])
    X = np.empty((K + 1, n1))
    X[0] = x0
    xs = np.empty(n)
    y = np.empty(n)
    hbuf = np.empty(hsize + n)
    for k in range(K):
        d = X[k, n]
        for j in range(n):
            xs[j] = X[k, j]
        xs[iT] -= d
        forward_into(xs, U[k] - d, w, layout, params, hbuf, y)
        _assemble_one(X[k], y, X[k + 1], p)
    return X


def _by_steps(dyn: Any, x0: FloatArray, u: Any) -> tuple[FloatArray, ...]:
    """The path one step at a time (a base without the compiled path)."""
    x = np.array(x0, dtype=np.float64)
    U = np.asarray(u, dtype=np.float64).reshape(-1)
    X = np.empty((U.size + 1, x.size))
    X[0] = x
    F = np.empty((U.size, x.size, x.size))
    G = np.empty((U.size, x.size, 1))
    Q = np.empty((U.size, x.size, x.size))
    for k in range(U.size):
        X[k + 1], F[k], G[k] = dyn.f_and_jacobian(X[k], U[k : k + 1])
        Q[k] = dyn.process_noise(X[k], U[k : k + 1])
    return X, F, G, Q


@numba.njit(cache=True)
def _pad_noise(Qb, walk2):  # type: ignore[no-untyped-def]  # pragma: no cover
    B, n, _ = Qb.shape
    Q = np.zeros((B, n + 1, n + 1))
    Q[:, :n, :n] = Qb
    Q[:, n, n] = walk2
    return Q
