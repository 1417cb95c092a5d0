"""``NSSDynamics``: the learned model as a float64 numpy ``Dynamics`` (no torch).

Performance notes (the estimators call ``f``/``jacobian``/``process_noise`` every
step, for one state or for thousands of particles):

- At load time the normalisation is folded into the first layer, the linear
  bypass is stacked beside it (one product gives both), the output scaling is
  folded into the last layer and its rows are permuted into state order
  ``[T, log dose rate, z...]``; every bias is one more weight row acting on a
  constant 1 kept at the end of each activation buffer. The results equal the
  plain layer-by-layer equations to rounding (about 1e-15 relative).
- One state (``x (n,)``, scalar or ``(1,)`` input) runs in one compiled call
  (:mod:`nss.kernels`, numba) on the same folded matrices.
- Batches run in blocks of :data:`BLOCK` states on preallocated per-thread
  buffers (no large temporaries): the forward pass as numpy/BLAS products and
  vectorised ``tanh``; the Jacobian (reverse-mode chain rule from the few
  outputs, as BLAS products over ``(states * n, width)``) in one compiled call
  per block (:func:`nss.kernels.jacobian_block`).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nss import kernels
from nss.architecture import NSSArchitecture
from nss.noise import ProcessNoise
from nss.normalization import Normalizer
from plant.errors import DataError

__all__ = ["BLOCK", "NSSDynamics"]

FloatArray = NDArray[np.float64]
_F64 = np.dtype(np.float64)
_SHAPE_1 = (1,)

#: States per block of the batched kernels (keeps every buffer in cache-sized pieces).
BLOCK = 512


#: Batches at least this large are remembered for the next process_noise call.
_MEMO_MIN = 256


class _BatchScratch:
    """Block buffers for the batched path (one set per thread)."""

    def __init__(self, dyn: NSSDynamics, B: int) -> None:
        n, widths = dyn.dim, dyn._hidden
        wl = widths[-1]
        self.z = np.zeros((B, wl + n + 2))
        self.z[:, wl] = 1.0
        self.p = [np.empty((B, w)) for w in widths]
        self.h_aug = [np.ones((B, w + 1)) for w in widths[:-1]]
        self.lr = np.empty(B)
        self.a_half = np.empty(B)


#: Largest ``m * n * k`` of one BLAS product: OpenBLAS runs bigger ones multi-threaded,
#: which on a busy machine costs up to 50x; stacked products this size stay single-threaded.
_MNK_MAX = 1 << 18


def _mm(A: FloatArray, W: FloatArray, out: FloatArray) -> None:
    """``out = A @ W`` for 2-D ``A (r, k)``, as stacked products of bounded size."""
    r, k = A.shape
    rows = max(1, _MNK_MAX // (k * W.shape[1]))
    full = r - r % rows
    if full > rows:
        np.matmul(A[:full].reshape(-1, rows, k), W, out=out[:full].reshape(-1, rows, W.shape[1]))
        if full < r:
            np.matmul(A[full:], W, out=out[full:])
    else:
        np.matmul(A, W, out=out)


class NSSDynamics:
    """The NSS map ``x[k+1] = f(x[k], u[k])`` in float64 numpy.

    Satisfies the estimators' ``Dynamics`` protocol structurally: ``state_names``
    (``("T_C", "CEM_min", "z1", ...)``: the physical states first, then the
    dimensionless latent states, zero at rest), ``dt_s``, ``dim``, ``f``,
    ``jacobian`` (analytic) and ``process_noise``. The equations are those of
    :class:`nss.model.NSSNet`; every method is vectorised over leading axes.

    The returned ``F`` and ``G`` of one call are views of one fresh
    ``(..., n, n + 1)`` array (``F`` is not C-contiguous). Instances are safe to
    share between threads (scratch buffers are per thread).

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
        self._W: list[FloatArray] = []
        self._b: list[FloatArray] = []
        for (W, b), shape in zip(layers, shapes, strict=True):
            W = np.array(W, dtype=np.float64)
            b = np.array(b, dtype=np.float64)
            if W.shape != shape or b.shape != (shape[0],):
                raise DataError(f"layer shape {W.shape}/{b.shape} does not match {shape}")
            self._W.append(W)
            self._b.append(b)
        self._L: FloatArray | None = None
        if arch.linear_bypass:
            if bypass is None:
                raise DataError("architecture has a linear bypass but no bypass weight was given")
            L = np.array(bypass, dtype=np.float64)
            if L.shape != (arch.n_outputs, arch.n_features):
                raise DataError(f"bypass shape {L.shape} does not match the architecture")
            self._L = L
        self._log_R: FloatArray | None = None
        if arch.dose_structure:
            if log_R is None:
                raise DataError("architecture has a structured dose but no log_R was given")
            self._log_R = np.array(log_R, dtype=np.float64).reshape(2)
        self._dt_min = self.dt_s / 60.0
        self._fold()
        self._local = threading.local()

    # -- load-time folding -----------------------------------------------------
    def _fold(self) -> None:
        """Fused, pre-transposed, contiguous float64 weights (see the module notes)."""
        arch, nm = self.arch, self.norm
        n, m, nf, no = arch.n_state, arch.n_latent, arch.n_features, arch.n_outputs
        self._hidden = tuple(arch.hidden)
        wl = self._hidden[-1]
        # Features a = y @ M with y = [1, T, CEM or log(CEM + eps), z, u].
        M = np.zeros((n + 2, nf))
        M[0, 0], M[1, 0] = -nm.T_mean_C / nm.T_std_C, 1.0 / nm.T_std_C
        if arch.dose_input:
            M[0, 1], M[2, 1] = -nm.logc_mean / nm.logc_std, 1.0 / nm.logc_std
        j = 1 + int(arch.dose_input)
        M[3 : 3 + m, j : j + m] = np.eye(m)
        M[0, nf - 1], M[n + 1, nf - 1] = -nm.u_mean_C / nm.u_std_C, 1.0 / nm.u_std_C
        # Outputs in state order [dT, log rate, dz...], scaled to physical units.
        perm = np.array([0, no - 1, *range(1, 1 + m)])
        scale = np.array([nm.dT_scale_C, *([nm.z_scale] * m), nm.lograte_std])[perm]
        shift = np.zeros(n)
        if self._log_R is None:
            shift[1] = nm.lograte_mean
        #: ``(n + 2, h1)``: the first layer on ``y``.
        A1 = M @ self._W[0].T
        A1[0] += self._b[0]
        self._A1 = np.ascontiguousarray(A1)
        #: Hidden-to-hidden layers ``(in + 1, out)``, bias as the last row.
        self._Wa = [
            np.ascontiguousarray(np.vstack([W.T, b]))
            for W, b in zip(self._W[1:-1], self._b[1:-1], strict=True)
        ]
        #: Output layer on ``[h_last, 1, x, u]`` -> ``[T_next, log rate, CEM-free, z_next]``:
        #: scaled MLP output, bypass, residual identity (the dose row is finished later).
        byp = np.zeros((n + 2, n)) if self._L is None else (M @ self._L.T)[:, perm] * scale
        Wl, bl = self._W[-1], self._b[-1]
        out = np.zeros((wl + n + 2, n))
        out[:wl] = Wl.T[:, perm] * scale
        out[wl] = bl[perm] * scale + shift + byp[0]
        out[wl + 1 :] = byp[1:]
        out[wl + 1, 0] += 1.0
        for i in range(m):
            out[wl + 3 + i, 2 + i] += 1.0
        self._Wlast = np.ascontiguousarray(out)
        # Reverse-mode Jacobian from the n outputs.
        self._Wout = np.ascontiguousarray(out[:wl].T)  # (n, h_last)
        self._Wback = [np.ascontiguousarray(W) for W in self._W[-2:0:-1]]  # (out, in)
        self._A1Jh = np.ascontiguousarray(A1[1:].T)  # (h1, n + 1)
        self._Jdir = np.ascontiguousarray(out[wl + 1 :].T)  # (n, n + 1) direct part
        #: The same matrices packed for the compiled one-state kernels.
        mats = [self._A1, *self._Wa, self._Wlast, self._Wout, *self._Wback, self._A1Jh, self._Jdir]
        flat, layout = kernels.pack(mats)
        R = (0.0, 0.0) if self._log_R is None else (float(self._log_R[0]), float(self._log_R[1]))
        params = np.zeros(kernels.N_PARAMS)
        params[:] = (
            nm.cem_eps_min,
            arch.dose_breakpoint_C,
            R[0],
            R[1],
            float(self._log_R is not None),
            float(arch.dose_input),
            self._dt_min,
            len(self._hidden),
        )
        self._kernel_args = (flat, layout, params, int(sum(self._hidden)))
        self._bp = float(arch.dose_breakpoint_C)
        self._R = (
            (float(self._log_R[0]), float(self._log_R[1])) if self._log_R is not None else None
        )
        self._eps = float(nm.cem_eps_min)
        self._shape1 = (n,)
        self._dose_input = bool(arch.dose_input)
        # Process noise: constant diagonal, dose entry set per call (as ProcessNoise.matrix).
        q = self.noise
        self._Q0 = np.zeros((n, n))
        self._Q0[0, 0] = q.T_std_C**2
        for i in range(q.n_latent):
            self._Q0[2 + i, 2 + i] = q.latent_std**2
        self._q_rel = q.cem_rel_std
        self._q_abs2 = q.cem_abs_std_min**2

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["_local"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._local = threading.local()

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
        one = self._as_one(x, u)
        if one is not None:
            return self._one(one[0], one[1], jac=False)[0]
        X, U, lead = self._flat(x, u)
        return self._batch(X, U, jac=False)[0].reshape(*lead, self.dim)

    def jacobian(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Analytic ``F = df/dx (..., n, n)`` and ``G = df/du (..., n, 1)``."""
        _, F, G = self.f_and_jacobian(x, u)
        return F, G

    def f_and_jacobian(
        self, x: ArrayLike, u: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F`` and ``G`` in one pass (what an EKF predict needs)."""
        one = self._as_one(x, u)
        if one is not None:
            xn, J = self._one(one[0], one[1], jac=True)
            n = xn.shape[0]
            return xn, J[:, :n], J[:, n:]  # type: ignore[index]
        n = self.dim
        X, U, lead = self._flat(x, u)
        xn, J = self._batch(X, U, jac=True)
        assert J is not None
        J = J.reshape(*lead, n, n + 1)
        return xn.reshape(*lead, n), J[..., :n], J[..., n:]

    def process_noise(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """Process-noise covariance ``Q (..., n, n)`` (see :class:`nss.noise.ProcessNoise`)."""
        one = self._as_one(x, u)
        if one is not None:
            xv = one[0]
            last = getattr(self._local, "one_last", None)
            if last is not None and last[1] == one[1] and last[0] == xv.tobytes():
                d = last[2]
            else:
                d = float(self._one(xv, one[1], jac=False)[0][1]) - float(xv[1])
            Q = self._Q0.copy()
            r = self._q_rel * d
            Q[1, 1] = r * r + self._q_abs2
            return Q
        X, U, lead = self._flat(x, u)
        last = getattr(self._local, "last_batch", None)
        if (
            last is not None
            and last[0].shape == X.shape
            and np.array_equal(last[0], X)
            and np.array_equal(last[1], U)
        ):
            xn = last[2]  # a particle filter asks for Q right after f at the same states
        else:
            xn = self._batch(X, U, jac=False)[0]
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

    # -- argument handling -------------------------------------------------------
    def _as_one(self, x: Any, u: Any) -> tuple[FloatArray, float] | None:
        """``(x (n,) float64, u)`` when the call is for one state and one input, else None."""
        if type(x) is not np.ndarray or x.shape != self._shape1 or x.dtype != _F64:
            return None
        tu = type(u)
        if tu is np.ndarray:
            if u.shape == _SHAPE_1 or u.shape == ():
                return x, float(u.reshape(()))
            return None
        if tu is float or tu is int or tu is np.float64:
            return x, float(u)
        return None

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

    # -- kernels -------------------------------------------------------------------
    def _one(self, x: FloatArray, u: float, jac: bool) -> tuple[FloatArray, FloatArray | None]:
        """One state: ``x_next (n,)`` and, with ``jac``, ``[F | G] (n, n + 1)`` (compiled)."""
        k = self._kernel_args
        if jac:
            xn, J = kernels.fj_one(x, u, *k)
        else:
            xn, J = kernels.f_one(x, u, *k), None
        # An EKF asks for Q(x, u) right after f at the same state: remember the dose step.
        self._local.one_last = (x.tobytes(), u, float(xn[1]) - float(x[1]))
        return xn, J

    def _batch(
        self, X: FloatArray, U: FloatArray, jac: bool
    ) -> tuple[FloatArray, FloatArray | None]:
        """``x_next (N, n)`` and, with ``jac``, ``[F | G] (N, n, n + 1)``, in blocks."""
        N, n = X.shape
        xn = np.empty((N, n))
        J = np.empty((N, n, n + 1)) if jac else None
        try:
            s = self._local.batch
        except AttributeError:
            s = self._local.batch = _BatchScratch(self, BLOCK)
        for i in range(0, N, BLOCK):
            j = min(i + BLOCK, N)
            self._block(X[i:j], U[i:j], xn[i:j], None if J is None else J[i:j], s)
        if N >= _MEMO_MIN:
            # Remember this pass (copies: callers own the arrays) for process_noise.
            self._local.last_batch = (X.copy(), U.copy(), xn.copy())
        return xn, J

    def _block(
        self,
        X: FloatArray,
        U: FloatArray,
        xn: FloatArray,
        J: FloatArray | None,
        s: _BatchScratch,
    ) -> None:
        B, n = X.shape
        tanh = np.tanh
        wl = self._hidden[-1]
        z = s.z[:B]
        z[:, wl + 1 : wl + 1 + n] = X
        z[:, -1] = U
        if self._dose_input:
            np.add(X[:, 1], self._eps, out=z[:, wl + 2])
            np.log(z[:, wl + 2], out=z[:, wl + 2])
        else:
            z[:, wl + 2] = 0.0
        p = [a[:B] for a in s.p]
        hs = [a[:B, :-1] for a in s.h_aug] + [z[:, :wl]]
        ha = [a[:B] for a in s.h_aug]
        _mm(z[:, wl:], self._A1, p[0])
        tanh(p[0], out=hs[0])
        for k, W in enumerate(self._Wa):
            _mm(ha[k], W, p[k + 1])
            tanh(p[k + 1], out=hs[k + 1])
        _mm(z, self._Wlast, xn)
        T = X[:, 0]
        lr = s.lr[:B]
        lr[:] = xn[:, 1]
        a: FloatArray | None = None
        if self._R is not None:
            Tm = 0.5 * (T + xn[:, 0])
            logR = np.where(Tm >= self._bp, self._R[1], self._R[0])
            lr += (self._bp - Tm) * logR
            a = -0.5 * logR
        inc = np.exp(lr, out=lr)
        inc *= self._dt_min
        np.add(X[:, 1], inc, out=xn[:, 1])
        if J is None:
            return
        half = s.a_half[:B]
        if a is None:
            half[:] = 0.0
        else:
            half[:] = a
        w, layout, params, _ = self._kernel_args
        kernels.jacobian_block(tuple(hs), w, layout, params, X, inc, half, J)
