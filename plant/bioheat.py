"""Finite-element Pennes bioheat solver (scikit-fem, P1) with implicit time stepping.

Equation
--------
    rho c dT/dt = div(k grad T) - w_b c_b (T - T_b) + Q

on the :class:`~plant.geometry.Domain`, with the ablation surface x = 0 held at
the input temperature u(t) (Dirichlet) and the other edges insulated, or held at
the body temperature by option.

Time convention
---------------
``u_C[k]`` is the surface temperature during the step t_k -> t_{k+1}. The new
boundary value takes effect at the *start* of the step: the boundary nodes of the
old field are set to ``u_C[k]`` before the step is taken. This matches the
analytic solution of a surface stepped at t = 0 (Crank-Nicolson is within
0.002 C of it at 5 mm); applying the value half a step late shifts the curve by
0.04-0.08 C.

Time scheme
-----------
A theta method (theta = 0.5: Crank-Nicolson). Crank-Nicolson does not damp the
high-frequency modes a Dirichlet jump excites (amplification -> -1), so by
default each step starts with a short backward-Euler sub-step covering
``damping_fraction`` of it, followed by the theta step over the rest. The
composed step damps stiff modes to zero (L-stable), costs one more solve, keeps
the curve at 5 mm within 0.002 C of the analytic one, and - unlike backward-Euler
start-up steps after each jump - is the same linear map every step, so the
scheme stays linear time-invariant and superposition of step responses is exact
(see :func:`simulate_superposition`).

Matrices are assembled once and factorised once (SuperLU on CSC); batches of
episodes are advanced together as a matrix right-hand side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from skfem import BilinearForm, LinearForm, asm
from skfem.helpers import dot, grad

from plant.errors import ConfigError
from plant.geometry import BOUNDARIES, Domain, build_basis
from plant.tissue import BRAIN, TissueProperties

__all__ = [
    "BioheatOperator",
    "BioheatStepper",
    "Boundaries",
    "ResponseStepper",
    "TimeScheme",
    "simulate",
    "simulate_superposition",
    "step_response",
]


@dataclass(frozen=True, slots=True, kw_only=True)
class TimeScheme:
    """Implicit time stepping.

    Parameters
    ----------
    dt_s
        Step length (s).
    theta
        0.5 is Crank-Nicolson, 1.0 backward Euler.
    damping_fraction
        Fraction of each step taken first as a backward-Euler sub-step (0 turns
        the guard off and gives the plain theta method).
    """

    dt_s: float = 1.0
    theta: float = 0.5
    damping_fraction: float = 0.1

    def __post_init__(self) -> None:
        if not self.dt_s > 0:
            raise ConfigError(f"dt_s must be positive, got {self.dt_s}")
        if not 0.5 <= self.theta <= 1.0:
            raise ConfigError(f"theta must lie in [0.5, 1] for stability, got {self.theta}")
        if not 0.0 <= self.damping_fraction < 1.0:
            raise ConfigError(f"damping_fraction must lie in [0, 1), got {self.damping_fraction}")


@dataclass(frozen=True, slots=True, kw_only=True)
class Boundaries:
    """Boundary conditions.

    Parameters
    ----------
    surface
        ``"input"``: x = 0 held at the ablation temperature u (Dirichlet);
        ``"insulated"``: no flux (no input acts; for conservation tests).
    held_at_body
        Edges held at the blood temperature T_b, from ``("deep", "top", "bottom")``;
        edges not named are insulated.
    """

    surface: str = "input"
    held_at_body: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.surface not in ("input", "insulated"):
            raise ConfigError(f"surface must be 'input' or 'insulated', got {self.surface!r}")
        bad = [b for b in self.held_at_body if b not in BOUNDARIES[1:]]
        if bad:
            raise ConfigError(f"unknown boundary {bad[0]!r}; choose from deep, top, bottom")


@BilinearForm
def _stiffness(u, v, w):
    return dot(grad(u), grad(v))


@BilinearForm
def _mass(u, v, w):
    return u * v


@LinearForm
def _unit_load(v, w):
    return v


@dataclass(frozen=True, slots=True)
class _SubStep:
    lu: spla.SuperLU  # factor of A_II, A = M + theta h L
    A_ID: sp.csr_matrix
    B: sp.csr_matrix  # M - (1 - theta) h L
    h_s: float


class BioheatOperator:
    """Assembled and factorised discrete bioheat problem: one step as a pure map.

    Parameters
    ----------
    domain, tissue, scheme, boundaries
        Geometry, properties, time scheme and boundary conditions.
    """

    def __init__(
        self,
        domain: Domain = Domain(),
        tissue: TissueProperties = BRAIN,
        scheme: TimeScheme = TimeScheme(),
        boundaries: Boundaries = Boundaries(),
    ) -> None:
        self.domain = domain
        self.tissue = tissue
        self.scheme = scheme
        self.boundaries = boundaries
        basis = build_basis(domain)
        self._basis = basis
        mesh = basis.mesh
        self.node_x_m = mesh.p[0].copy()
        rho_c = tissue.rho_kg_per_m3 * tissue.c_J_per_kg_C
        perf = tissue.perfusion_kg_per_m3_s * tissue.c_blood_J_per_kg_C
        mass = asm(_mass, basis)
        self.M = (rho_c * mass).tocsr()
        self.L = (tissue.k_W_per_m_C * asm(_stiffness, basis) + perf * mass).tocsr()
        self.load = (tissue.Q_W_per_m3 + perf * tissue.T_blood_C) * asm(_unit_load, basis)

        n = basis.N
        input_nodes = (
            basis.get_dofs("surface").all() if boundaries.surface == "input" else np.array([], int)
        )
        body_nodes = [basis.get_dofs(b).all() for b in boundaries.held_at_body]
        body = np.unique(np.concatenate(body_nodes)) if body_nodes else np.array([], int)
        body = np.setdiff1d(body, input_nodes)  # corners belong to the input edge
        self.input_nodes = np.asarray(input_nodes, dtype=int)
        self.body_nodes = np.asarray(body, dtype=int)
        self.dirichlet_nodes = np.concatenate([self.input_nodes, self.body_nodes])
        self.free_nodes = np.setdiff1d(np.arange(n), self.dirichlet_nodes)
        eps = scheme.damping_fraction
        steps = []
        if eps > 0:
            steps.append(self._factor(1.0, eps * scheme.dt_s))
        steps.append(self._factor(scheme.theta, (1.0 - eps) * scheme.dt_s))
        self._substeps = tuple(steps)

    def _factor(self, theta: float, h_s: float) -> _SubStep:
        A = (self.M + theta * h_s * self.L).tocsr()
        B = (self.M - (1.0 - theta) * h_s * self.L).tocsr()
        I, D = self.free_nodes, self.dirichlet_nodes
        # SuperLU wants CSC; the row/column slicing is cheapest on CSR first.
        A_II = A[I][:, I].tocsc()
        try:
            lu = spla.splu(A_II)
        except RuntimeError as exc:  # "Factor is exactly singular": the terms overflowed
            t = self.tissue
            raise ConfigError(
                f"the FEM system has no solution for this tissue (k {t.k_W_per_m_C:g} W/m/C, "
                f"perfusion {t.perfusion_kg_per_m3_s:g} kg/m3/s): {exc}"
            ) from None
        return _SubStep(lu=lu, A_ID=A[I][:, D].tocsr(), B=B, h_s=h_s)

    @property
    def n_nodes(self) -> int:
        """Number of nodes (degrees of freedom)."""
        return self.M.shape[0]

    @property
    def dt_s(self) -> float:
        """Step length (s)."""
        return self.scheme.dt_s

    def initial_field(self, n_runs: int = 1) -> np.ndarray:
        """Uniform field at the blood temperature, shape (n_nodes, n_runs)."""
        return np.full((self.n_nodes, n_runs), self.tissue.T_blood_C)

    def readout_matrix(self, depths_m: np.ndarray) -> sp.csr_matrix:
        """Sparse (D, n_nodes) interpolation onto the mid-line at ``depths_m``."""
        points = self.domain.readout_points(np.asarray(depths_m, dtype=float))
        return sp.csr_matrix(self._basis.probes(points))

    def advance(self, fields: np.ndarray, u_C: np.ndarray | float) -> np.ndarray:
        """Advance fields one step; pure (the input array is not modified).

        Parameters
        ----------
        fields
            Nodal temperatures (C), shape (n_nodes, B).
        u_C
            Surface temperature during this step (C), scalar or shape (B,).

        Returns
        -------
        numpy.ndarray
            Fields at the end of the step, shape (n_nodes, B).
        """
        T = np.array(fields, dtype=float, copy=True)
        if T.ndim != 2 or T.shape[0] != self.n_nodes:
            raise ConfigError(f"fields must have shape ({self.n_nodes}, B), got {T.shape}")
        u = np.broadcast_to(np.asarray(u_C, dtype=float), (T.shape[1],))
        I, D = self.free_nodes, self.dirichlet_nodes
        g = np.empty((D.size, T.shape[1]))
        g[: self.input_nodes.size] = u
        g[self.input_nodes.size :] = self.tissue.T_blood_C
        load = self.load[I, None]
        for sub in self._substeps:
            T[D] = g  # the new boundary value acts from the start of the step
            rhs = (sub.B @ T)[I] + sub.h_s * load - sub.A_ID @ g
            T[I] = sub.lu.solve(rhs)
        T[D] = g
        return T


class BioheatStepper:
    """Closed-loop stepping: holds the fields of B independent runs.

    All runs share one tissue and domain (one factorisation); runs with different
    tissue parameters need one stepper each.

    Parameters
    ----------
    operator
        The assembled problem.
    n_runs
        Number of runs B advanced in lockstep.
    depths_m
        Depths (m) on the mid-line at which :meth:`step` reports temperatures.
    """

    def __init__(
        self,
        operator: BioheatOperator,
        n_runs: int = 1,
        depths_m: tuple[float, ...] | np.ndarray = (0.005,),
    ) -> None:
        if n_runs < 1:
            raise ConfigError(f"n_runs must be >= 1, got {n_runs}")
        self.operator = operator
        self.n_runs = n_runs
        self.depths_m = np.atleast_1d(np.asarray(depths_m, dtype=float))
        self._readout = operator.readout_matrix(self.depths_m)
        self.reset()

    def reset(self) -> None:
        """Return every run to the uniform body-temperature field at step 0."""
        self.fields = self.operator.initial_field(self.n_runs)
        self.k = 0

    def readout(self) -> np.ndarray:
        """Temperatures (C) at ``depths_m`` now, shape (B, D)."""
        return np.asarray(self._readout @ self.fields).T

    def step(self, u_C: np.ndarray | float) -> np.ndarray:
        """Advance every run one step with its own input; returns (B, D) temperatures."""
        u = np.asarray(u_C, dtype=float)
        if u.ndim > 1 or (u.ndim == 1 and u.shape[0] != self.n_runs):
            raise ConfigError(f"u_C must be scalar or shape ({self.n_runs},), got {u.shape}")
        self.fields = self.operator.advance(self.fields, u)
        self.k += 1
        return self.readout()


class ResponseStepper:
    """Closed-loop stepping at the readout depths from step responses (exact, fast).

    The scheme is linear time-invariant, so the temperature at a depth is the free
    response plus a convolution of the input's increments with the unit-step
    response. This stepper keeps each run's input history instead of its field:
    it equals :class:`BioheatStepper` to round-off, at a cost per step that does
    not grow with the mesh (one dot product of length k per run and depth).

    Parameters
    ----------
    operator
        The assembled problem (its surface must be an input edge).
    n_runs
        Number of runs B advanced in lockstep.
    max_steps
        Horizon; stepping further raises.
    depths_m
        Readout depths (m) on the mid-line.
    """

    def __init__(
        self,
        operator: BioheatOperator,
        n_runs: int = 1,
        max_steps: int = 500,
        depths_m: tuple[float, ...] | np.ndarray = (0.005,),
    ) -> None:
        if operator.boundaries.surface != "input":
            raise ConfigError("a response stepper needs the surface as an input edge")
        if max_steps < 1:
            raise ConfigError("max_steps must be >= 1")
        free, unit = step_response(operator, max_steps, depths_m)
        self._init(free, unit, n_runs, operator.tissue.T_blood_C)
        self.depths_m = np.atleast_1d(np.asarray(depths_m, dtype=float))

    @classmethod
    def from_responses(
        cls, free_C: np.ndarray, unit_C_per_C: np.ndarray, n_runs: int, T_blood_C: float
    ) -> ResponseStepper:
        """Build from responses of :func:`step_response` (shared between many steppers)."""
        self = cls.__new__(cls)
        self._init(np.asarray(free_C), np.asarray(unit_C_per_C), n_runs, T_blood_C)
        self.depths_m = np.full(self._free.shape[1], np.nan)
        return self

    def _init(self, free: np.ndarray, unit: np.ndarray, n_runs: int, T_b: float) -> None:
        if n_runs < 1:
            raise ConfigError("n_runs must be >= 1")
        self.n_runs = n_runs
        self.max_steps = free.shape[0] - 1
        self._T_b = T_b
        self._free = free  # (K+1, D)
        self._unit_reversed = unit[::-1].copy()  # unit[k - j] for j = 0..k as a slice
        # unit[K] .. unit[1], then zeros as long again: the windows of a forecast
        self._unit_padded = np.concatenate([self._unit_reversed[:-1], np.zeros_like(unit)])
        self.reset()

    def reset(self) -> None:
        """Forget every run's input history (back to step 0)."""
        self._du = np.zeros((self.n_runs, self.max_steps))
        self._last_u = np.full(self.n_runs, self._T_b)
        self.k = 0

    def readout(self) -> np.ndarray:
        """Temperatures (C) at ``depths_m`` now, shape (B, D)."""
        k = self.k
        # sum_{j<k} du[:, j] unit[k - j]; unit reversed puts unit[k - j] at index K - k + j.
        kernel = self._unit_reversed[self.max_steps - k : self.max_steps]  # (k, D)
        return self._free[k][None, :] + self._du[:, :k] @ kernel

    def forecast(self, u_future_C: np.ndarray) -> np.ndarray:
        """Temperatures that would follow the inputs ``u_future_C`` (B, H) or (H,).

        The stepper's state is left unchanged. Returns shape (B, H, D): the
        temperatures after each of the H future steps.
        """
        u = np.asarray(u_future_C, dtype=float)
        u = np.broadcast_to(u if u.ndim == 2 else u[None, :], (self.n_runs, u.shape[-1]))
        k, H, K = self.k, u.shape[1], self.max_steps
        if k + H > K:
            raise ConfigError(f"response stepper horizon of {K} steps exhausted")
        # The steps' convolutions at once: T[t] = free[t] + sum_{j<t} du[j] unit[t - j] for
        # t = k+1 .. k+H, over the history's increments and the plan's. The window of
        # the zero-padded reversed response that starts at K - t holds unit[t - j] at j
        # (zeros for j >= t); the H windows are views, one product gives every step.
        du = np.concatenate([self._du[:, :k], np.diff(u, axis=1, prepend=self._last_u[:, None])], 1)
        windows = np.lib.stride_tricks.sliding_window_view(self._unit_padded, k + H, axis=0)
        W = windows[K - k - H : K - k][::-1]  # (H, D, k + H): step t = k + 1 + i at i
        return self._free[k + 1 : k + H + 1][None] + np.einsum("bj,hdj->bhd", du, W)

    def step(self, u_C: np.ndarray | float) -> np.ndarray:
        """Advance every run one step with its own input; returns (B, D) temperatures."""
        if self.k >= self.max_steps:
            raise ConfigError(f"response stepper horizon of {self.max_steps} steps exhausted")
        if isinstance(u_C, float):  # one input for every run: no array to build
            self._du[:, self.k] = u_C - self._last_u
            self._last_u[:] = u_C
        else:
            u = np.broadcast_to(np.asarray(u_C, dtype=float), (self.n_runs,))
            self._du[:, self.k] = u - self._last_u
            self._last_u = u.copy()
        self.k += 1
        return self.readout()


def _as_episodes(u_C: np.ndarray) -> np.ndarray:
    u = np.asarray(u_C, dtype=float)
    if u.ndim == 1:
        u = u[None, :]
    if u.ndim != 2 or u.shape[1] < 1:
        raise ConfigError(f"inputs must have shape (episodes, steps), got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ConfigError("inputs contain NaN or infinite values")
    return u


def simulate(
    u_C: np.ndarray,
    operator: BioheatOperator,
    depths_m: tuple[float, ...] | np.ndarray = (0.005,),
) -> np.ndarray:
    """Simulate episodes directly, all with one factorisation (matrix right-hand side).

    Parameters
    ----------
    u_C
        Surface temperatures (C), shape (episodes, steps) or (steps,).
    operator
        The assembled problem.
    depths_m
        Readout depths on the mid-line (m).

    Returns
    -------
    numpy.ndarray
        Temperatures (C), shape (episodes, steps + 1, depths); index 0 is the
        initial state.
    """
    u = _as_episodes(u_C)
    E, K = u.shape
    readout = operator.readout_matrix(np.atleast_1d(depths_m))
    fields = operator.initial_field(E)
    out = np.empty((E, K + 1, readout.shape[0]))
    out[:, 0] = (readout @ fields).T
    for k in range(K):
        fields = operator.advance(fields, u[:, k])
        out[:, k + 1] = (readout @ fields).T
    return out


def step_response(
    operator: BioheatOperator,
    steps: int,
    depths_m: tuple[float, ...] | np.ndarray = (0.005,),
) -> tuple[np.ndarray, np.ndarray]:
    """Free response and unit-step response at the readout depths.

    Returns
    -------
    free_C : numpy.ndarray
        Response (C) to a surface held at T_b, shape (steps + 1, D).
    unit_C_per_C : numpy.ndarray
        Extra response (C per C) to a surface stepped up by 1 C at step 0,
        shape (steps + 1, D); ``unit[0] == 0``.
    """
    T_b = operator.tissue.T_blood_C
    both = simulate(np.array([[T_b] * steps, [T_b + 1.0] * steps]), operator, depths_m)
    return both[0], both[1] - both[0]


def simulate_superposition(
    u_C: np.ndarray,
    operator: BioheatOperator,
    depths_m: tuple[float, ...] | np.ndarray = (0.005,),
) -> np.ndarray:
    """Simulate episodes exactly from step responses (the scheme is linear time-invariant).

    ``T[k] = free[k] + sum_j (u[j] - u[j-1]) unit[k - j]`` with ``u[-1] = T_b``.
    Equal to :func:`simulate` to round-off, and about two orders of magnitude
    faster for many episodes. Requires the surface to be an input edge.

    Parameters and returns are those of :func:`simulate`.
    """
    if operator.boundaries.surface != "input":
        raise ConfigError("superposition needs the surface as an input edge")
    u = _as_episodes(u_C)
    E, K = u.shape
    free, unit = step_response(operator, K, depths_m)
    du = np.diff(u, axis=1, prepend=operator.tissue.T_blood_C)  # (E, K)
    # Toeplitz convolution: out[e, k, d] = sum_{j<k} du[e, j] unit[k - j, d]
    lag = np.arange(K + 1)[None, :] - np.arange(K)[:, None]  # (K, K+1): k - j
    out = np.empty((E, K + 1, unit.shape[1]))
    for d in range(unit.shape[1]):
        kernel = np.where(lag > 0, unit[np.clip(lag, 0, K), d], 0.0)
        out[:, :, d] = free[None, :, d] + du @ kernel
    return out
