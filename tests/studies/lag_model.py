"""A first-order lag model with analytic forecasts, shared by the stop-rule tests."""

from __future__ import annotations

import numpy as np


class FirstOrderLag:
    """x[k+1] = a x + (1 - a) u on the first state, the second constant; Q = diag(q, 0)."""

    state_names = ("T_C", "CEM_min")
    dim = 2

    def __init__(self, a: float = 0.9, q: float = 0.0, dt_s: float = 1.0) -> None:
        self.a, self.q, self.dt_s = a, q, dt_s

    def f(self, x, u):
        x = np.array(x, dtype=float)
        x[..., 0] = self.a * x[..., 0] + (1 - self.a) * np.asarray(u)[..., 0]
        return x

    def jacobian(self, x, u):
        F = np.broadcast_to(np.diag([self.a, 1.0]), (*np.shape(x)[:-1], 2, 2)).copy()
        G = np.zeros((*np.shape(x)[:-1], 2, 1))
        G[..., 0, 0] = 1 - self.a
        return F, G

    def process_noise(self, x, u):
        return np.broadcast_to(np.diag([self.q, 0.0]), (*np.shape(x)[:-1], 2, 2)).copy()
