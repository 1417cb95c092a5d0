"""The model-predictive controller: the analytic optimum of a linear plant, the closed loop
on the learned model without error, an infeasible start, a failing solver, bad settings."""

from __future__ import annotations

import math
from typing import ClassVar

import casadi as ca
import numpy as np
import pytest

from control import mpc as mpc_module
from control.interfaces import NO_STOP, OFF_C, ControlContext
from control.mpc import DOSE, INFEASIBLE, OK, MPCController, MPCParams
from control.registry import CONTROLLERS, make_controller
from control.symbolic import casadi_step
from estimators import Gaussian
from nss import load_dynamics
from plant.errors import ConfigError

DT_MIN = 1.0 / 60.0


class FirstOrderBody:
    """``T' = T + a (u - T)`` with the Sapareto-Dewey dose at the step's mean temperature.

    No process noise and no inertia: the peak after a switch-off is the temperature at
    the switch-off, so the optimum is to reach the limit as fast as the input allows and
    hold it there, at ``u = limit``.
    """

    state_names = ("T_C", "CEM_min")
    state_groups: ClassVar = {"physical": ("T_C", "CEM_min")}
    dt_s = 1.0
    dim = 2

    def __init__(self, a: float = 0.1) -> None:
        self.a = a

    def _rate(self, Tm: float) -> tuple[float, float]:
        log_R = math.log(0.5) if Tm >= 43.0 else math.log(0.25)
        rate = math.exp((43.0 - Tm) * log_R) * DT_MIN
        return rate, -log_R * rate

    def f(self, x, u):
        T, cem = float(x[0]), float(x[1])
        T_next = T + self.a * (float(np.asarray(u).reshape(-1)[0]) - T)
        rate, _ = self._rate(0.5 * (T + T_next))
        return np.array([T_next, cem + rate])

    def jacobian(self, x, u):
        T = float(x[0])
        T_next = T + self.a * (float(np.asarray(u).reshape(-1)[0]) - T)
        _, d_rate = self._rate(0.5 * (T + T_next))
        dTn_dT, dTn_du = 1.0 - self.a, self.a
        F = np.array([[dTn_dT, 0.0], [0.5 * d_rate * (1.0 + dTn_dT), 1.0]])
        G = np.array([[dTn_du], [0.5 * d_rate * dTn_du]])
        return F, G

    def process_noise(self, x, u):
        return np.zeros((2, 2))


def _exact(x: np.ndarray) -> Gaussian:
    return Gaussian(x, np.zeros((x.size, x.size)))


def _controller(dyn, **settings) -> MPCController:
    return MPCController(ControlContext(dt_s=1.0, steps=1500, dynamics=dyn), MPCParams(**settings))


@pytest.mark.parametrize("T0_C", [37.0, 44.0, 45.5])
def test_the_first_input_of_a_linear_plant_is_its_analytic_optimum(T0_C: float) -> None:
    """Full power until the next step would pass the limit, then the input that lands on it."""
    body = FirstOrderBody()
    c = _controller(body, plan_s=20.0, block_s=1.0, coast_s=10.0, margin_C=0.1)
    u = c.act(0.0, _exact(np.array([T0_C, 0.0])), np.array([0.0]))
    assert c.plans[-1][4] == OK
    # the solver aims a fixed backoff below T_limit - margin (see control.mpc)
    limit = 46.0 - 0.1 - mpc_module._BACKOFF_C
    expected = min(70.0, (limit - (1.0 - body.a) * T0_C) / body.a)
    assert u == pytest.approx(expected, abs=0.05)
    # and the plan rides the limit from the step it reaches it on
    T_plan = c.plans[-1][2]
    reached = int(np.argmax(T_plan >= limit - 0.01))
    assert np.all(T_plan[reached : c._problem.plan_steps] == pytest.approx(limit, abs=0.01))


def test_a_more_uncertain_belief_plans_cooler() -> None:
    body = FirstOrderBody()
    x = np.array([45.0, 0.0])
    sure = _controller(body, plan_s=10.0, block_s=1.0, coast_s=5.0)
    unsure = _controller(body, plan_s=10.0, block_s=1.0, coast_s=5.0)
    u_sure = sure.act(0.0, _exact(x), np.array([0.0]))
    u_unsure = unsure.act(0.0, Gaussian(x, np.diag([0.3**2, 0.0])), np.array([0.0]))
    # sd 0.3 C now is (1 - a) 0.3 after the step (no process noise): z = 2 of it kept
    # further from the limit
    assert u_unsure == pytest.approx(u_sure - 2.0 * (1.0 - body.a) * 0.3 / body.a, abs=0.01)


class ModelPlant:
    """The learned model as the truth: no model error, no noise."""

    def __init__(self, dyn) -> None:
        self.dyn = dyn
        self.x = dyn.rest_state()

    def step(self, u_C: float) -> np.ndarray:
        self.x = self.dyn.f(self.x, u_C)
        return self.x


def test_the_closed_loop_on_the_learned_model_ablates_without_passing_the_limit() -> None:
    dyn = load_dynamics("default")
    plant = ModelPlant(dyn)
    c = _controller(dyn)
    peak = -math.inf
    for k in range(1500):
        x = plant.x
        u = c.act(float(k), _exact(x), np.array([x[1]]))
        assert 37.0 <= u <= 70.0
        peak = max(peak, float(plant.step(u)[0]))
        if c.stop_reason != NO_STOP:
            break
    assert c.stop_reason == DOSE  # the belief is exact: its dose is the truth's
    assert plant.x[1] >= 70.0
    assert peak <= 46.0 - 0.1
    assert k < 900  # the oracle governor: 670 s on the nominal FEM tissue
    assert c.failures == 0
    assert c.decision["solves"] >= k / 5


def test_an_infeasible_start_falls_back_to_off_and_recovers() -> None:
    """A belief far above the limit: no plan keeps it; off until the target has cooled."""
    body = FirstOrderBody()
    c = _controller(body, plan_s=10.0, block_s=1.0, coast_s=5.0)
    x = np.array([48.0, 0.0])
    inputs = []
    for k in range(80):
        u = c.act(float(k), _exact(x), np.array([0.0]))
        inputs.append(u)
        x = body.f(x, u)
    limit = 46.0 - 0.1 - mpc_module._BACKOFF_C
    assert inputs[0] == OFF_C
    assert c.plans[0][4] == INFEASIBLE
    assert c.failures >= 1
    # then heating again and riding the limit: a first-order body holds at u = T
    assert inputs[-1] == pytest.approx(limit, abs=0.01)
    assert x[0] == pytest.approx(limit, abs=0.01)


def test_a_plan_off_throughout_and_above_the_limit_is_infeasible_without_an_lp(
    monkeypatch,
) -> None:
    """No input is lower than off: once off is infeasible, the solve says so at once."""
    body = FirstOrderBody()
    c = _controller(body, plan_s=10.0, block_s=1.0, coast_s=5.0)
    assert c.act(0.0, _exact(np.array([48.0, 0.0])), np.array([0.0])) == OFF_C
    calls = []
    lp_step = c._problem.lp_step
    monkeypatch.setattr(c._problem, "lp_step", lambda *a, **k: calls.append(1) or lp_step(*a))
    assert c.act(1.0, _exact(np.array([47.5, 0.0])), np.array([0.0])) == OFF_C
    assert c.plans[-1][4] == INFEASIBLE and calls == []
    # below the limit again, the solver runs and heats
    assert c.act(2.0, _exact(np.array([40.0, 0.0])), np.array([0.0])) > OFF_C
    assert calls


@pytest.mark.parametrize("budget", [1, 3])
def test_a_solve_makes_no_more_rollouts_than_its_budget(monkeypatch, budget: int) -> None:
    """From rest the first guess (full power) is cut back over several trials; with a
    budget the solve stops at it and keeps its best feasible plan so far, or is off."""
    body = FirstOrderBody()
    c = _controller(body, plan_s=10.0, block_s=1.0, coast_s=5.0, resolve_s=1.0, max_rollouts=budget)
    free = _controller(body, plan_s=10.0, block_s=1.0, coast_s=5.0, resolve_s=1.0)
    x = np.array([37.0, 0.0])
    free.act(0.0, _exact(x), np.array([0.0]))
    c.act(0.0, _exact(x), np.array([0.0]))  # the first solve warms up untimed, uncounted
    calls = []
    for ctrl in (c, free):  # a rollout with the sensitivities, or a trial's values alone
        for method in ("rollout", "values"):
            own = getattr(ctrl._problem, method)
            monkeypatch.setattr(
                ctrl._problem, method, lambda *a, r=own, k=ctrl: calls.append(k) or r(*a)
            )
    c.act(1.0, _exact(np.array([44.0, 0.0])), np.array([0.0]))
    free.act(1.0, _exact(np.array([44.0, 0.0])), np.array([0.0]))
    assert calls.count(c) <= budget < calls.count(free)
    status = c.plans[-1][4]
    assert status in (OK, INFEASIBLE)
    if status == OK:  # what it keeps is safe: its own prediction stays under the limit
        T, sd = c.plans[-1][2], c.plans[-1][3]
        assert np.all(T + 2.0 * sd <= 46.0 - 0.1 + 1e-9)


def test_a_failing_lp_solver_keeps_a_safe_plan_and_is_counted(monkeypatch) -> None:
    body = FirstOrderBody()
    c = _controller(body, plan_s=2.0, block_s=1.0, coast_s=2.0)
    monkeypatch.setattr(c._problem, "lp_step", lambda *a, **k: None)
    # the first guess, full power, is safe at rest: the solve keeps it
    assert c.act(0.0, _exact(np.array([37.0, 0.0])), np.array([0.0])) == 70.0
    assert c.lp_failures == 1 and c.failures == 0
    # from above the limit nothing is feasible: off, and a failed solve
    c2 = _controller(body, plan_s=10.0, block_s=1.0, coast_s=5.0)
    monkeypatch.setattr(c2._problem, "lp_step", lambda *a, **k: None)
    assert c2.act(0.0, _exact(np.array([48.0, 0.0])), np.array([0.0])) == OFF_C
    assert c2.failures == 1


class NaNBody(FirstOrderBody):
    """A model that leaves its range above 45 C."""

    def f(self, x, u):
        out = super().f(x, u)
        return out if out[0] < 45.0 else np.full(2, np.nan)


def test_a_model_that_returns_nan_never_crashes_a_run() -> None:
    c = _controller(NaNBody(), plan_s=10.0, block_s=1.0, coast_s=5.0)
    x = np.array([44.0, 0.0])
    for k in range(20):
        u = c.act(float(k), _exact(x), np.array([0.0]))
        assert 37.0 <= u <= 70.0
        x = FirstOrderBody().f(x, u)
    assert x[0] < 45.0 + 1e-9


def test_the_slp_plan_matches_ipopt_on_the_symbolic_model() -> None:
    """From the same belief, the plan's dose and its constraint match IPOPT's optimum of
    the same problem on the exact CasADi model (single shooting, exact Hessian)."""
    dyn = load_dynamics("default")
    x0 = dyn.rest_state()
    for _ in range(60):
        x0 = dyn.f(x0, 70.0 if x0[0] < 44.0 else 45.0)
    c = _controller(dyn, plan_s=20.0, block_s=5.0, coast_s=20.0, max_iter=40)
    pb = c._problem
    c.act(0.0, _exact(x0), np.array([0.0]))
    _, v_slp, _, sd, status, _ = c.plans[-1]
    assert status == OK
    f = casadi_step(dyn)
    v = ca.SX.sym("v", pb.blocks)
    x = ca.DM(x0)
    Ts, cem_plan = [], None
    for k, b in enumerate(pb.block_of):
        x = f(x, v[b] if b >= 0 else OFF_C)
        Ts.append(x[pb.i_T])
        if k == pb.plan_steps - 1:
            cem_plan = x[pb.i_C]
    nlp = {"x": v, "f": -ca.log(cem_plan - x0[pb.i_C]), "g": ca.vertcat(*Ts) + 2.0 * sd}
    solver = ca.nlpsol("ref", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": False})
    ref = solver(x0=v_slp, lbx=37.0, ubx=70.0, ubg=pb.limit_C)
    assert solver.stats()["success"]
    v_ref = np.asarray(ref["x"]).ravel()
    gain = lambda vv: pb.rollout(x0, vv).dose_gain_min  # noqa: E731
    # the SLP stops within its tolerances of the optimum: the same dose to 1 %
    assert gain(v_slp) >= 0.99 * gain(v_ref)
    assert np.max(pb.rollout(x0, v_slp).T_C + 2.0 * sd) <= pb.accept_C + 1e-9


@pytest.mark.parametrize("measured_stop", [False, True])
def test_a_measured_dose_stops_only_with_measured_stop(measured_stop: bool) -> None:
    body = FirstOrderBody()
    c = _controller(body, plan_s=10.0, block_s=1.0, coast_s=5.0, measured_stop=measured_stop)
    # the reading says 71 min, the belief 50 +- 1
    belief = Gaussian(np.array([45.0, 50.0]), np.diag([0.0, 1.0]))
    u = c.act(0.0, belief, np.array([71.0]))
    assert (u == OFF_C and c.stop_reason == "necrosis") if measured_stop else u > OFF_C
    # the belief confident of 70 min (72 - 2 sd) stops either way
    c2 = _controller(body, plan_s=10.0, block_s=1.0, coast_s=5.0, measured_stop=measured_stop)
    assert (
        c2.act(0.0, Gaussian(np.array([45.0, 72.0]), np.diag([0.0, 1.0])), np.array([0.0])) == OFF_C
    )
    assert c2.stop_reason == DOSE


def test_registered_with_validated_settings() -> None:
    dyn = FirstOrderBody()
    ctx = ControlContext(dt_s=1.0, steps=100, dynamics=dyn)
    assert isinstance(make_controller("mpc", ctx, {"plan_s": 10.0}), MPCController)
    assert "mpc" in CONTROLLERS.available()
    for bad, match in (
        ({"measured_stop": 1}, "measured_stop"),
        ({"u_min_C": 60.0, "u_max_C": 50.0}, "input range"),
        ({"block_s": 0.0}, "block_s"),
        ({"max_iter": 0}, "max_iter"),
        ({"max_iter": "many"}, "max_iter must be an integer"),
        ({"max_rollouts": 0}, "max_rollouts must be >= 1"),
        ({"max_rollouts": 2.5}, "max_rollouts must be an integer"),
        ({"max_rollouts": float("nan")}, "max_rollouts must be an integer"),
        ({"max_rollouts": True}, "max_rollouts must be an integer"),
        ({"z": -1.0}, "z"),
    ):
        with pytest.raises(ConfigError, match=match):
            make_controller("mpc", ctx, bad)
    with pytest.raises(ConfigError, match="at least one step"):
        make_controller("mpc", ctx, {"block_s": 0.2})
