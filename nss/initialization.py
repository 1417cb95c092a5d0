"""Best-linear-approximation start for the NSS (classical system identification).

Heat conduction is linear, so the temperature at the target depth is well
described by a low-order linear model; fitting one first and starting the NSS's
linear bypass from it (the MLP starting near zero) is the usual way to start a
nonlinear state-space model from its best linear approximation. Everything is
then trained jointly.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.linalg import hankel, toeplitz

from nss.model import NSSNet
from plant.errors import DataError
from plant.tissue import BRAIN

__all__ = ["fit_linear", "impulse_response", "init_from_linear", "simulate_linear"]


def impulse_response(
    y: NDArray[np.float64], u: NDArray[np.float64], length: int, max_episodes: int = 24
) -> NDArray[np.float64]:
    """Least-squares FIR estimate ``h (length,)`` of ``y[k+1] = sum_j h[j] u[k-j]``.

    ``y (E, K+1)`` and ``u (E, K)`` are deviations from rest (zero before ``k = 0``);
    an evenly spaced subset of ``max_episodes`` episodes is used.
    """
    E, K = u.shape
    L = min(length, K)
    sel = np.unique(np.linspace(0, E - 1, min(E, max_episodes)).round().astype(int))
    rows = [toeplitz(u[e], np.zeros(L)) for e in sel]  # (K, L): u[k - j]
    Phi = np.concatenate(rows)
    return np.linalg.lstsq(Phi, y[sel, 1:].reshape(-1), rcond=None)[0]


def fit_linear(
    y: NDArray[np.float64], u: NDArray[np.float64], order: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Linear model of ``order`` for deviations ``y (E, K+1)`` from rest under ``u (E, K)``.

    The impulse response is estimated by least squares (:func:`impulse_response`)
    and realised by the eigensystem realisation algorithm (Ho-Kalman: SVD of the
    Hankel matrix of Markov parameters, truncated to ``order``); the state is then
    changed so that ``y = s[0]``.

    Returns
    -------
    A, B
        ``(order, order)`` and ``(order,)``; the output is the first state.
    """
    K = u.shape[1]
    if not np.any(u):
        raise DataError(
            "every episode's input stays at rest (u = 37 C throughout): the dataset holds "
            "no response to learn the dynamics from"
        )
    h = impulse_response(y, u, K)
    r = (len(h) - 1) // 2
    if r < order:
        raise DataError(
            f"episodes of {K} steps are too short to realise a linear model of order {order} "
            f"(the Hankel matrix has {r} rows); use longer episodes or fewer latent states"
        )
    H0 = hankel(h[:r], h[r - 1 : 2 * r - 1])
    H1 = hankel(h[1 : r + 1], h[r : 2 * r])
    U, S, Vt = np.linalg.svd(H0)
    n = order
    if not S[n - 1] > 1e-12 * S[0]:
        raise DataError(
            f"the dataset's responses have fewer than {order} independent modes (the "
            f"Hankel matrix's singular values {S[:n].tolist()}): use richer inputs or "
            "fewer latent states"
        )
    sq = np.sqrt(S[:n])
    A = (U[:, :n] / sq).T @ H1 @ (Vt[:n].T / sq)
    B = sq * Vt[:n, 0]
    C = U[0, :n] * sq
    # New state s' = M s with first row C: then y = s'[0].
    null = np.linalg.svd(C[None, :])[2][1:]  # (n-1, n), orthogonal to C
    M = np.concatenate([C[None, :], null * np.linalg.norm(C)], axis=0)
    Minv = np.linalg.inv(M)
    return M @ A @ Minv, M @ B


def simulate_linear(
    A: NDArray[np.float64], B: NDArray[np.float64], u: NDArray[np.float64]
) -> NDArray[np.float64]:
    """States ``(E, K+1, n)`` of ``s[k+1] = A s[k] + B u[k]`` from ``s[0] = 0``."""
    E, K = u.shape
    s = np.zeros((E, K + 1, A.shape[0]))
    for k in range(K):
        s[:, k + 1] = s[:, k] @ A.T + u[:, k, None] * B
    return s


@torch.no_grad()
def init_from_linear(
    net: NSSNet,
    T_C: NDArray[np.float64],
    cem_min: NDArray[np.float64],
    u_C: NDArray[np.float64],
    T_rest_C: float = BRAIN.T_blood_C,
) -> dict[str, float]:
    """Set ``net``'s bypass and output bias from a fitted linear model.

    The temperature and latent rows reproduce the linear model exactly (latent
    ``z_i = s_i / T_std_C``); the log-dose-rate row is the least-squares linear
    fit of the unit log rate on the features along the linear simulation.

    Returns
    -------
    dict
        ``linear_max_abs_T_err_C``: the linear model's largest open-loop error.
    """
    if net.bypass is None:
        raise ValueError("init_from_linear needs an architecture with linear_bypass=True")
    nm, arch = net.norm, net.arch
    m = arch.n_latent
    n = 1 + m
    y = T_C - T_rest_C
    v = u_C - T_rest_C
    A, B = fit_linear(y, v, n)
    s = simulate_linear(A, B, v)  # (E, K+1, n)
    # Features a = P_s s + P_v u' + p0 as affine maps of (s, u'): build o = W a + b.
    nf = arch.n_features
    i_t, i_c, i_v = 0, (1 if arch.dose_input else None), nf - 1
    i_z = [1 + int(arch.dose_input) + j for j in range(m)]
    # s_0 = Ts t + Tm - T_rest, s_j = Ts z_j, u' = us v + um - T_rest.
    Ts, us = nm.T_std_C, nm.u_std_C
    W = np.zeros((arch.n_outputs, nf))
    b = np.zeros(arch.n_outputs)
    dA = A - np.eye(n)
    for r in range(n):  # output rows 0..m are dT and dz, all / dT_scale
        W[r, i_t] = dA[r, 0] * Ts
        for j in range(m):
            W[r, i_z[j]] = dA[r, 1 + j] * Ts
        W[r, i_v] = B[r] * us
        b[r] = dA[r, 0] * (nm.T_mean_C - T_rest_C) + B[r] * (nm.u_mean_C - T_rest_C)
    W[:n] /= nm.dT_scale_C
    b[:n] /= nm.dT_scale_C
    if arch.dose_structure:  # the correction starts at zero
        W[-1], b[-1] = 0.0, 0.0
        return _copy(net, W, b, s, y)
    # Log dose rate: linear least squares on the features along the linear rollout.
    E, K = u_C.shape
    feats = np.zeros((E, K, nf))
    feats[..., i_t] = (s[:, :-1, 0] + T_rest_C - nm.T_mean_C) / Ts
    for j in range(m):
        feats[..., i_z[j]] = s[:, :-1, 1 + j] / Ts
    if i_c is not None:
        feats[..., i_c] = (np.log(cem_min[:, :-1] + nm.cem_eps_min) - nm.logc_mean) / nm.logc_std
    feats[..., i_v] = (u_C - nm.u_mean_C) / us
    rate = np.maximum(np.diff(cem_min, axis=1), 1e-300) / (net.dt_s / 60.0)
    target = (np.log(rate) - nm.lograte_mean) / nm.lograte_std
    X = np.concatenate([feats.reshape(-1, nf), np.ones((E * K, 1))], axis=1)
    coef = np.linalg.lstsq(X, target.reshape(-1), rcond=None)[0]
    W[-1], b[-1] = coef[:nf], coef[nf]
    return _copy(net, W, b, s, y)


def _copy(net: NSSNet, W: NDArray, b: NDArray, s: NDArray, y: NDArray) -> dict[str, float]:
    assert net.bypass is not None
    dtype = net.bypass.weight.dtype
    net.bypass.weight.copy_(torch.as_tensor(W, dtype=dtype))
    net.mlp[-1].bias.copy_(torch.as_tensor(b, dtype=dtype))
    return {"linear_max_abs_T_err_C": float(np.abs(s[:, :, 0] - y).max())}
