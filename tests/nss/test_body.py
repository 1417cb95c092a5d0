"""The body offset as a state: exact for a model that is linear in temperature, and its
analytic Jacobians."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import pytest

from estimators import StateLayout
from nss import load_dynamics
from nss.body import BODY_OFFSET, BodyOffset, DoseLaw
from plant.errors import ConfigError

LAW = DoseLaw(log_R_low=np.log(0.25), log_R_high=np.log(0.5), breakpoint_C=43.0)
DT_MIN = 1.0 / 60.0


class LinearBody:
    """A first-order body at rest at ``rest_C``: ``T' = T + k (u - T) + c (rest - T)``, with
    the Sapareto-Dewey dose at the mid-step temperature, and a dose-model error ``d_R``.

    Linear in temperature, so a body at ``37 + delta`` is exactly ``rest_C = 37 + delta``.
    """

    state_names = ("T_C", "CEM_min", "d_R")
    state_groups: ClassVar = {"physical": ("T_C", "CEM_min"), "parameters": ("d_R",)}
    dt_s = 1.0
    dim = 3

    def __init__(self, rest_C: float = 37.0, k: float = 0.05, c: float = 0.02) -> None:
        self.rest_C, self.k, self.c = rest_C, k, c

    def f(self, x, u):
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        T, cem, d_R = x[..., 0], x[..., 1], x[..., 2]
        T_next = T + self.k * (u - T) + self.c * (self.rest_C - T)
        Tm = 0.5 * (T + T_next)
        rate = np.exp(LAW.exponent(Tm, d_R))
        return np.stack([T_next, cem + DT_MIN * rate, d_R], axis=-1)

    def jacobian(self, x, u):
        eps = 1e-6
        x = np.asarray(x, dtype=float)
        cols = [(self.f(x + eps * e, u) - self.f(x - eps * e, u)) / (2 * eps) for e in np.eye(3)]
        G = (self.f(x, np.asarray(u) + eps) - self.f(x, np.asarray(u) - eps)) / (2 * eps)
        return np.stack(cols, axis=-1), G[..., None]

    def process_noise(self, x, u):
        return np.broadcast_to(np.diag([1e-4, 1e-6, 0.0]), (*np.shape(x)[:-1], 3, 3)).copy()


def test_a_body_at_37_plus_delta_is_the_nominal_model_shifted_exactly() -> None:
    delta = 0.8
    body = BodyOffset(LinearBody(), LAW, walk_std=0.0)
    warm = LinearBody(rest_C=37.0 + delta)
    x = np.array([37.0 + delta, 0.0, -0.2, delta])
    y = x[:3].copy()
    u = np.r_[np.full(80, 62.0), np.full(60, 37.0)]  # heat past the breakpoint, then coast
    for uk in u:
        x, y = body.f(x, uk), warm.f(y, uk)
        np.testing.assert_allclose(x[:3], y, rtol=1e-13, atol=1e-13)
        assert x[3] == delta
    assert y[1] > 1.0  # the dose crossed the breakpoint and counted


@pytest.mark.parametrize(
    ("T_C", "delta", "u_C"),
    [(45.0, 0.7, 55.0), (42.8, 0.4, 60.0), (38.0, -0.6, 37.0), (43.3, -0.5, 41.0)],
    ids=["above", "crossing-up", "below", "crossing-down"],
)
def test_jacobians_of_the_parametric_model_with_an_offset_match_finite_differences(
    T_C: float, delta: float, u_C: float
) -> None:
    nss = load_dynamics("parametric")
    body = BodyOffset(nss, nss.dose_law, walk_std=1e-3)
    x = np.r_[nss.rest_state(), delta]
    lat, par = nss.arch.slices.latent, nss.arch.slices.parameters
    x[0], x[1] = T_C, 2.0
    x[lat] = np.linspace(0.05, -0.02, lat.stop - lat.start)
    x[par] = 0.1, -0.15
    n = body.dim
    f0, F, G = body.f_and_jacobian(x, u_C)
    eps = 1e-6
    F_fd = np.column_stack(
        [(body.f(x + eps * e, u_C) - body.f(x - eps * e, u_C)) / (2 * eps) for e in np.eye(n)]
    )
    G_fd = (body.f(x, u_C + eps) - body.f(x, u_C - eps)) / (2 * eps)
    np.testing.assert_allclose(f0, body.f(x, u_C), rtol=0, atol=0)
    np.testing.assert_allclose(F, F_fd, atol=1e-7)
    np.testing.assert_allclose(G[:, 0], G_fd, atol=1e-7)
    fx, F2, Q = body.linearize(x, u_C)
    np.testing.assert_array_equal(fx, f0)
    np.testing.assert_array_equal(F2, F)
    np.testing.assert_allclose(Q, body.process_noise(x, u_C), rtol=1e-15, atol=0)
    assert Q[n - 1, n - 1] == pytest.approx(1e-6) and not Q[n - 1, : n - 1].any()


def test_batches_equal_single_states_and_delta_zero_is_the_base() -> None:
    nss = load_dynamics("parametric")
    body = BodyOffset(nss, nss.dose_law, walk_std=0.0)
    rng = np.random.default_rng(0)
    X = np.tile(np.r_[nss.rest_state(), 0.0], (5, 1))
    X[:, 0] += rng.uniform(0.0, 9.0, 5)
    X[:, 1] = rng.uniform(0.0, 3.0, 5)
    n = body.dim
    X[:, n - 1] = rng.normal(0.0, 0.5, 5)
    U = rng.uniform(37.0, 70.0, 5)
    fb, Fb, Gb = body.f_and_jacobian(X, U)
    fl, Fl, Ql = body.linearize(X, U[:, None])
    np.testing.assert_allclose(Fl, Fb, rtol=1e-14, atol=1e-15)
    for i in range(5):
        f1, F1, G1 = body.f_and_jacobian(X[i], U[i])
        np.testing.assert_allclose(fb[i], f1, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(Fb[i], F1, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Gb[i], G1, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Ql[i], body.process_noise(X[i], U[i]), rtol=1e-12, atol=0)
    np.testing.assert_allclose(fl, fb, rtol=1e-14, atol=1e-15)
    X[:, n - 1] = 0.0
    np.testing.assert_allclose(
        body.f(X, U)[:, : n - 1], nss.f(X[:, : n - 1], U), rtol=1e-14, atol=1e-15
    )


def test_the_state_is_named_among_the_parameters_and_bad_settings_are_one_error() -> None:
    nss = load_dynamics("parametric")
    body = BodyOffset(nss, nss.dose_law)
    layout = StateLayout.of(body)
    assert layout.group("parameters") == ("d_alpha", "d_R", BODY_OFFSET)
    with pytest.raises(ConfigError, match="walk_std"):
        BodyOffset(nss, nss.dose_law, walk_std=-1.0)
    with pytest.raises(ConfigError, match="already has"):
        BodyOffset(body, nss.dose_law)
