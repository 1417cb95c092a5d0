"""The compiled path of a plan (``linearized_rollout``) equals the one-step methods, step
by step, for the learned models and every wrapper the studies put around them."""

from __future__ import annotations

import numpy as np
import pytest

import nss
from estimators.augment import ConstantStates
from estimators.interfaces import (
    LinearizedRollout,
    linearized_rollout,
    rollout,
    rollout_by_steps,
)
from nss.body import BODY_OFFSET, BodyOffset
from studies.wiring import InflatedNoise, with_sensor_shift

#: A plan as the MPC rolls it out: heating in blocks, then the coast, off.
U_PLAN = np.r_[np.full(10, 62.0), np.full(10, 70.0), np.full(10, 55.0), np.full(40, 37.0)]


def _start(dyn) -> np.ndarray:
    x = np.zeros(dyn.dim)
    names = tuple(dyn.state_names)
    x[names.index("T_C")] = 41.5
    x[names.index("CEM_min")] = 0.8
    for name, value in (("d_alpha", 0.15), ("d_R", -0.1), (BODY_OFFSET, 0.4)):
        if name in names:
            x[names.index(name)] = value
    return x


def _assert_equal_paths(got: LinearizedRollout, ref: LinearizedRollout) -> None:
    for key, a, b in zip("XFGQ", got, ref, strict=True):
        assert a.dtype == np.float64 and a.shape == b.shape, key
        if key == "Q":  # the kernels' Q is the formula's, to rounding
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-20, err_msg=key)
        else:  # the same arithmetic: bit for bit
            np.testing.assert_array_equal(a, b, err_msg=key)


def _chain(name: str):
    """The dynamics a study's estimators assume (studies.runs.run_dynamics's nesting)."""
    base = nss.load_dynamics(name)
    body = BodyOffset(base, base.dose_law, 1e-4)
    return with_sensor_shift(InflatedNoise(body, 1.3, 0.002), 1e-4)


@pytest.mark.parametrize(
    "build",
    [
        pytest.param(lambda: nss.load_dynamics("default"), id="default"),
        pytest.param(lambda: nss.load_dynamics("parametric"), id="parametric"),
        pytest.param(
            lambda: (d := nss.load_dynamics("parametric"), BodyOffset(d, d.dose_law, 1e-4))[1],
            id="parametric+body",
        ),
        pytest.param(lambda: _chain("parametric"), id="studies-chain"),
        pytest.param(
            lambda: ConstantStates(nss.load_dynamics("default"), ("g1", "g2"), 0.01),
            id="constants",
        ),
    ],
)
def test_the_compiled_path_equals_the_steps(build) -> None:
    dyn = build()
    x0 = _start(dyn)
    got = linearized_rollout(dyn, x0, U_PLAN)
    _assert_equal_paths(got, rollout_by_steps(dyn, x0, U_PLAN))
    assert got.X.shape == (U_PLAN.size + 1, dyn.dim)
    np.testing.assert_array_equal(got.X[0], x0)
    # the caller's start is not written into
    np.testing.assert_array_equal(x0, _start(dyn))


@pytest.mark.parametrize(
    "build",
    [
        pytest.param(lambda: nss.load_dynamics("default"), id="default"),
        pytest.param(lambda: _chain("parametric"), id="studies-chain"),
        pytest.param(lambda: _chain("default"), id="studies-chain-default"),
        pytest.param(
            lambda: ConstantStates(nss.load_dynamics("default"), ("g1", "g2"), 0.01),
            id="constants",
        ),
        pytest.param(lambda: _body_over_plain("parametric"), id="body-over-plain"),
        pytest.param(lambda: _PlainModel(nss.load_dynamics("parametric")), id="plain"),
    ],
)
def test_the_states_alone_are_the_paths_states(build) -> None:
    """``rollout`` (a planner's trial plans) is the ``X`` of ``linearized_rollout``, bit for bit."""
    dyn = build()
    x0 = _start(dyn)
    X = rollout(dyn, x0, U_PLAN)
    assert X.dtype == np.float64
    np.testing.assert_array_equal(X, linearized_rollout(dyn, x0, U_PLAN).X)
    np.testing.assert_array_equal(x0, _start(dyn))


def test_the_inputs_as_a_column_are_the_same_plan() -> None:
    dyn = _chain("parametric")
    x0 = _start(dyn)
    a = linearized_rollout(dyn, x0, U_PLAN)
    b = linearized_rollout(dyn, x0, U_PLAN[:, None])
    for p, q in zip(a, b, strict=True):
        np.testing.assert_array_equal(p, q)


def test_the_path_is_the_models_own_f_and_its_jacobians_are_right() -> None:
    """X follows f; F and G agree with central differences of one step of f."""
    dyn = _chain("parametric")
    x0 = _start(dyn)
    path = linearized_rollout(dyn, x0, U_PLAN[:5])
    x = x0.copy()
    for k in range(5):
        x = dyn.f(x, np.array([U_PLAN[k]]))
        np.testing.assert_array_equal(path.X[k + 1], x)
    k, h = 3, 1e-6
    xk, uk = path.X[k], U_PLAN[k]
    F_fd = np.empty((dyn.dim, dyn.dim))
    for j in range(dyn.dim):
        e = np.zeros(dyn.dim)
        e[j] = h
        F_fd[:, j] = (dyn.f(xk + e, np.array([uk])) - dyn.f(xk - e, np.array([uk]))) / (2 * h)
    G_fd = (dyn.f(xk, np.array([uk + h])) - dyn.f(xk, np.array([uk - h]))) / (2 * h)
    np.testing.assert_allclose(path.F[k], F_fd, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(path.G[k, :, 0], G_fd, rtol=1e-5, atol=1e-7)


class _PlainModel:
    """A learned model seen only through the protocol (no compiled path)."""

    def __init__(self, base) -> None:
        self._base = base
        self.state_names = base.state_names
        self.state_groups = base.state_groups
        self.dt_s = base.dt_s
        self.dim = base.dim

    def f(self, x, u):
        return self._base.f(x, u)

    def f_and_jacobian(self, x, u):
        return self._base.f_and_jacobian(x, u)

    def jacobian(self, x, u):
        return self._base.jacobian(x, u)

    def process_noise(self, x, u):
        return self._base.process_noise(x, u)


def _body_over_plain(name: str) -> BodyOffset:
    base = nss.load_dynamics(name)
    return BodyOffset(_PlainModel(base), base.dose_law, 1e-4)


def test_a_body_over_a_model_without_the_compiled_path_steps() -> None:
    base = nss.load_dynamics("parametric")
    compiled = BodyOffset(base, base.dose_law, 1e-4)
    plain = BodyOffset(_PlainModel(base), base.dose_law, 1e-4)
    x0 = _start(compiled)
    _assert_equal_paths(
        linearized_rollout(plain, x0, U_PLAN), linearized_rollout(compiled, x0, U_PLAN)
    )


@pytest.mark.parametrize("bad", [np.zeros((3, 2)), np.zeros((2, 2, 1))])
def test_inputs_of_another_shape_are_refused(bad) -> None:
    dyn = nss.load_dynamics("default")
    with pytest.raises(ValueError, match="u_C must have shape"):
        dyn.linearized_rollout(dyn.rest_state(), bad)
    with pytest.raises(ValueError, match="x0 must have shape"):
        dyn.linearized_rollout(np.zeros(dyn.dim + 1), U_PLAN)
