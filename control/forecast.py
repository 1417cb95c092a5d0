"""The safety stop's decisions: the paper's threshold (eq. 6) and a predictive rule.

The paper stops the ablation once the estimated temperature reaches
``T_limit - buffer``. Tissue keeps heating for 10-20 s after the switch-off
(0.6-1.2 C at 5 mm), so a threshold on the current estimate can overshoot; the
predictive rule forecasts the peak that would follow a stop and stops while that
peak is still below the limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.interfaces import OFF_C
from estimators import Dynamics, Gaussian, StateLayout
from estimators.interfaces import rollout

__all__ = ["PeakForecast", "forecast_peak", "paper_rule", "predictive_rule"]


def paper_rule(T_est_C: float, T_limit_C: float, buffer_C: float) -> bool:
    """Eq. 6 of the paper: stop when ``T_est >= T_limit - buffer``."""
    return bool(T_est_C >= T_limit_C - buffer_C)


@dataclass(frozen=True, slots=True)
class PeakForecast:
    """Forecast of the peak temperature after a stop.

    Attributes
    ----------
    mean_C, std_C
        Mean and standard deviation of the peak (C).
    time_to_peak_s
        When the mean trajectory peaks, counted from now.
    """

    mean_C: float
    std_C: float
    time_to_peak_s: float

    def upper_C(self, z: float) -> float:
        """Upper bound ``mean + z std``."""
        return self.mean_C + z * self.std_C


def _sigma_points(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Julier's symmetric sigma points (kappa = 3 - n, floored at 0), with weights."""
    n = mean.size
    kappa = max(3.0 - n, 0.0)
    jitter = 1e-12 * max(float(np.trace(cov)), 1e-12)
    L = np.linalg.cholesky((n + kappa) * (cov + jitter * np.eye(n)))
    points = np.vstack([mean, mean + L.T, mean - L.T])
    w = np.full(2 * n + 1, 1.0 / (2 * (n + kappa)))
    w[0] = kappa / (n + kappa)
    return points, w


#: Steps the sigma points are rolled out at a time before the forecast checks that
#: every one has passed its peak (after a stop at 5 mm the peak comes 10-20 s later).
_ROLLOUT_CHUNK = 32


def _passed_peak(traj: np.ndarray, continue_steps: int) -> int | None:
    """Steps to keep of the points' paths ``traj (H, P)``: up to the first step ``i``
    (from ``continue_steps + 2`` on) where every point has fallen for two steps running;
    None if there is none yet."""
    fell = np.all(traj[1:] < traj[:-1], axis=1)  # fell[i - 1]: every point fell into step i
    twice = fell[1:] & fell[:-1]  # twice[i - 2]: steps i - 1 and i
    hits = np.flatnonzero(twice[max(continue_steps, 0) :])
    return None if hits.size == 0 else int(hits[0]) + max(continue_steps, 0) + 3


def forecast_peak(
    dynamics: Dynamics,
    estimate: Gaussian,
    *,
    u_now_C: float,
    u_off_C: float = OFF_C,
    horizon_steps: int = 60,
    continue_steps: int = 1,
    state: str = "T_C",
) -> PeakForecast:
    """Forecast the peak of the temperature ``state`` if the ablation stops soon.

    The input stays at ``u_now_C`` for ``continue_steps`` steps (the stop decided
    now acts from the next step, so 1 asks "is one more step safe?"), then drops
    to ``u_off_C`` for ``horizon_steps``. The estimate's uncertainty is carried by
    sigma points through the dynamics; the model's own error by the process noise,
    accumulated linearly along the mean trajectory (the sigma points' mean). The two
    variances are added at the time of the mean peak.

    Each sigma point's path is one rollout (:func:`estimators.interfaces.rollout`:
    compiled for the learned models), in pieces of ``_ROLLOUT_CHUNK`` steps: once
    every point has fallen for two steps running the peaks are behind (conduction
    after a stop gives one peak) and the rest is not computed. The Jacobians and
    process noise along the mean path up to its peak are one batched call each.
    """
    i_T = StateLayout.of(dynamics).index(state)
    x = np.asarray(estimate.mean, dtype=float)
    points, w = _sigma_points(x, np.asarray(estimate.cov, dtype=float))
    inputs = np.array([u_now_C] * continue_steps + [u_off_C] * horizon_steps, dtype=float)
    H = inputs.size
    paths = np.empty((0, *points.shape))  # each point's states after each step: (H', P, n)
    n_done = None
    while paths.shape[0] < H and n_done is None:
        done = paths.shape[0]
        U = inputs[done : done + _ROLLOUT_CHUNK]
        piece = np.stack([rollout(dynamics, p, U)[1:] for p in points], axis=1)
        paths = np.concatenate([paths, piece])
        points = piece[-1]
        n_done = _passed_peak(paths[..., i_T], continue_steps)
    paths = paths[:n_done]  # None: the whole horizon
    traj = paths[..., i_T]
    mean_T = traj @ w
    i_peak = int(np.argmax(mean_T))
    peaks = traj.max(axis=0)
    peak_mean = float(w @ peaks)
    spread_var = float(w @ (peaks - peak_mean) ** 2)
    # The model's variance after step i_peak: P <- F P F^T + Q along the mean states
    # before each step (the estimate's mean, then the sigma points' mean after each).
    means = np.vstack([x[None, :], np.einsum("p,kpn->kn", w, paths[:i_peak])])
    u_steps = inputs[: i_peak + 1, None]
    F, _ = dynamics.jacobian(means, u_steps)
    Q = dynamics.process_noise(means, u_steps)
    P_model = np.zeros((x.size, x.size))
    for Fi, Qi in zip(np.asarray(F), np.asarray(Q), strict=True):
        P_model = Fi @ P_model @ Fi.T + Qi
    return PeakForecast(
        mean_C=peak_mean,
        std_C=float(np.sqrt(max(spread_var, 0.0) + P_model[i_T, i_T])),
        time_to_peak_s=(i_peak + 1) * dynamics.dt_s,
    )


def predictive_rule(
    dynamics: Dynamics,
    estimate: Gaussian,
    *,
    u_now_C: float,
    T_limit_C: float,
    margin_C: float = 0.0,
    z: float = 2.0,
    horizon_steps: int = 60,
) -> tuple[bool, PeakForecast]:
    """Stop when one more step at ``u_now_C`` could drive the peak to the limit.

    Returns the decision and the forecast it was based on.
    """
    fc = forecast_peak(dynamics, estimate, u_now_C=u_now_C, horizon_steps=horizon_steps)
    return bool(fc.upper_C(z) >= T_limit_C - margin_C), fc
