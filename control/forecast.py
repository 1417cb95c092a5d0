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
    accumulated linearly along the mean trajectory. The two variances are added at
    the time of the mean peak.
    """
    i_T = StateLayout.of(dynamics).index(state)
    x = np.asarray(estimate.mean, dtype=float)
    points, w = _sigma_points(x, np.asarray(estimate.cov, dtype=float))
    inputs = [u_now_C] * continue_steps + [u_off_C] * horizon_steps
    P_model = np.zeros((x.size, x.size))
    traj = np.empty((len(inputs), points.shape[0]))
    model_var = np.empty(len(inputs))
    mean_state = x
    n_done = len(inputs)
    for i, u in enumerate(inputs):
        u_arr = np.array([u])
        F, _ = dynamics.jacobian(mean_state, u_arr)
        P_model = F @ P_model @ F.T + dynamics.process_noise(mean_state, u_arr)
        points = dynamics.f(points, u_arr)
        mean_state = w @ points
        traj[i] = points[:, i_T]
        model_var[i] = P_model[i_T, i_T]
        # Conduction after a stop gives one peak: once every point has fallen for
        # two steps running, the peaks are behind us and the rest can be skipped.
        if (
            i >= continue_steps + 2
            and np.all(traj[i] < traj[i - 1])
            and np.all(traj[i - 1] < traj[i - 2])
        ):
            n_done = i + 1
            break
    traj, model_var = traj[:n_done], model_var[:n_done]
    mean_T = traj @ w
    i_peak = int(np.argmax(mean_T))
    peaks = traj.max(axis=0)
    peak_mean = float(w @ peaks)
    spread_var = float(w @ (peaks - peak_mean) ** 2)
    return PeakForecast(
        mean_C=peak_mean,
        std_C=float(np.sqrt(max(spread_var, 0.0) + model_var[i_peak])),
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
