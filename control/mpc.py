"""Model-predictive control of the ablation over the learned dynamics.

Every ``resolve_s`` the controller plans the surface temperature for the next
``plan_s``, in blocks of ``block_s`` held constant (move blocking), followed by a
switch-off and a coast of ``coast_s``, and applies the plan until the next solve:

- **model**: the estimators' own dynamics, rolled out from the belief's mean
  (single shooting), with the sensitivities of every state to the block inputs
  from the model's analytic Jacobians (the compiled kernels);
- **objective**: the most dose at the target by the end of the plan (the log of
  the dose it adds, about linear in temperature): reach the target dose as fast
  as the constraint allows. (The dose of the coast is left out: counting it makes
  heating late in the plan pay, which a receding horizon never carries out.);
- **constraint**: at every step of the plan and of the coast after it, the
  predicted temperature at the target plus ``z`` standard deviations stays at or
  below ``T_limit_C - margin_C``. The coast is the terminal condition the tissue's
  inertia demands: switching off at the end of the plan must keep the peak below
  the limit. The standard deviation is the belief's covariance propagated along
  the warm-start plan (linearised, with the model's process noise), so a more
  uncertain estimator is more careful;
- **inputs** within ``[u_min_C, u_max_C]``.

The solver is sequential linear programming with a trust region (SLP): each
iteration linearises the objective and the constraint (the constraint taken as
its maximum over each block and over each third of the coast, at the step where
it is largest, with one slack so that a plan that starts above the limit is
first brought back under it), solves the small LP (HiGHS, :mod:`control.lp`), and
accepts the step if it keeps the plan feasible and adds dose (else it halves the
trust region). The sensitivities are those of the solve's first rollout, from the
belief's mean under the warm start (a chord method): each trial plan is rolled out
for its values alone (``Dynamics.rollout``, about a fifth of the cost of a
linearised rollout), and the LP of the next iteration takes the trial's values with
the first sensitivities. The plans the solver accepts are the same (measured on the
``make bench`` closed loops: the same time to the target dose, peaks within 0.006 C),
and a solve costs about half as much. The optimum rides the constraint, a vertex of
the LP, so a few iterations reach it; warm-started from the previous plan, one to
three. The trust region starts from the previous solve's (four times it, at least
0.4 C); a rejected step that changes the dose by less than 0.1 % and the violation
by less than 0.001 C ends the solve, and a plan that is off throughout and still
above the limit ends it at once (no input is lower). The model's path and its
Jacobians come in one compiled call per solve (``Dynamics.linearized_rollout``), the
sensitivities from :mod:`control.paths`, the propagated sd from
:func:`estimators.compiled.predict_variance_along`. It is checked against IPOPT on
the exact symbolic model (:mod:`control.symbolic`) in the tests, which is far slower
(measured: about 1.4 s per plan with the exact Hessian on a loaded two-core machine,
against milliseconds here).

The device is switched off for good when the belief is confident that the
estimated dose has reached ``cem_target_min`` (``mean - dose_z sd``), or, with
``measured_stop``, when a measured dose does (the necrosis feedback of the stop
rules; off by default: with the paper's +-20 % sensor error a reading reaches 70
min while the true dose is still 58-70 min, measured: 5 of 5 runs stopped short).

A solve that fails or finds no feasible plan (an infeasible start: the target too
hot to allow any heating) gives the safe input, off, for that step; it is counted,
and the next step solves again.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from control.interfaces import NO_STOP, OFF_C, ControlContext
from control.lp import DenseLP
from control.paths import block_sensitivities
from control.stop import NECROSIS, StopParams, check_horizon, check_input_range
from estimators import Gaussian, StateLayout
from estimators.compiled import predict_variance_along
from estimators.interfaces import LinearizedRollout, linearized_rollout, rollout
from plant.errors import ConfigError
from plant.protocols import DEVICE_MAX_C, DEVICE_MIN_C
from plant.validation import check_nonnegative, check_positive

__all__ = ["DOSE", "INFEASIBLE", "OK", "MPCController", "MPCParams"]

#: ``stop_reason`` when the belief is confident the target dose was delivered.
DOSE = "dose"
#: Status of a solve that gave a feasible plan, and of one that did not (off instead).
OK, INFEASIBLE = "ok", "infeasible"


@dataclass(frozen=True, slots=True, kw_only=True)
class MPCParams(StopParams):
    """Settings of :class:`MPCController`.

    Parameters
    ----------
    margin_C, z
        The constraint: predicted T + ``z`` sd <= ``T_limit_C - margin_C``.
    plan_s, block_s
        The plan's length and the length of each block of constant input.
    coast_s
        The coast after the plan over which the constraint also holds (the
        terminal condition).
    resolve_s
        Time between solves; the plan is applied in between.
    u_min_C, u_max_C
        The input's range.
    dose_z
        Stop when the estimated dose less ``dose_z`` sd reaches ``cem_target_min``.
    measured_stop
        Also stop when a measured dose reaches ``cem_target_min``.
    max_iter
        The SLP's iteration limit per solve.
    max_rollouts
        The model rollouts one solve may make (its first included): a real-time
        budget. A solve that spends it keeps its best plan so far (off, if that is
        not feasible). Measured on ``mpc-parametric`` (Table II, EKF and UKF): the
        median solve makes 2, 1 in 100 more than 30.
    """

    margin_C: float = 0.1
    z: float = 2.0
    plan_s: float = 30.0
    block_s: float = 5.0
    coast_s: float = 90.0
    resolve_s: float = 5.0
    u_min_C: float = DEVICE_MIN_C
    u_max_C: float = DEVICE_MAX_C
    dose_z: float = 2.0
    measured_stop: bool = False
    max_iter: int = 20
    max_rollouts: int = 24

    def __post_init__(self) -> None:
        super(MPCParams, self).__post_init__()
        check_nonnegative("margin_C", self.margin_C)
        check_nonnegative("z", self.z)
        check_nonnegative("dose_z", self.dose_z)
        if not isinstance(self.measured_stop, bool):
            raise ConfigError(f"measured_stop must be true or false, got {self.measured_stop!r}")
        check_horizon(self.plan_s)
        check_horizon(self.coast_s)
        check_positive("block_s", self.block_s)
        check_positive("resolve_s", self.resolve_s)
        check_input_range(self.u_min_C, self.u_max_C)
        for name in ("max_iter", "max_rollouts"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not math.isfinite(value)
                or value != int(value)
            ):
                raise ConfigError(f"{name} must be an integer, got {value!r}")
            if value < 1:
                raise ConfigError(f"{name} must be >= 1, got {value}")

    def check_time_step(self, dt_s: float) -> None:
        """Raise ConfigError unless every duration is at least one step of ``dt_s``.

        A study calls it when it is configured, before anything is written.
        """
        for name in ("plan_s", "block_s", "coast_s", "resolve_s"):
            _steps(getattr(self, name), dt_s, name)


def _steps(seconds: float, dt_s: float, name: str) -> int:
    steps = round(seconds / dt_s)
    if steps < 1:
        raise ConfigError(f"{name} must be at least one step ({dt_s:g} s), got {seconds:g}")
    return int(steps)


#: Coast segments whose maximum is one constraint of the LP.
_COAST_SEGMENTS = 3


@dataclass(frozen=True, slots=True)
class _Rollout:
    """The plan's predicted temperatures and dose, with their sensitivities to ``v``."""

    T_C: np.ndarray  # (total,) after each step
    dose_gain_min: float  # the dose the plan adds
    dT_dv: np.ndarray  # (total, B)
    dgain_dv: np.ndarray  # (B,)
    path: LinearizedRollout  # the model linearised along the plan


class _Problem:
    """The plan's structure and its rollout (see the module notes)."""

    def __init__(self, dynamics: Any, params: MPCParams, dt_s: float) -> None:
        layout = StateLayout.of(dynamics)
        self.dynamics = dynamics
        self.i_T = layout.index("T_C")
        self.i_C = layout.index("CEM_min")
        self.n = int(dynamics.dim)
        self.block = _steps(params.block_s, dt_s, "block_s")
        self.blocks = max(1, round(_steps(params.plan_s, dt_s, "plan_s") / self.block))
        self.plan_steps = self.blocks * self.block
        self.coast_steps = _steps(params.coast_s, dt_s, "coast_s")
        self.total = self.plan_steps + self.coast_steps
        #: block of each step (-1: the coast)
        self.block_of = np.full(self.total, -1)
        self.block_of[: self.plan_steps] = np.repeat(np.arange(self.blocks), self.block)
        edges = np.linspace(self.plan_steps, self.total, _COAST_SEGMENTS + 1).round().astype(int)
        self.segments = [(b * self.block, (b + 1) * self.block) for b in range(self.blocks)] + [
            (int(lo), int(hi)) for lo, hi in itertools.pairwise(edges) if hi > lo
        ]
        #: What a plan must keep to (``accept_C``) and what the solver aims for, a little
        #: lower: a plan that rides the constraint exactly would leave the next solve,
        #: from a state a rounding or a re-linearised sd away, without a feasible plan.
        self.accept_C = params.T_limit_C - params.margin_C
        self.limit_C = self.accept_C - _BACKOFF_C
        self.lo = np.full(self.blocks, params.u_min_C)
        self.hi = np.full(self.blocks, params.u_max_C)
        self._lp = DenseLP()

    def inputs(self, v: np.ndarray) -> np.ndarray:
        """The per-step inputs of the block inputs ``v``, coast included."""
        return np.concatenate([np.repeat(v, self.block), np.full(self.coast_steps, OFF_C)])

    def rollout(self, x0: np.ndarray, v: np.ndarray) -> _Rollout:
        """States from ``x0`` under ``v``, and their sensitivities (forward, with F and G)."""
        path = linearized_rollout(self.dynamics, x0, self.inputs(v))
        S = block_sensitivities(path.F, path.G, self.block_of, self.blocks)
        end = self.plan_steps
        T, gain = self._values(path.X)
        return _Rollout(T, gain, S[:, self.i_T], S[end - 1, self.i_C], path)

    def values(self, x0: np.ndarray, v: np.ndarray, lin: _Rollout) -> _Rollout:
        """The plan ``v``'s temperatures and dose (the states alone), with ``lin``'s
        sensitivities and linearisation (the chord method of the module notes)."""
        T, gain = self._values(rollout(self.dynamics, x0, self.inputs(v)))
        return _Rollout(T, gain, lin.dT_dv, lin.dgain_dv, lin.path)

    def _values(self, X: np.ndarray) -> tuple[np.ndarray, float]:
        """The temperature after each step of the path ``X`` and the dose its plan adds."""
        gain = float(X[self.plan_steps, self.i_C]) - float(X[0, self.i_C])
        return X[1:, self.i_T], gain

    def lp_step(
        self, r: _Rollout, v: np.ndarray, sd: np.ndarray, z: float, radius: float
    ) -> np.ndarray | None:
        """The LP's step ``d`` from ``v`` (None when the LP solver fails)."""
        c = r.T_C + z * sd - self.limit_C
        rows = [lo + int(np.argmax(c[lo:hi])) for lo, hi in self.segments]
        gain = r.dose_gain_min if r.dose_gain_min > 0 else 1e-300
        g = -r.dgain_dv / gain
        g_scale = max(float(np.max(np.abs(g))), 1e-300)
        # the LP in (d, slack): min g.d + cost slack, c + A d <= slack, within the box
        A = np.hstack([r.dT_dv[rows], -np.ones((len(rows), 1))])
        lo = np.append(np.maximum(self.lo - v, -radius), 0.0)
        hi = np.append(np.minimum(self.hi - v, radius), np.inf)
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(c)) and np.isfinite(g_scale)):
            return None  # a model that left its range: no step
        x = self._lp.solve(np.append(g / g_scale, _SLACK_COST), A, -c[rows], lo, hi)
        return None if x is None else x[: self.blocks]


#: Cost of the constraint's slack (per C of violation, far above any dose gradient).
_SLACK_COST = 1e4
#: Trust region at the first iteration (C) and the step below which a solve has converged.
_RADIUS_C, _CONVERGED_C = 10.0, 0.1
#: Relative gain in dose, promised by the LP, below which a feasible plan is final (and
#: with a change in violation below ``_CONVERGED_VIOLATION_C``, C, a rejected step ends
#: the solve).
_CONVERGED_GAIN, _CONVERGED_VIOLATION_C = 1e-3, 1e-3
#: The next solve's first trust region: this factor times the last one's final region,
#: at least the minimum (C).
_WARM_RADIUS_FACTOR, _WARM_RADIUS_MIN_C = 4.0, 0.4
#: Constraint violation (C) a plan may keep (rounding in the rollout).
_FEASIBLE_C = 1e-6
#: How far below the constraint the solver aims (C; see ``_Problem.limit_C``).
_BACKOFF_C = 0.02
#: Violation of the solver's limit a step may make (C): half the backoff absorbs the
#: linearisation error of a step that lands on the limit.
_STEP_TOLERANCE_C = 0.5 * _BACKOFF_C


class MPCController:
    """Nonlinear MPC of the surface temperature (see the module notes).

    Attributes
    ----------
    stop_reason
        :data:`~control.interfaces.NO_STOP`, ``"dose"`` (the estimated dose, with
        confidence) or ``"necrosis"`` (a measured dose, with ``measured_stop``).
    decision
        Diagnostics, updated at every solve: ``solves``, ``failures``,
        ``median_solve_ms``, ``worst_solve_ms``, and the last plan's first input
        ``planned_u_C`` and predicted peak ``planned_peak_C``.
    plans
        Per solve: ``(t_s, inputs (B,), predicted T (total,), sd (total,), status,
        solve_s)``.
    """

    def __init__(self, context: ControlContext, params: MPCParams) -> None:
        self.context = context
        self.params = params
        self.stop_reason = NO_STOP
        self.decision: dict[str, float] = {}
        self.plans: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, str, float]] = []
        self.failures = 0
        #: LP solves that failed inside a solve (the solve keeps its plan so far)
        self.lp_failures = 0
        self._problem = _Problem(context.dynamics, params, context.dt_s)
        self._resolve = _steps(params.resolve_s, context.dt_s, "resolve_s")
        self._plan: np.ndarray | None = None  # per-step inputs of the last good plan
        self._plan_start = 0
        # full power: at rest a plan of it is safe, and the first solve only trims it
        self._v_guess = self._problem.hi.copy()
        self._solve_s: list[float] = []
        self._radius = _RADIUS_C

    # -- the controller protocol ---------------------------------------------------
    def act(self, t_s: float, belief: Gaussian | None, y: np.ndarray) -> float:
        """Off once stopped; else the plan's input, re-planned every ``resolve_s``."""
        if self.stop_reason != NO_STOP:
            return OFF_C
        if belief is None:
            raise ConfigError("the mpc controller needs an estimator's belief")
        target = self.params.cem_target_min
        if self.params.measured_stop and target > 0 and y[0] >= target:
            self.stop_reason = NECROSIS
            return OFF_C
        i_C = self._problem.i_C
        cem_sd = math.sqrt(max(float(belief.cov[i_C, i_C]), 0.0))
        if target > 0 and float(belief.mean[i_C]) - self.params.dose_z * cem_sd >= target:
            self.stop_reason = DOSE
            return OFF_C
        k = round(t_s / self.context.dt_s)
        age = k - self._plan_start
        if self._plan is None or age >= self._resolve or age >= self._problem.plan_steps:
            self._solve(t_s, k, belief)
            age = 0
        if self._plan is None:
            return OFF_C
        return float(self._plan[age])

    # -- planning -----------------------------------------------------------------
    def _sd_along(self, belief: Gaussian, path: LinearizedRollout) -> np.ndarray:
        """sd of T after each step of a plan: the belief's covariance propagated along the
        model linearised along the plan from the belief's mean (``path``)."""
        P = np.asarray(belief.cov, dtype=np.float64)
        var = predict_variance_along(P, path.F, path.Q, self._problem.i_T)
        return np.sqrt(np.maximum(var, 0.0))

    def _solve(self, t_s: float, k: int, belief: Gaussian) -> None:
        pb = self._problem
        x0 = np.asarray(belief.mean, dtype=float)
        guess = np.clip(self._v_guess, pb.lo, pb.hi)
        if not self._solve_s:
            # Untimed: the compiled kernels and the LP solver load at their first call in
            # a process (about 0.2 s), a cost of starting up, not of a decision.
            warm = pb.values(x0, guess, pb.rollout(x0, guess))
            pb.lp_step(warm, guess, self._sd_along(belief, warm.path), self.params.z, 1.0)
        start = time.perf_counter()
        first = pb.rollout(x0, guess)
        sd = self._sd_along(belief, first.path)
        v, r, status = self._slp(x0, guess, first, sd)
        elapsed = time.perf_counter() - start
        self._solve_s.append(elapsed)
        if status == OK:
            self._plan = pb.inputs(v)
            self._plan_start = k
            # warm start: the plan shifted by the time to the next solve
            shift = min(self._resolve // pb.block, pb.blocks - 1)
            self._v_guess = np.concatenate([v[shift:], np.full(shift, v[-1])])
        else:
            self.failures += 1
            self._plan = None
            self._v_guess = pb.lo.copy()
        self.plans.append((t_s, v, r.T_C, sd, status, elapsed))
        ms = 1e3 * np.asarray(self._solve_s)
        self.decision = {
            "solves": float(ms.size),
            "failures": float(self.failures),
            "median_solve_ms": float(np.median(ms)),
            "worst_solve_ms": float(ms.max()),
            "planned_u_C": float(self._plan[0]) if self._plan is not None else OFF_C,
            "planned_peak_C": float(r.T_C.max()) if status == OK else math.nan,
        }

    def _slp(
        self, x0: np.ndarray, v: np.ndarray, r: _Rollout, sd: np.ndarray
    ) -> tuple[np.ndarray, _Rollout, str]:
        """The plan from the guess ``v`` (rolled out: ``r``): ``(v, its rollout, status)``
        (see the module notes)."""
        pb, z = self._problem, self.params.z
        radius = self._radius
        if self._violation(r, sd) > _STEP_TOLERANCE_C and np.all(v <= pb.lo):
            # off throughout and still above the limit: no input is lower, so no plan is
            # feasible (the step the LP would try only heats where it does not count)
            return v, r, INFEASIBLE
        trials = int(self.params.max_rollouts) - 1  # the guess's rollout was the first
        for _ in range(self.params.max_iter):
            if trials <= 0:
                break
            d = pb.lp_step(r, v, sd, z, radius)
            if d is None:  # the LP solver failed: keep the plan so far, if it is feasible
                self.lp_failures += 1
                break
            # converged: a small step, or a feasible plan whose LP promises almost no dose
            # (near the optimum the dose hardly depends on how the inputs share the heat,
            # and the LP swings them from vertex to vertex)
            promised = float(r.dgain_dv @ d) / max(r.dose_gain_min, 1e-300)
            if float(np.max(np.abs(d))) < _CONVERGED_C or (
                self._violation(r, sd) <= _STEP_TOLERANCE_C and promised < _CONVERGED_GAIN
            ):
                break
            while trials > 0:
                trial = np.clip(v + d, pb.lo, pb.hi)
                r_trial = pb.values(x0, trial, r)
                trials -= 1
                if self._better(r_trial, r, sd):
                    v, r = trial, r_trial
                    radius = min(2.0 * radius, _RADIUS_C)
                    break
                if self._negligible(r_trial, r, sd):
                    radius = 0.0  # a smaller step would change less still: converged
                    break
                radius = 0.5 * float(np.max(np.abs(d)))
                if radius < _CONVERGED_C:
                    break
                d = pb.lp_step(r, v, sd, z, radius)
                if d is None:
                    self.lp_failures += 1
                    radius = 0.0
                    break
            if radius < _CONVERGED_C:
                break
        # the next solve starts from this one's trust region, a little wider: near the
        # optimum the plan moves little from solve to solve, and a region that starts
        # wide is only halved back, one rejected trial at a time
        self._radius = min(max(_WARM_RADIUS_FACTOR * radius, _WARM_RADIUS_MIN_C), _RADIUS_C)
        ok = self._violation(r, sd, self._problem.accept_C) <= _FEASIBLE_C
        return v, r, OK if ok else INFEASIBLE

    def _violation(self, r: _Rollout, sd: np.ndarray, limit_C: float | None = None) -> float:
        """How far (C) the plan's predicted T + z sd exceeds the solver's limit (0: feasible)."""
        limit = self._problem.limit_C if limit_C is None else limit_C
        worst = float(np.max(r.T_C + self.params.z * sd))
        if not math.isfinite(worst):  # NaN or inf in the rollout: never feasible
            return math.inf
        return max(0.0, worst - limit)

    def _negligible(self, new: _Rollout, old: _Rollout, sd: np.ndarray) -> bool:
        """A rejected trial that changed the dose and the violation by almost nothing."""
        if not math.isfinite(new.dose_gain_min) or old.dose_gain_min <= 0:
            return False
        gain = abs(new.dose_gain_min / old.dose_gain_min - 1.0)
        worse = self._violation(new, sd) - self._violation(old, sd)
        return gain < _CONVERGED_GAIN and abs(worse) < _CONVERGED_VIOLATION_C

    def _better(self, new: _Rollout, old: _Rollout, sd: np.ndarray) -> bool:
        """A feasible plan adding more dose, or a less infeasible one."""
        tol = _STEP_TOLERANCE_C
        v_new, v_old = self._violation(new, sd), self._violation(old, sd)
        if v_new > tol or v_old > tol:
            return v_new < v_old
        return new.dose_gain_min > old.dose_gain_min
