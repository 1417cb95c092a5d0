"""Peer implementations the benchmarks time ours against, in the same process.

The issue's absolute time targets were set on a machine where filterpy's EKF over
the shipped NSS ran at :data:`FILTERPY_EKF_ISSUE_S` per step; this machine is shared
and its speed drifts by 2-4x, so a target is compared with our time scaled by the
peer's (:func:`scaled_target`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

#: filterpy's EKF per step over the shipped NSS where the issues' targets were set (s).
FILTERPY_EKF_ISSUE_S = 35e-6


def filterpy_ekf_loop(dyn: Any, meas: Any, prior: Any, u: np.ndarray, y: np.ndarray) -> Callable:
    """A run of filterpy's EKF over ``dyn`` and ``meas`` (the models' own Jacobians);
    the returned function runs all ``len(u)`` steps and returns their count."""
    from filterpy.kalman import ExtendedKalmanFilter as FilterpyEKF

    steps = len(u)

    class NonlinearEKF(FilterpyEKF):
        def predict_x(self, u=0):
            self.x = dyn.f(self.x[:, 0], u)[:, None]

    def run() -> int:
        kf = NonlinearEKF(dim_x=dyn.dim, dim_z=1)
        kf.x, kf.P = prior.mean[:, None].copy(), prior.cov.copy()
        for k in range(steps):
            x = kf.x[:, 0]
            kf.F = dyn.jacobian(x, u[k])[0]
            kf.Q = dyn.process_noise(x, u[k])
            kf.predict(u=u[k])
            xp = kf.x[:, 0]
            kf.update(
                np.array([[y[k]]]),
                HJacobian=lambda x: meas.jacobian(x[:, 0]),
                Hx=lambda x: meas.h(x[:, 0])[:, None],
                R=meas.noise(xp),
            )
        return steps

    return run


def scaled_target(target_s: float, peer_here_s: float, peer_issue_s: float) -> str:
    """The issue's target scaled by how much slower the peer runs here than it quotes.

    The issue's absolute targets come with the peer's time on the machine they were
    set on; the ratio of the peer's two times says how much slower this machine is.
    """
    f = peer_here_s / peer_issue_s
    scaled = target_s * f * 1e6
    return f"  target {target_s * 1e6:.0f} us x {f:.2f} (peer here / issue's) = {scaled:.0f} us"
