"""Fixtures for the estimator tests: a cheap analytic thermal-dose model.

(The seeded ``rng`` fixture comes from tests/conftest.py.) ``DoseToy`` resembles the
real problem without depending on plant/nss: the temperature relaxes toward an
attenuated input, ``T' = T + dt/tau (T_b + g (u - T_b) - T)``, and the thermal dose
accumulates as ``CEM' = CEM + dt/60 R^(43 - T)`` with ``R = 0.5`` at or above 43 C and
0.25 below. ``RelativeCem`` measures the dose with relative noise and a floor near
zero, like the real sensor.
"""

from __future__ import annotations

import numpy as np
import pytest

from estimators.linear import as_input


class DoseToy:
    """2-state analytic model: x = [T_C, CEM_min], u = surface temperature in C."""

    state_names = ("T_C", "CEM_min")
    dt_s = 1.0

    def __init__(self, tau_s: float = 40.0, gain: float = 0.35, q_T: float = 0.02) -> None:
        self.tau_s, self.gain, self.q_T = tau_s, gain, q_T

    @property
    def dim(self) -> int:
        return 2

    def _rate(self, T):
        R = np.where(T >= 43.0, 0.5, 0.25)
        return R, np.power(R, 43.0 - T) * self.dt_s / 60.0

    def f(self, x, u):
        x = np.asarray(x, dtype=float)
        u = as_input(u, 1)[..., 0]
        T, cem = x[..., 0], x[..., 1]
        target = 37.0 + self.gain * (u - 37.0)
        _, inc = self._rate(T)
        T_new = T + self.dt_s / self.tau_s * (target - T)
        return np.stack(np.broadcast_arrays(T_new, cem + inc), axis=-1)

    def jacobian(self, x, u):
        x = np.asarray(x, dtype=float)
        ua = as_input(u, 1)
        batch = np.broadcast_shapes(x.shape[:-1], ua.shape[:-1])
        T = np.broadcast_to(x[..., 0], batch)
        R, inc = self._rate(T)
        a = self.dt_s / self.tau_s
        F = np.zeros((*batch, 2, 2))
        F[..., 0, 0] = 1.0 - a
        F[..., 1, 0] = -np.log(R) * inc
        F[..., 1, 1] = 1.0
        G = np.zeros((*batch, 2, 1))
        G[..., 0, 0] = a * self.gain
        return F, G

    def process_noise(self, x, u):
        x = np.asarray(x, dtype=float)
        _, inc = self._rate(x[..., 0])
        Q = np.zeros((*x.shape[:-1], 2, 2))
        Q[..., 0, 0] = self.q_T**2
        Q[..., 1, 1] = (0.05 * inc) ** 2 + 1e-8
        return Q


class RelativeCem:
    """y = CEM (1 + e), with std(e) = rel_std and a floor: R = (rel_std CEM)^2 + floor^2."""

    output_names = ("CEM_min",)

    def __init__(self, rel_std: float = 0.2 / np.sqrt(3.0), floor_min: float = 0.01) -> None:
        self.rel_std, self.floor_min = rel_std, floor_min

    def h(self, x):
        return np.asarray(x, dtype=float)[..., 1:2]

    def jacobian(self, x):
        x = np.asarray(x, dtype=float)
        H = np.zeros((*x.shape[:-1], 1, 2))
        H[..., 0, 1] = 1.0
        return H

    def noise(self, x):
        cem = np.asarray(x, dtype=float)[..., 1]
        return ((self.rel_std * cem) ** 2 + self.floor_min**2)[..., None, None]


def simulate_toy(dyn: DoseToy, meas: RelativeCem, u: np.ndarray, rng: np.random.Generator):
    """Truth and uniform relative sensing (+-0.2) for the toy; returns (x (K+1, 2), y (K,))."""
    x = np.empty((len(u) + 1, 2))
    x[0] = (37.0, 0.0)
    for k in range(len(u)):
        x[k + 1] = dyn.f(x[k], u[k])
        x[k + 1, 0] += rng.normal(0.0, dyn.q_T)
    y = x[1:, 1] * (1.0 + rng.uniform(-0.2, 0.2, len(u)))
    return x, y


@pytest.fixture
def dose_toy() -> tuple[DoseToy, RelativeCem]:
    return DoseToy(), RelativeCem()
