"""The predictive stop over the exact posterior: what a calibrated belief can deliver.

The closed-loop counterpart of the ``bayes`` row (:mod:`studies.bayes`). The
controller ``bayes`` knows the plant up to the four numbers of that module's family
(``d_alpha``, ``d_R``, the sensor's ``shift``, the body offset ``delta``), with that
row's prior over them (uniform over the ranges of the study's ``[prior]``, the offset
``N(0, T_std_C^2)``), and nothing else of the truth.

Each step it conditions its grid posterior on the reading, then applies the predictive
rule of :mod:`control.stop` to the posterior's forecast: it stops when the mean plus
``z`` standard deviations of the peak at the target after one more step, then off,
reaches ``T_limit - margin``. Its dose is therefore the most a stop rule can deliver
from what the readings say, at that confidence, when its belief is exact; the
``oracle``'s is the most any stop can deliver. A filter's row between the two shows how
much of the gap is its belief.

The family is that of :mod:`studies.bayes` (FEM step responses at the target, body
offset by superposition, trapezoid CEM43), on a discrete grid:

- ``d_alpha`` on ``d_alpha_count`` equally spaced nodes of the prior's range, their
  responses the cubic spline through the study grid's FEM knots (13 by default);
- ``d_R`` on ``d_R_count`` nodes, the offset on the ``"grid"`` rule's
  ``delta_count`` cells (each weighted by its prior mass), equal weights otherwise;
- the shift integrated exactly over its uniform prior
  (:func:`studies.bayes._shift_integral`).

The sensor law is taken as Gaussian with the condition's relative variance (at least
``min_rel_std``) and the dose floor of :class:`plant.sensors.CemMeasurement`: the
noise model the estimators are given, so the row bounds a filter with the same
assumptions and no model error. A reading's latency (the ``timing`` error) is known
and applied: a late reading is conditioned on the dose at its acquisition.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from control.interfaces import OFF_C, ControlContext
from control.stop import PredictiveParams, SafetyStop
from estimators import Gaussian
from plant.dataset import PlantConfig
from plant.errors import ConfigError
from plant.registry import Registration
from plant.sensors import CemSensor
from plant.validation import check_count
from studies.bayes import (
    _LOG_CUTOFF,
    BayesGrid,
    _family_responses,
    _gaussian_terms,
    _shift_integral,
    _Stats,
)
from studies.bayes import _nodes as equal_nodes
from studies.bayes_kernels import _LOG_SQRT_2PI

__all__ = ["BAYES_STOP", "REGISTRATION", "BayesStop", "BayesStopParams", "PlantFamily"]

#: Registry name (and row label) of the controller.
BAYES_STOP = "bayes"
#: Largest grid (points over d_alpha, d_R and the offset) a run may ask for.
_MAX_POINTS = 200_000


@dataclass(frozen=True, slots=True, kw_only=True)
class PlantFamily:
    """What a controller that knows the physics up to its parameters is built from.

    Attributes
    ----------
    nominal
        The study's plant before any condition's errors.
    depth_m
        Target depth (m).
    grid
        The prior ranges, the offset's prior sd and the likelihood's guards
        (:meth:`studies.bayes.BayesGrid.for_study`).
    law
        The condition's sensor law (its random error; its shift is the unknown).
    latency_steps
        Steps by which a reading arrives after its acquisition.
    """

    nominal: PlantConfig
    depth_m: float
    grid: BayesGrid
    law: CemSensor
    latency_steps: int = 0


@dataclass(frozen=True, slots=True, kw_only=True)
class BayesStopParams(PredictiveParams):
    """The predictive rule's settings (:class:`control.stop.PredictiveParams`) and the
    grid's resolution.

    Parameters
    ----------
    d_alpha_count, d_R_count, delta_count
        Nodes of each parameter (one where its prior range has no width).
    """

    d_alpha_count: int = 25
    d_R_count: int = 13
    delta_count: int = 41

    def __post_init__(self) -> None:
        super(BayesStopParams, self).__post_init__()
        for name in ("d_alpha_count", "d_R_count", "delta_count"):
            check_count(name, getattr(self, name))
        if self.d_alpha_count * self.d_R_count * self.delta_count > _MAX_POINTS:
            raise ConfigError(
                f"the bayes stop's grid may hold at most {_MAX_POINTS} points, got "
                f"{self.d_alpha_count} x {self.d_R_count} x {self.delta_count}"
            )


def _nodes(lo: float, hi: float, count: int) -> np.ndarray:
    """``count`` equally spaced nodes from ``lo`` to ``hi``; one (the midpoint) for a
    range of no width or a count of one."""
    return equal_nodes(lo, hi, 1 if lo == hi else count)


class BayesStop(SafetyStop):
    """The predictive rule on the exact grid posterior over the plant family."""

    params: BayesStopParams

    def __init__(self, context: ControlContext, params: BayesStopParams) -> None:
        family: PlantFamily | None = context.family
        if family is None:
            raise ConfigError("the bayes stop needs the plant family (ControlContext.family)")
        super().__init__(context, params)
        nominal, grid = family.nominal, family.grid
        self._horizon = round(params.horizon_s / context.dt_s)
        length = context.steps + self._horizon + 2
        knots = grid.d_alpha_nodes
        free, unit = _family_responses(
            nominal, tuple(float(d) for d in knots), length, float(family.depth_m)
        )
        d_alphas = _nodes(*grid.d_alpha_range, params.d_alpha_count)
        if knots.size > 1:
            free = CubicSpline(knots, free, axis=0)(d_alphas)
            unit = CubicSpline(knots, unit, axis=0)(d_alphas)
        self._free, self._unit = np.asarray(free), np.asarray(unit)  # (n_a, length + 1)
        d_Rs = _nodes(*grid.d_R_range, params.d_R_count)
        self._R_high = np.array([nominal.cem.with_errors(float(d)).R_high for d in d_Rs])
        self._R_low, self._bp = nominal.cem.R_low, nominal.cem.breakpoint_C
        deltas, prior = BayesGrid(
            T_std_C=grid.T_std_C, delta_count=params.delta_count, delta_span_sd=grid.delta_span_sd
        ).delta_nodes()
        self._deltas = deltas
        self._log_prior_d = np.log(prior)
        self._shift_range = grid.shift_range
        self._sigma = max(family.law.rel_std, grid.min_rel_std)
        self._floor = grid.floor_min
        self._T_blood = nominal.tissue.T_blood_C
        self._dt_min = nominal.scheme.dt_s / 60.0
        self._latency = int(family.latency_steps)
        shape = (d_alphas.size, d_Rs.size, deltas.size)
        self._stats = {name: np.zeros(shape) for name in ("base", "A", "B", "Q")}
        self._cem = np.zeros(shape)
        # The family's dose at each step a late reading may still refer to.
        self._cem_past: collections.deque[np.ndarray] = collections.deque(
            [self._cem.copy()], maxlen=self._latency + 1
        )
        self._u: list[float] = []  # the inputs applied, u[j] during step j -> j + 1
        # sum_j (u[j] - u[j-1]) S(t - j) over the inputs applied so far, (n_a, length + 1)
        self._acc = np.zeros_like(self._free)
        self._T_now = self._temperatures(0)
        #: The posterior's share of each ``(d_alpha, delta)`` point after the last call
        #: (before any: the prior's).
        self.weights = np.outer(np.full(d_alphas.size, 1.0 / d_alphas.size), prior)
        self._belief: dict[str, list[float]] = {
            key: [] for key in ("T_mean_C", "cem_mean_min", "T_var", "cem_var", "T_cem_cov")
        }

    # ------------------------------------------------------------------ the family
    def _response(self, k: int, future_C: list[float]) -> np.ndarray:
        """Target T of every ``(d_alpha, delta)`` at steps ``k + 1 .. k + len(future)``
        under the inputs applied so far (``k`` of them), then ``future_C`` from step ``k``.

        Superposition: the applied inputs' part is accumulated as they come
        (:meth:`_apply`); the future's steps add ``du_i S(m - i)``, its few changes only.
        """
        m = len(future_C)
        steps = np.arange(k + 1, k + 1 + m)
        T37 = self._free[:, steps] + self._acc[:, steps]
        last = self._u[-1] if self._u else self._T_blood
        du = np.diff(np.array(future_C), prepend=last)  # du[i] acts from step k + i + 1
        for i in np.flatnonzero(du):
            T37[:, i:] += du[i] * self._unit[:, 1 : m - i + 1]
        body = 1.0 - self._unit[:, steps]
        return T37[:, None, :] + self._deltas[None, :, None] * body[:, None, :]

    def _temperatures(self, k: int) -> np.ndarray:
        """Target T of every ``(d_alpha, delta)`` at step ``k``, (n_a, n_d), from the
        inputs applied before it."""
        T37 = self._free[:, k] + self._acc[:, k]
        return T37[:, None] + self._deltas[None, :] * (1.0 - self._unit[:, k : k + 1])

    def _apply(self, u_C: float) -> None:
        """Record the input of the step that starts now (step ``k = len(self._u)``)."""
        k = len(self._u)
        du = u_C - (self._u[-1] if self._u else self._T_blood)
        if du != 0.0:  # it acts from step k + 1 on: S(t - k)
            self._acc[:, k + 1 :] += du * self._unit[:, 1 : self._acc.shape[1] - k]
        self._u.append(u_C)

    def _advance(self, k: int) -> None:
        """The family's T and dose at step ``k``, from the inputs up to step ``k - 1``."""
        T_prev, self._T_now = self._T_now, self._temperatures(k)
        exponent = self._bp - 0.5 * (T_prev + self._T_now)  # (n_a, n_d)
        rate = np.where(
            exponent[:, None, :] > 0.0,
            np.power(self._R_low, exponent)[:, None, :],
            np.power(self._R_high[None, :, None], exponent[:, None, :]),
        )
        self._cem = self._cem + rate * self._dt_min
        self._cem_past.append(self._cem)

    def _condition(self, y: float, lag: int) -> None:
        """Condition on a reading of the dose ``lag`` steps ago (the Gaussian law's terms
        of :mod:`studies.bayes`)."""
        if lag >= len(self._cem_past):
            return  # taken before the run began
        cem = self._cem_past[-1 - lag]
        observed = np.ones(cem.shape[-1], dtype=bool)
        terms = _gaussian_terms(cem, y, observed, self._sigma, self._floor)
        for name, value in self._stats.items():
            value += getattr(terms, name)

    def _posterior(self) -> np.ndarray:
        """The posterior's weights over ``(d_alpha, d_R, delta)``, the shift integrated.

        Only the points whose upper bound (the shift's likelihood integrated over the
        whole line, not just the prior's range; its peak for a prior of one shift) comes
        within ``exp(-_LOG_CUTOFF)`` of a weight the grid has are integrated exactly; the
        others weigh less than that relative to it (0 here), as in
        :func:`studies.bayes._weights`.
        """
        st = self._stats
        A, B = st["A"], st["B"]
        c0 = st["base"] - 0.5 * st["Q"] + self._log_prior_d[None, None, :]
        informed = A > 0.0
        Ap = np.where(informed, A, 1.0)
        lo, hi = self._shift_range
        if hi > lo:  # the Gaussian in the shift integrated over the whole line
            bound = np.where(
                informed,
                c0 + 0.5 * B * B / Ap + _LOG_SQRT_2PI - 0.5 * np.log(Ap),
                c0 + math.log(hi - lo),
            )
        else:  # one shift: the likelihood at it, at most its peak
            bound = c0 + 0.5 * B * B / Ap
        top = np.unravel_index(int(np.argmax(bound)), bound.shape)
        reached = self._log_weights(tuple(np.array([i]) for i in top))[0]
        keep = np.nonzero(bound >= reached - _LOG_CUTOFF)
        w = np.zeros(bound.shape)
        log_w = self._log_weights(keep)
        w[keep] = np.exp(log_w - log_w.max())
        return w / w.sum()

    def _log_weights(self, idx: tuple[np.ndarray, ...]) -> np.ndarray:
        """The exact log weights of the grid points ``idx`` (the shift integrated)."""
        st = self._stats
        stats = _Stats(**{name: st[name][idx] for name in ("base", "A", "B", "Q")})
        log_w, _, _ = _shift_integral(stats, self._shift_range)
        return log_w + self._log_prior_d[idx[2]]

    def _record_belief(self, w: np.ndarray) -> None:
        """The posterior's mean and covariance of (T, CEM) at the target now."""
        w_ad = w.sum(axis=1)
        T, cem = self._T_now, self._cem
        T_mean = float(np.sum(w_ad * T))
        cem_mean = float(np.sum(w * cem))
        dT = T - T_mean
        dC = cem - cem_mean
        b = self._belief
        b["T_mean_C"].append(T_mean)
        b["cem_mean_min"].append(cem_mean)
        b["T_var"].append(max(float(np.sum(w_ad * dT * dT)), 0.0))
        b["cem_var"].append(max(float(np.sum(w * dC * dC)), 0.0))
        b["T_cem_cov"].append(float(np.sum(w * dT[:, None, :] * dC)))

    def belief_series(self) -> dict[str, np.ndarray]:
        """Its belief at the target at every step so far, as a row's series.

        ``T_mean_C``, ``T_std_C``, ``cem_mean_min``, ``cem_std_min`` (K + 1,) and ``cov``
        (K + 1, 2, 2), the covariance of (T, CEM): what :mod:`studies.runs` keeps for a
        row in place of an estimator's (the posterior given the readings up to each step).
        """
        b = {key: np.array(v) for key, v in self._belief.items()}
        cov = np.empty((b["T_var"].size, 2, 2))
        # floored as a known truth's (studies.runs): a point posterior has no variance
        cov[:, 0, 0], cov[:, 1, 1] = np.maximum(b["T_var"], 1e-12), np.maximum(b["cem_var"], 1e-12)
        cov[:, 0, 1] = cov[:, 1, 0] = b["T_cem_cov"]
        return {
            "T_mean_C": b["T_mean_C"],
            "T_std_C": np.sqrt(b["T_var"]),
            "cem_mean_min": b["cem_mean_min"],
            "cem_std_min": np.sqrt(b["cem_var"]),
            "cov": cov,
        }

    # ----------------------------------------------------------------- controller
    def act(self, t_s: float, belief: Gaussian | None, y: np.ndarray) -> float:
        """Condition on the reading taken now, then the stop check (see the module).

        After the stop it goes on conditioning (off), so that its belief is the
        filtering posterior at every step of the run (:meth:`belief_series`).
        """
        k = round(t_s / self.context.dt_s)
        if k != len(self._u):
            raise ConfigError(
                f"the bayes stop is called once per step from step 0: expected step "
                f"{len(self._u)}, got {k}"
            )
        if k > 0:
            self._advance(k)
        value = float(y[0])
        if value == value:  # NaN: nothing arrived
            self._condition(value, self._latency)
        w = self._posterior()
        self.weights = w.sum(axis=1)
        self._record_belief(w)
        u = super().act(t_s, belief, y)
        self._apply(u)
        return u

    def _peak(self, k: int, u_now_C: float, continue_steps: int) -> tuple[float, float]:
        """Mean and sd of the peak after ``continue_steps`` more at ``u_now_C``, then off."""
        future = [u_now_C] * continue_steps + [OFF_C] * self._horizon
        peaks = self._response(k, future).max(axis=-1)
        w = self.weights
        mean = float(np.sum(w * peaks))
        return mean, math.sqrt(max(float(np.sum(w * (peaks - mean) ** 2)), 0.0))

    def too_hot(self, belief: Gaussian | None, u_now_C: float) -> bool:
        k = len(self._u)
        p = self.params
        mean, sd = self._peak(k, u_now_C, 1)
        stop = mean + p.z * sd >= p.T_limit_C - p.margin_C
        if stop:
            now_mean, now_sd = self._peak(k, u_now_C, 0)
            self.decision = {"forecast_peak_C": now_mean, "forecast_peak_std_C": now_sd}
        return bool(stop)


REGISTRATION = Registration(
    BAYES_STOP,
    BayesStop,
    BayesStopParams,
    "the predictive rule on the exact posterior over the plant family (the calibrated bound)",
    {"needs_estimator": False, "needs_family": True, "own_belief": True},
)
