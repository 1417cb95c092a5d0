"""``NSSDynamics``: the learned model as a float64 numpy ``Dynamics`` (no torch).

Performance notes (the estimators call ``f``/``jacobian``/``process_noise`` every
step, for one state or for thousands of particles):

- At load time the normalisation is folded into the first layer, the linear
  bypass is stacked beside it (one product gives both), the output scaling is
  folded into the last layer and its rows are permuted into state order
  ``[T, log dose rate, z...]``; every bias is one more weight row acting on a
  constant 1 kept at the end of each activation buffer. The results equal the
  plain layer-by-layer equations to rounding (about 1e-15 relative).
- Everything runs in compiled kernels (:mod:`nss.kernels`, numba) on these
  matrices: one state in one call; a batch in chunks of :data:`BLOCK` states
  (BLAS products per chunk, the bias, ``tanh`` and its derivative fused in one
  pass over each), spread over :attr:`NSSDynamics.threads` threads from
  :data:`PARALLEL_MIN_STATES` states on. The Jacobian is the reverse-mode chain
  rule from the few outputs.

Parameter states (``arch.parameters``) need no kernel of their own: they are
states, so they are in the MLP input vector ``y`` of the kernels; ``d_alpha``'s
row of the first layer holds its feature's weights, ``d_R``'s is zero, and their
rows of the output layer are the identity (constant under the map). Only the
dose rate reads ``d_R`` (``log R_high + log(1 + d_R)``, in the kernels), and its
Jacobian column. With ``arch.alpha_time_scale``, the output layer's temperature and
latent rows are increments without the identity, which the kernels scale by
``1 + d_alpha`` and add to the state.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from nss import kernels
from nss.architecture import NSSArchitecture
from nss.body import DoseLaw
from nss.layout import slices
from nss.noise import ProcessNoise
from nss.normalization import Normalizer
from plant.errors import DataError
from plant.tissue import BRAIN

__all__ = ["BLOCK", "PARALLEL_MIN_STATES", "FoldedMap", "NSSDynamics", "unpack_rollout"]

FloatArray = NDArray[np.float64]
_F64 = np.dtype(np.float64)
_SHAPE_1 = (1,)

#: States per chunk of the compiled batched kernels (:data:`nss.kernels.CHUNK`).
BLOCK = kernels.CHUNK

#: Batches from this many states on run on several threads (:attr:`NSSDynamics.threads`).
PARALLEL_MIN_STATES = 8 * BLOCK

#: numba's workqueue threading layer must not be entered from two threads at once.
_PARALLEL_LOCK = threading.Lock()


#: Batches at least this large are remembered for the next process_noise call.
_MEMO_MIN = 256

#: The dose's index: the physical states lead every NSS state, whatever its latent
#: size (a global, cheaper than an attribute on the one-state paths).
_CEM = slices(0).CEM


@dataclass(frozen=True, slots=True)
class FoldedMap:
    """The map ``f`` as the kernels evaluate it (see the module notes), for other backends.

    With ``y = [1, x_0, ..., x_{n-1}, u]`` and ``y_2`` (the dose's entry) replaced by
    ``log(CEM + cem_eps_min)`` (``dose_input``) or 0::

        h = tanh(y @ A1);  h = tanh([h, 1] @ W) for W in hidden
        v = [h, 1, y_1, ..., y_{n+1}] @ W_last

    then, with ``i_ts`` (time scaled by ``1 + d_alpha``), ``v_j = x_j + (1 + d_alpha)
    v_j`` for the temperature (``j = 0``) and the latent states (``2 <= j < n_core``);
    with ``log_R``, ``v_1 += (breakpoint_C - Tm) log R(Tm)`` at ``Tm = (x_0 + v_0) / 2``
    (``log R = log_R[1] + log(1 + x[i_dR])`` at or above the breakpoint, ``log_R[0]``
    below); and the dose ``v_1 = x_1 + dt_min exp(v_1)``.

    Attributes
    ----------
    A1
        ``(n + 2, h1)``: the first layer on ``y`` (normalisation and bias folded in).
    hidden
        Hidden-to-hidden layers ``(in + 1, out)``, the bias as the last row.
    W_last
        ``(h_last + n + 2, n)``: the output layer on ``[h, 1, y_1, ..., y_{n+1}]``.
    cem_eps_min, dose_input, log_R, breakpoint_C, dt_min, i_dR, i_ts, n_core
        As above (``i_dR``, ``i_ts``: -1 when the model has no such state).
    """

    A1: FloatArray
    hidden: tuple[FloatArray, ...]
    W_last: FloatArray
    cem_eps_min: float
    dose_input: bool
    log_R: tuple[float, float] | None
    breakpoint_C: float
    dt_min: float
    i_dR: int
    i_ts: int
    n_core: int


def unpack_rollout(
    x0: FloatArray, packed: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(X, F, G, Q)`` of a path from the rows ``(K, 2n + 2, n)`` of
    :func:`nss.kernels.rollout_packed` (views of one array, but ``X``)."""
    n = x0.shape[0]
    X = np.empty((packed.shape[0] + 1, n))
    X[0] = x0
    X[1:] = packed[:, 0]
    return X, packed[:, 1 : n + 1], packed[:, n + 1, :, None], packed[:, n + 2 :]


class NSSDynamics:
    """The NSS map ``x[k+1] = f(x[k], u[k])`` in float64 numpy.

    Satisfies the estimators' ``Dynamics`` protocol structurally: ``state_names``
    (``("T_C", "CEM_min", "z1", ..., "d_alpha", "d_R")``: the physical states first,
    then the dimensionless latent states, zero at rest, then the parameter states
    of a parametric model, zero at the nominal model and constant under ``f``),
    ``state_groups`` (the same names by
    group, which ``StateLayout.of`` reads), ``dt_s``, ``dim``, ``f``,
    ``jacobian`` (analytic) and ``process_noise``. The equations are those of
    :class:`nss.model.NSSNet`; every method is vectorised over leading axes.

    The arrays one call returns are fresh (some are views of one fresh array; for a
    batch, ``F`` is not C-contiguous). Instances are safe to share between threads.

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
    threads
        See :attr:`threads`.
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
        *,
        threads: int | None = None,
    ) -> None:
        self.threads = threads  # type: ignore[assignment]
        shapes = arch.layer_shapes()
        if len(layers) != len(shapes):
            raise DataError(f"expected {len(shapes)} layers, got {len(layers)}")
        self.arch = arch
        self.norm = norm
        self.noise = noise
        self.dt_s = float(dt_s)
        #: The states by group, in state order (``StateLayout.of`` reads it).
        self.state_groups: dict[str, tuple[str, ...]] = arch.state_groups
        self.state_names: tuple[str, ...] = arch.state_names
        self._slices = arch.slices
        assert self._slices.CEM == _CEM  # (the one-state paths read _CEM)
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
        arch, nm, s = self.arch, self.norm, self._slices
        n, m, nf, no = arch.n_state, arch.n_latent, arch.n_features, arch.n_outputs
        self._hidden = tuple(arch.hidden)
        wl = self._hidden[-1]
        # Rows of y = [1, x..., u] (the dose as CEM or log(CEM + eps)): state i at 1 + i.
        yT, yC, yz, yu = 1 + s.T, 1 + s.CEM, slice(1 + s.latent.start, 1 + s.latent.stop), n + 1
        # Features a = y @ M, columns [t, (c), z, (a), v] (the MLP's input order).
        M = np.zeros((n + 2, nf))
        M[0, 0], M[yT, 0] = -nm.T_mean_C / nm.T_std_C, 1.0 / nm.T_std_C
        if arch.dose_input:
            M[0, 1], M[yC, 1] = -nm.logc_mean / nm.logc_std, 1.0 / nm.logc_std
        j = 1 + int(arch.dose_input)
        M[yz, j : j + m] = np.eye(m)
        if s.d_alpha is not None:
            M[1 + s.d_alpha, nf - 2] = 1.0 / arch.parameter_scale
        M[0, nf - 1], M[yu, nf - 1] = -nm.u_mean_C / nm.u_std_C, 1.0 / nm.u_std_C
        # MLP outputs [dT, dz..., log rate] into state order, scaled to physical units;
        # the parameter states (after the others) get none.
        nc = s.parameters.start
        perm = np.empty(nc, dtype=np.int64)
        perm[s.T], perm[s.CEM], perm[s.latent] = 0, no - 1, np.arange(1, 1 + m)
        scale = np.array([nm.dT_scale_C, *([nm.z_scale] * m), nm.lograte_std])[perm]
        shift = np.zeros(nc)
        if self._log_R is None:
            shift[s.CEM] = nm.lograte_mean
        #: ``(n + 2, h1)``: the first layer on ``y``.
        A1 = M @ self._W[0].T
        A1[0] += self._b[0]
        self._A1 = np.ascontiguousarray(A1)
        #: Hidden-to-hidden layers ``(in + 1, out)``, bias as the last row.
        self._Wa = [
            np.ascontiguousarray(np.vstack([W.T, b]))
            for W, b in zip(self._W[1:-1], self._b[1:-1], strict=True)
        ]
        #: Output layer on ``[h_last, 1, x, u]`` -> ``[T_next, log rate, z_next, p_next]``:
        #: scaled MLP output, bypass, residual identity (the dose row is finished later).
        byp = np.zeros((n + 2, n))
        if self._L is not None:
            byp[:, :nc] = (M @ self._L.T)[:, perm] * scale
        Wl, bl = self._W[-1], self._b[-1]
        out = np.zeros((wl + n + 2, n))
        out[:wl, :nc] = Wl.T[:, perm] * scale
        out[wl, :nc] = bl[perm] * scale + shift + byp[0, :nc]
        out[wl + 1 :] = byp[1:]
        # Residual identity on T, z and p (the dose's own increment is added in the kernels;
        # with time scaled by d_alpha, T's and z's too: these rows are then increments).
        if not arch.time_scaled:
            out[wl + yT, s.T] += 1.0
            for i in range(m):
                out[wl + yz.start + i, s.latent.start + i] += 1.0
        for i in range(s.parameters.start, s.parameters.stop):
            out[wl + 1 + i, i] += 1.0
        self._Wlast = np.ascontiguousarray(out)
        # Process noise: ProcessNoise.matrix with the dose entry left for each call.
        q = self.noise
        self._Q0 = q.matrix(np.zeros(()))
        self._Q0[s.CEM, s.CEM] = 0.0
        self._Q0_diag = np.diagonal(self._Q0).copy()
        self._Q0_correlated = bool(np.any(self._Q0 != np.diag(self._Q0_diag)))
        self._q_rel = q.cem_rel_std
        self._q_abs2 = q.cem_abs_std_min**2
        #: The matrices packed, by name, for the compiled kernels.
        flat, layout = kernels.pack(
            kernels.FoldedWeights(
                A1=self._A1,
                Wa=self._Wa,
                Wlast=self._Wlast,
                Wout=np.ascontiguousarray(out[:wl].T),  # (n, h_last)
                Wh=self._W[1:-1],  # (out, in)
                A1Jh=np.ascontiguousarray(A1[1:].T),  # (h1, n + 1)
                Jdir=np.ascontiguousarray(out[wl + 1 :].T),  # (n, n + 1) direct part
                Q0=self._Q0,
            )
        )
        R = None if self._log_R is None else (float(self._log_R[0]), float(self._log_R[1]))
        params = kernels.pack_params(
            cem_eps_min=nm.cem_eps_min,
            dose_breakpoint_C=arch.dose_breakpoint_C,
            log_R=R,
            dose_input=arch.dose_input,
            dt_min=self._dt_min,
            n_hidden=len(self._hidden),
            q_rel=self._q_rel,
            q_abs2=self._q_abs2,
            i_dR=s.d_R,
            i_ts=s.d_alpha if arch.time_scaled else None,
            n_core=nc,
        )
        self._kernel_args = (flat, layout, params, int(sum(self._hidden)))
        self._shape1 = (n,)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["_local"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._local = threading.local()

    @property
    def threads(self) -> int:
        """Threads of the large batched evaluations.

        Default: the calling thread's ``numba.get_num_threads()`` (all cores unless
        set lower, as the study executors' workers do). The results do not depend
        on it, bit for bit.
        """
        return numba.get_num_threads() if self._threads is None else self._threads

    @threads.setter
    def threads(self, value: int | None) -> None:
        if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
            raise ValueError(f"threads must be a positive integer or None, got {value!r}")
        self._threads = None if value is None else int(value)

    # -- protocol -----------------------------------------------------------------
    @property
    def dim(self) -> int:
        """State dimension ``n = 2 + n_latent + len(parameters)``."""
        return self.arch.n_state

    @property
    def dose_law(self) -> DoseLaw | None:
        """The Sapareto-Dewey law of the dose part (``None`` for a fully learned dose rate)."""
        if self._log_R is None:
            return None
        return DoseLaw(float(self._log_R[0]), float(self._log_R[1]), self.arch.dose_breakpoint_C)

    def folded(self) -> FoldedMap:
        """The folded weights and scalars of ``f`` (copies), to rebuild it elsewhere."""
        s = self._slices
        return FoldedMap(
            A1=self._A1.copy(),
            hidden=tuple(W.copy() for W in self._Wa),
            W_last=self._Wlast.copy(),
            cem_eps_min=float(self.norm.cem_eps_min),
            dose_input=bool(self.arch.dose_input),
            log_R=None if self._log_R is None else (float(self._log_R[0]), float(self._log_R[1])),
            breakpoint_C=float(self.arch.dose_breakpoint_C),
            dt_min=self._dt_min,
            i_dR=-1 if s.d_R is None else int(s.d_R),
            i_ts=int(s.d_alpha) if (self.arch.time_scaled and s.d_alpha is not None) else -1,
            n_core=int(s.parameters.start),
        )

    def rest_state(self, T_C: float = BRAIN.T_blood_C) -> FloatArray:
        """State ``(n,)`` at rest: ``T_C``, zero dose, zero latent and parameter states."""
        x = np.zeros(self.dim)
        x[self._slices.T] = T_C
        return x

    def f(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """Next state ``(..., n)`` from ``x (..., n)`` and ``u`` (``(...)`` or ``(..., 1)``) [C]."""
        one = self._as_one(x, u)
        if one is not None:
            return self._f_one(one[0], one[1])
        X, U, lead = self._flat(x, u)
        return self._batch(X, U, jac=False)[0].reshape(*lead, self.dim)

    def jacobian(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Analytic ``F = df/dx (..., n, n)`` and ``G = df/du (..., n, 1)``."""
        _, F, G = self.f_and_jacobian(x, u)
        return F, G

    def f_and_jacobian(
        self, x: ArrayLike, u: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f``, ``F`` and ``G`` in one pass."""
        one = self._as_one(x, u)
        if one is not None:
            out = self._one_packed(one[0], one[1])
            n = out.shape[1]
            return out[0], out[1 : n + 1], out[n + 1 : n + 2].T
        n = self.dim
        X, U, lead = self._flat(x, u)
        xn, J = self._batch(X, U, jac=True)
        assert J is not None
        J = J.reshape(*lead, n, n + 1)
        return xn.reshape(*lead, n), J[..., :n], J[..., n:]

    def linearize(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``f (..., n)``, ``F = df/dx (..., n, n)`` and ``Q (..., n, n)`` in one pass.

        What an EKF predict needs (the optional ``Dynamics.linearize`` of
        :mod:`estimators.interfaces`); for one state, one compiled call.
        """
        one = self._as_one(x, u)
        if one is not None:
            out = kernels.fj_one(one[0], one[1], *self._kernel_args)
            n = out.shape[1]
            return out[0], out[1 : n + 1], out[n + 2 :]
        n = self.dim
        X, U, lead = self._flat(x, u)
        xn, J = self._batch(X, U, jac=True)
        assert J is not None
        Q = self._noise_batch(xn[:, _CEM] - X[:, _CEM])
        F = J[:, :, :n]
        return xn.reshape(*lead, n), F.reshape(*lead, n, n), Q.reshape(*lead, n, n)

    def packed(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """``f``, ``F``, ``G`` and ``Q`` stacked as rows, ``(..., 2 n + 2, n)``.

        Rows ``[f, F (n rows), G^T, Q (n rows)]``: what a wrapper that needs all
        four gets in one compiled call for one state (as the kernels compute them).
        """
        one = self._as_one(x, u)
        if one is not None:
            return self._one_packed(one[0], one[1])
        n = self.dim
        X, U, lead = self._flat(x, u)
        xn, J = self._batch(X, U, jac=True)
        assert J is not None
        Q = self._noise_batch(xn[:, _CEM] - X[:, _CEM])
        out = np.empty((X.shape[0], 2 * n + 2, n))
        out[:, 0] = xn
        out[:, 1 : n + 1] = J[:, :, :n]
        out[:, n + 1] = J[:, :, n]
        out[:, n + 2 :] = Q
        return out.reshape(*lead, 2 * n + 2, n)

    def process_noise(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """Process-noise covariance ``Q (..., n, n)`` (see :class:`nss.noise.ProcessNoise`)."""
        one = self._as_one(x, u)
        if one is not None:
            xv = one[0]
            last = getattr(self._local, "one_last", None)
            if last is not None and last[1] == one[1] and last[0] == xv.tobytes():
                d = last[2]
            else:
                d = float(self._f_one(xv, one[1])[_CEM]) - float(xv[_CEM])
            Q = self._Q0.copy()
            r = self._q_rel * d
            Q[_CEM, _CEM] = r * r + self._q_abs2
            return Q
        X, U, lead = self._flat(x, u)
        n = self.dim
        return self._noise_batch(self._dose_increments(X, U)).reshape(*lead, n, n)

    def process_noise_diagonal(self, x: ArrayLike, u: ArrayLike) -> FloatArray | None:
        """The diagonal ``(..., n)`` of :meth:`process_noise`, whose ``Q`` is diagonal
        (each state's noise is its own), with the same floats; None if the noise model
        correlates states. What a particle filter draws its noise from."""
        if self._Q0_correlated:
            return None
        if self._as_one(x, u) is not None:
            return np.diagonal(self.process_noise(x, u)).copy()
        X, U, lead = self._flat(x, u)
        q = self._q_rel * self._dose_increments(X, U)
        diag = np.empty(X.shape)
        diag[:] = self._Q0_diag
        diag[:, _CEM] = q * q + self._q_abs2  # process_noise_batch's arithmetic
        return diag.reshape(*lead, self.dim)

    def _dose_increments(self, X: FloatArray, U: FloatArray) -> FloatArray:
        """The predicted dose increments ``(N,)`` of a batch (``f``'s, when it was just
        called at the same states: a particle filter asks for Q right after f)."""
        last = getattr(self._local, "last_batch", None)
        if (
            last is not None
            and last[0].shape == X.shape
            and np.array_equal(last[0], X)
            and np.array_equal(last[1], U)
        ):
            xn = last[2]
        else:
            xn = self._batch(X, U, jac=False)[0]
        return xn[:, _CEM] - X[:, _CEM]

    def _noise_batch(self, dcem_min: FloatArray) -> FloatArray:
        """``Q (N, n, n)`` from the dose increments ``(N,)``: ``self.noise.matrix``, compiled."""
        return kernels.process_noise_batch(
            np.ascontiguousarray(dcem_min), self._Q0, self._q_rel, self._q_abs2
        )

    def rollout(self, x0: ArrayLike, u_C: ArrayLike) -> FloatArray:
        """States ``(..., K+1, n)`` from ``x0 (..., n)`` under ``u_C (..., K)`` (one state
        under ``(K,)``: one compiled call)."""
        x = np.asarray(x0, dtype=np.float64)
        u = np.asarray(u_C, dtype=np.float64)
        if x.shape == self._shape1 and u.ndim == 1:
            return kernels.rollout_states(*self.path_args(x, u), *self._kernel_args)
        lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        out = np.empty((*lead, u.shape[-1] + 1, self.dim))
        out[..., 0, :] = x
        for k in range(u.shape[-1]):
            out[..., k + 1, :] = self.f(out[..., k, :], u[..., k])
        return out

    def linearized_rollout(
        self, x0: ArrayLike, u_C: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The mean's path from ``x0 (n,)`` under ``u_C (K,)`` (or ``(K, 1)``) and the
        model linearised along it, in one compiled call: ``X (K + 1, n)`` (the start,
        then the state after each step), ``F (K, n, n)``, ``G (K, n, 1)`` and
        ``Q (K, n, n)`` at ``(X[k], u_C[k])`` (see
        :func:`estimators.interfaces.linearized_rollout`)."""
        x, U = self.path_args(x0, u_C)
        return unpack_rollout(x, kernels.rollout_packed(x, U, *self._kernel_args))

    @property
    def kernel_args(self) -> tuple[FloatArray, NDArray[np.int64], FloatArray, int]:
        """The folded weights, their layout, the scalar parameters and the hidden size:
        the arguments the one-state kernels of :mod:`nss.kernels` take after ``(x, u)``
        (for compiled wrappers of this package, :mod:`nss.body`)."""
        return self._kernel_args

    def path_args(self, x0: ArrayLike, u_C: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``x0`` as a contiguous ``(n,)`` float64 array and ``u_C`` as ``(K,)``
        (ValueError for other shapes): the arguments of the path kernels."""
        x = np.array(x0, dtype=np.float64)  # a copy: the kernels' start, the caller's own
        if x.shape != self._shape1:
            raise ValueError(f"x0 must have shape ({self.dim},), got {x.shape}")
        U = np.asarray(u_C, dtype=np.float64)
        if U.ndim == 2 and U.shape[1] == 1:
            U = U[:, 0]
        if U.ndim != 1:
            raise ValueError(f"u_C must have shape (K,) or (K, 1), got {U.shape}")
        return x, np.ascontiguousarray(U)

    # -- argument handling -------------------------------------------------------
    def _as_one(self, x: Any, u: Any) -> tuple[FloatArray, float] | None:
        """``(x (n,) float64, u)`` when the call is for one state and one input, else None."""
        if type(x) is not np.ndarray or x.shape != self._shape1 or x.dtype != _F64:
            return None
        tu = type(u)
        if tu is np.ndarray:
            if u.shape == _SHAPE_1:
                return x, float(u[0])
            if u.shape == ():
                return x, float(u)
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
    def _f_one(self, x: FloatArray, u: float) -> FloatArray:
        """One state: ``x_next (n,)`` (compiled); remembers the dose step."""
        xn = kernels.f_one(x, u, *self._kernel_args)
        # An EKF asks for Q(x, u) right after f at the same state: remember the dose step.
        self._local.one_last = (x.tobytes(), u, float(xn[_CEM]) - float(x[_CEM]))
        return xn

    def _one_packed(self, x: FloatArray, u: float) -> FloatArray:
        """:func:`nss.kernels.fj_one` at one state (rows: f, F, G^T, Q); remembers the dose step."""
        out = kernels.fj_one(x, u, *self._kernel_args)
        self._local.one_last = (x.tobytes(), u, float(out[0, _CEM]) - float(x[_CEM]))
        return out

    def _batch(
        self, X: FloatArray, U: FloatArray, jac: bool
    ) -> tuple[FloatArray, FloatArray | None]:
        """``x_next (N, n)`` and, with ``jac``, ``[F | G] (N, n, n + 1)`` (compiled, in chunks)."""
        N, n = X.shape
        X = np.ascontiguousarray(X)
        U = np.ascontiguousarray(U)
        xn = np.empty((N, n))
        J = np.empty((N if jac else 0, n, n + 1))
        w, layout, params, _ = self._kernel_args
        threads = min(self.threads, numba.config.NUMBA_NUM_THREADS)
        if N >= PARALLEL_MIN_STATES and threads > 1:
            with _PARALLEL_LOCK:
                before = numba.get_num_threads()
                numba.set_num_threads(threads)
                try:
                    kernels.batch_parallel(X, U, w, layout, params, xn, J, jac)
                finally:
                    numba.set_num_threads(before)
        else:
            kernels.batch_serial(X, U, w, layout, params, xn, J, jac)
        if N >= _MEMO_MIN:
            # Remember this pass (copies: callers own the arrays) for process_noise.
            self._local.last_batch = (X.copy(), U.copy(), xn.copy())
        return xn, (J if jac else None)
