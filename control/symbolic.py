"""The learned dynamics as an exact CasADi expression, for optimisation (MPC).

:func:`casadi_step` turns an estimators' ``Dynamics`` built from a learned model
into a CasADi ``Function`` ``f(x, u) -> x_next`` that evaluates the same
equations as the compiled kernels (:class:`nss.dynamics.FoldedMap`), so that a
solver sees the model the estimators use, and CasADi's automatic derivatives
are its Jacobians. Supported, and nested in any order the studies build them:

- :class:`nss.dynamics.NSSDynamics` (the learned map, parametric or not);
- :class:`nss.body.BodyOffset` (the body temperature's offset as a state);
- :class:`estimators.augment.ConstantStates` (constant parameter states, such as
  the sensor's shift, appended);
- any wrapper that changes only the process noise and says so with a ``base``
  and ``noise_only = True`` (:class:`studies.wiring.InflatedNoise`).

The values equal the kernels' to rounding (the kernels' ``tanh`` is their own,
within 2 ulp of the C library's; the sums run in another order), tested to 1e-10
relative, Jacobians included. ``casadi`` is imported on first use only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from estimators.augment import ConstantStates
from estimators.errors import EstimatorConfigError
from nss.body import BodyOffset, DoseLaw
from nss.dynamics import FoldedMap, NSSDynamics

__all__ = ["casadi_step", "nss_expression"]


def _casadi() -> Any:
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - casadi is a dependency
        raise EstimatorConfigError(f"the symbolic model needs casadi ({exc})") from None
    return casadi


def nss_expression(fm: FoldedMap, x: Any, u: Any) -> Any:
    """``x_next`` of the folded map ``fm`` as a CasADi expression of ``x (n,)`` and ``u``.

    Parameters
    ----------
    fm
        :meth:`nss.dynamics.NSSDynamics.folded`.
    x, u
        CasADi column vectors ``(n, 1)`` and ``(1, 1)`` (``SX`` or ``MX``).

    Returns
    -------
    CasADi column vector ``(n, 1)``.
    """
    ca = _casadi()
    n = fm.W_last.shape[1]
    rows = [ca.DM.ones(1, 1)] + [x[i] for i in range(n)] + [u]
    rows[2] = ca.log(x[1] + fm.cem_eps_min) if fm.dose_input else ca.DM.zeros(1, 1)
    y = ca.vertcat(*rows)  # (n + 2, 1)
    h = ca.tanh(ca.mtimes(ca.DM(fm.A1.T), y))
    for W in fm.hidden:
        h = ca.tanh(ca.mtimes(ca.DM(W[:-1].T), h) + ca.DM(W[-1]))
    wl = h.shape[0]
    W_last = fm.W_last
    v = (
        ca.mtimes(ca.DM(W_last[:wl].T), h)
        + ca.DM(W_last[wl])
        + ca.mtimes(ca.DM(W_last[wl + 1 :].T), y[1:])
    )
    out = [v[j] for j in range(n)]
    if fm.i_ts >= 0:  # time runs 1 + d_alpha times as fast: T and latent increments scale
        sa = 1.0 + x[fm.i_ts]
        out[0] = x[0] + sa * out[0]
        for j in range(2, fm.n_core):
            out[j] = x[j] + sa * out[j]
    log_rate = out[1]
    if fm.log_R is not None:
        Tm = 0.5 * (x[0] + out[0])
        high = fm.log_R[1] + (ca.log1p(x[fm.i_dR]) if fm.i_dR >= 0 else 0.0)
        log_R = ca.if_else(Tm >= fm.breakpoint_C, high, fm.log_R[0])
        log_rate = log_rate + (fm.breakpoint_C - Tm) * log_R
    out[1] = x[1] + fm.dt_min * ca.exp(log_rate)
    return ca.vertcat(*out)


def _dose_exponent(law: DoseLaw, Tm: Any, d_R: Any) -> Any:
    ca = _casadi()
    high = law.log_R_high + ca.log1p(d_R)
    return (law.breakpoint_C - Tm) * ca.if_else(Tm >= law.breakpoint_C, high, law.log_R_low)


def _expression(dyn: Any, x: Any, u: Any) -> Any:
    """``x_next`` of ``dyn`` (see the module notes) as a CasADi expression."""
    ca = _casadi()
    if isinstance(dyn, NSSDynamics):
        return nss_expression(dyn.folded(), x, u)
    if isinstance(dyn, BodyOffset):
        n = int(dyn.base.dim)
        names = dyn.base.state_names
        iT, iC = names.index("T_C"), names.index("CEM_min")
        d = x[n]
        xs = ca.vertcat(*[x[i] - d if i == iT else x[i] for i in range(n)])
        y = _expression(dyn.base, xs, u - d)
        d_R = x[names.index("d_R")] if "d_R" in names else 0.0
        Tm_s = 0.5 * (xs[iT] + y[iT])
        g = _dose_exponent(dyn.dose, Tm_s + d, d_R) - _dose_exponent(dyn.dose, Tm_s, d_R)
        out = [y[i] for i in range(n)]
        out[iT] = y[iT] + d
        out[iC] = x[iC] + (y[iC] - x[iC]) * ca.exp(g)
        return ca.vertcat(*out, d)
    if isinstance(dyn, ConstantStates):
        n = int(dyn.base.dim)
        return ca.vertcat(_expression(dyn.base, x[:n], u), x[n:])
    if getattr(dyn, "noise_only", False) and hasattr(dyn, "base"):
        return _expression(dyn.base, x, u)
    raise EstimatorConfigError(
        f"no symbolic form of {type(dyn).__name__}: the symbolic model knows NSSDynamics, "
        "BodyOffset, ConstantStates and noise-only wrappers"
    )


def casadi_step(dynamics: Any, name: str = "f") -> Any:
    """A CasADi ``Function`` ``name(x (n,), u) -> x_next (n,)`` equal to ``dynamics.f``.

    Parameters
    ----------
    dynamics
        A learned model and the wrappers the studies put around it (see the
        module notes).
    name
        The function's name.

    Returns
    -------
    casadi.Function
        Built on ``SX`` (scalar expressions: the fastest to evaluate and
        differentiate at these sizes); ``casadi.jacobian`` of it gives ``F`` and ``G``.

    Raises
    ------
    EstimatorConfigError
        For a model with no symbolic form.

    Examples
    --------
    >>> from nss import load_dynamics
    >>> dyn = load_dynamics("default")
    >>> f = casadi_step(dyn)
    >>> x_next = np.asarray(f(dyn.rest_state(), 50.0)).ravel()
    """
    ca = _casadi()
    n = int(dynamics.dim)
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u")
    return ca.Function(name, [x, u], [_expression(dynamics, x, u)], ["x", "u"], ["x_next"])


def as_array(value: Any) -> np.ndarray:
    """A CasADi ``DM`` as a float64 numpy array, flattened when it is a vector."""
    out = np.asarray(value, dtype=float)
    return out.ravel() if 1 in out.shape else out
