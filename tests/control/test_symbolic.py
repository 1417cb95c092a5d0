"""The CasADi form of the learned dynamics equals the compiled one, values and Jacobians."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from control.symbolic import as_array, casadi_step
from estimators.errors import EstimatorConfigError
from nss import load_dynamics
from studies.config import load_study
from studies.runs import run_dynamics

RTOL = 1e-10


def _joint(model: str, body: bool, shift: bool):
    """What a study's estimators run on: the model with the wrappers the studies put on it."""
    study = load_study("joint")[0]
    study = dataclasses.replace(
        study,
        model=model,
        prior=dataclasses.replace(study.prior, estimate_body_offset=body),
        measurement=dataclasses.replace(study.measurement, estimate_shift=shift),
    )
    return run_dynamics(study)


def _states(dyn, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Random states over the range a study visits, and inputs in [37, 70] C."""
    names = dyn.state_names
    X = np.zeros((count, dyn.dim))
    X[:, names.index("T_C")] = rng.uniform(36.0, 60.0, count)
    # no dose, a trace, and an ablated target
    X[:, names.index("CEM_min")] = rng.choice([0.0, 1e-4, 0.3, 40.0, 300.0], count)
    for i, name in enumerate(names):
        if name.startswith("z"):
            X[:, i] = rng.normal(0.0, 0.5, count)
        elif name in ("d_alpha", "d_R", "sensor_shift"):
            X[:, i] = rng.uniform(-0.3, 0.3, count)
        elif name == "body_offset_C":
            X[:, i] = rng.normal(0.0, 0.7, count)
    return X, rng.uniform(37.0, 70.0, count)


def _jacobians(f):
    x = ca.SX.sym("x", f.size1_in(0))
    u = ca.SX.sym("u")
    y = f(x, u)
    return ca.Function("J", [x, u], [ca.jacobian(y, x), ca.jacobian(y, u)])


def _assert_close(actual, expected, what: str) -> None:
    scale = max(1.0, float(np.max(np.abs(expected))))
    err = float(np.max(np.abs(np.asarray(actual) - np.asarray(expected)))) / scale
    assert err <= RTOL, f"{what}: relative error {err:.2e}"


CASES = [
    ("default", False, False),
    ("paper", False, False),
    ("parametric", False, False),
    ("default", True, False),
    ("parametric", True, True),
]


@pytest.mark.parametrize(("model", "body", "shift"), CASES)
def test_values_and_jacobians_equal_the_compiled_model(model, body, shift) -> None:
    dyn = _joint(model, body, shift) if (body or shift) else load_dynamics(model)
    f = casadi_step(dyn)
    J = _jacobians(f)
    X, U = _states(dyn, np.random.default_rng(7), 60)
    for x, u in zip(X, U, strict=True):
        _assert_close(as_array(f(x, u)), dyn.f(x, u), f"{model} f at {x}, {u}")
        F, G = dyn.jacobian(x, u)
        F_s, G_s = (np.asarray(a) for a in J(x, u))
        _assert_close(F_s, F, f"{model} F at {x}, {u}")
        _assert_close(G_s.ravel(), np.asarray(G).ravel(), f"{model} G at {x}, {u}")


@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_either_side_of_the_dose_breakpoint(side: float) -> None:
    """The dose's log R switches at the breakpoint: both sides, just off it."""
    dyn = _joint("parametric", body=True, shift=False)
    f = casadi_step(dyn)
    J = _jacobians(f)
    names = dyn.state_names
    x = np.zeros(dyn.dim)
    x[names.index("d_R")] = 0.1
    x[names.index("CEM_min")] = 2.0
    # find the temperature whose step-mean is the breakpoint, then step off it
    T_lo, T_hi = 40.0, 46.0
    for _ in range(60):
        x[names.index("T_C")] = 0.5 * (T_lo + T_hi)
        Tm = 0.5 * (x[names.index("T_C")] + dyn.f(x, 43.0)[names.index("T_C")])
        T_lo, T_hi = (x[0], T_hi) if Tm < 43.0 else (T_lo, x[0])
    x[names.index("T_C")] += side * 1e-3
    _assert_close(as_array(f(x, 43.0)), dyn.f(x, 43.0), "f")
    F, _ = dyn.jacobian(x, 43.0)
    _assert_close(np.asarray(J(x, 43.0)[0]), F, "F")


def test_a_rollout_over_the_paper_protocol() -> None:
    """300 steps of heating and cooling: the two models stay together."""
    dyn = _joint("parametric", body=True, shift=True)
    f = casadi_step(dyn)
    u = np.where(np.arange(300) < 100, 60.0, 37.0)
    x_np = x_ca = np.zeros(dyn.dim)
    x_np[dyn.state_names.index("T_C")] = 37.4
    x_np[dyn.state_names.index("body_offset_C")] = 0.4
    x_np[dyn.state_names.index("d_alpha")] = 0.15
    x_ca = x_np.copy()
    for k in range(300):
        x_np = dyn.f(x_np, u[k])
        x_ca = as_array(f(x_ca, u[k]))
    # the target went past the breakpoint and came back: both dose laws were used
    assert x_np[1] > 5.0
    _assert_close(x_ca, x_np, "state after 300 steps")


def test_an_unknown_model_is_one_error() -> None:
    class Opaque:
        dim = 2
        state_names = ("T_C", "CEM_min")

    with pytest.raises(EstimatorConfigError, match="no symbolic form of Opaque"):
        casadi_step(Opaque())
