"""The exact Bayesian reference: the grid posterior over the physics plant family.

Not an estimator of the learned model, but the posterior an observer would hold
who knew the plant up to four numbers:

- ``d_alpha``: relative error of the thermal diffusivity (:class:`~plant.error_models.Diffusivity`);
- ``d_R``: relative error of CEM43's ``R_high`` (:class:`~plant.error_models.DoseConstant`);
- ``shift``: the sensor's constant relative bias (:class:`~plant.error_models.SensorShift`);
- ``delta``: the body temperature's offset from the nominal 37 C (initial field,
  blood, and any edge held at body temperature, all at ``T_b + delta``).

``d_alpha``, ``d_R`` and ``shift`` have uniform priors on their ranges, discretised
as ``count`` equally spaced nodes from end to end with equal weights (a discrete
uniform prior). The defaults, 13 nodes on +-30 %, +-30 % and +-60 %, step by 5 %,
5 % and 10 %: every error of the presets' conditions is a node, and an odd count
puts a node on 0. ``delta`` has the Gaussian
prior ``N(0, T_std_C^2)`` of the studies' ``[prior] T_std_C``. The posterior is
exact on that grid: every grid point's plant is the FEM plant (through its step
responses), its dose the trapezoid CEM43 of :class:`plant.target.TargetPlant`,
and its likelihood the condition's true sensor law.

The body offset
---------------
The plant is linear, so a body at ``T_b + delta`` with surface input ``u`` is
``T = delta + T_37(u - delta) = T_37(u) + delta (1 - S(t))`` exactly, with ``T_37``
the nominal-body response and ``S`` the unit-step response at the target. One FEM
solve per ``d_alpha`` node then gives every ``(d_alpha, delta)`` trajectory.

``delta`` is integrated on nodes: by default (``delta_rule="grid"``) a regular
grid of ``delta_count`` cell midpoints over ``+-delta_span_sd`` prior standard
deviations, each weighted by the prior mass of its cell (renormalised over the
span; 21 nodes over +-4 sd are 0.19 C apart for the default 0.5 C); or
``delta_rule="hermite"``, Gauss-Hermite nodes of the prior. The default is the
grid: Gauss-Hermite quadrature is exact for integrands smooth at the prior's
scale, but after a few tens of dose readings the likelihood in ``delta`` is far
narrower than the prior, and then only the nodes' spacing where it peaks
matters; the grid's is uniform, the Hermite nodes' widens away from 0. (For a
body at exactly 37 C, a node of both rules with an odd count, the two were
measured to agree.)

The likelihood
--------------
The sensor reports ``y = CEM (1 + shift + e)`` (NaN when dropped: a dropout
contributes nothing). The law of ``e`` is the condition's, with two guards that
keep every likelihood finite:

- a minimum relative noise: the relative standard deviation used is
  ``sigma = max(r / sqrt(3), min_rel_std)``; a noise-free sensor (``r = 0``)
  would make the likelihood a delta that no grid point meets exactly;
- a dose floor: the error scales with ``h = sqrt(CEM^2 + floor_min^2)`` instead of
  ``CEM``, as in the estimators' :class:`~plant.sensors.CemMeasurement`
  (``R = rel_std^2 (CEM^2 + floor^2)``), so the readings near ``CEM = 0`` are not
  trusted absolutely.

Then ``"gaussian"``: ``y ~ N(CEM (1 + shift), (sigma h)^2)``; ``"uniform"``: ``y``
uniform within ``+-sqrt(3) sigma h`` of ``CEM (1 + shift)`` (density
``1 / (2 sqrt(3) sigma h)``, zero outside). Under the uniform law a coarse grid
can leave no grid point consistent with every reading so far; from that step on
(the consistent set only shrinks) the posterior is that of the Gaussian law of
equal variance. Such steps are flagged (:attr:`BayesPosterior.fallback`) and
counted, and no posterior is ever NaN.

Computation
-----------
Log-likelihoods accumulate over time as cumulative sums of sufficient statistics
per ``(d_alpha, d_R, delta)`` grid point: for the Gaussian law the log-likelihood
is a quadratic in ``shift`` (``y_k - CEM_k (1 + s)`` is linear in ``s``), for
the uniform law a sum of log densities times the indicator of ``s`` lying in an
interval (the running intersection of each reading's interval). Each step's
weights are normalised by log-sum-exp, and the posterior moments of ``T``, the
dose and each parameter are those of the mixture.

Accuracy
--------
The posterior is exact for the grid's discrete prior. A truth on the nodes (the
presets' conditions: errors at multiples of 5 % or 10 %, the body at 37 C) is
pinned down once the dose grows (on the presets' 2D plant the grid puts all
weight on it within about 80 s under a uniform random +-20 %); a truth between nodes is
not in the family, and once the data resolve the gap the posterior settles on
a neighbouring node with a band far too narrow to cover it (measured: d_alpha =
+0.125 between nodes 0.10 and 0.15 covers 30-65 % of the samples before 300 s).
Finer grids shrink the gap at a cost linear in each count.

The family holds the condition's truth only for these error models (and random
noise and dropout); a condition with other error models, or with errors outside
the grid's ranges, is outside it, and the reference is then that of a
misspecified model.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.polynomial.hermite_e import hermegauss
from scipy.interpolate import CubicSpline
from scipy.special import ndtr

from plant.dataset import PlantConfig
from plant.error_models import Diffusivity, apply_errors, build_plant
from plant.errors import ConfigError, DataError
from plant.sensors import NOISE_LAWS, CemSensor
from plant.target import plant_responses
from plant.tissue import BRAIN
from plant.validation import check_count, check_finite, check_positive, check_std
from studies.config import Condition, StudyConfig

__all__ = [
    "DELTA_RULES",
    "BayesGrid",
    "BayesPosterior",
    "condition_posterior",
    "family_doses",
    "family_temperatures",
    "grid_posterior",
    "nominal_plant",
]

#: How the body-temperature offset is integrated.
DELTA_RULES = ("grid", "hermite")
#: Largest count of nodes along one axis (a bound on memory, not a recommendation).
_MAX_NODES = 1001
#: Grid points whose weight is below exp(-_LOG_CUTOFF) of a step's largest are
#: skipped: a million of them change a sum by 1e-20 relative.
_LOG_CUTOFF = 60.0


def _check_range(name: str, value: object, count: int, lower: float) -> tuple[float, float]:
    if not isinstance(value, tuple | list) or len(value) != 2:
        raise ConfigError(f"BayesGrid {name} must be a pair (low, high), got {value!r}")
    lo = check_finite(f"BayesGrid {name} low", value[0])
    hi = check_finite(f"BayesGrid {name} high", value[1])
    if not lo <= hi:
        raise ConfigError(f"BayesGrid {name} must have low <= high, got ({lo:g}, {hi:g})")
    if lo == hi and count != 1:
        raise ConfigError(f"BayesGrid {name} of zero width takes a count of 1, got {count}")
    if not lo > lower:
        raise ConfigError(f"BayesGrid {name} must lie above {lower:g}, got low {lo:g}")
    return lo, hi


def _nodes(lo: float, hi: float, count: int) -> np.ndarray:
    """``count`` equally spaced nodes from ``lo`` to ``hi`` (the midpoint for one)."""
    if count == 1:
        return np.array([0.5 * (lo + hi)])
    return np.linspace(lo, hi, count)


@dataclass(frozen=True, slots=True, kw_only=True)
class BayesGrid:
    """The prior over the plant family, its discretisation and the likelihood's guards.

    Parameters
    ----------
    d_alpha_range, d_alpha_count
        Uniform prior of the diffusivity error and its count of equally spaced
        nodes (both ends included); each node costs one FEM solve (memoised).
    d_R_range, d_R_count
        Uniform prior of the dose-constant error (``R_high (1 + d_R)`` must stay
        in (0, 1) for the nominal plant; checked by :func:`grid_posterior`).
    shift_range, shift_count
        Uniform prior of the sensor's relative shift.
    T_std_C
        Prior standard deviation of the body-temperature offset (C); 0 knows it.
    delta_rule
        ``"grid"`` (cell midpoints over ``+-delta_span_sd`` sd, weighted by the
        prior mass of each cell) or ``"hermite"`` (Gauss-Hermite nodes).
    delta_count
        Nodes of the offset.
    delta_span_sd
        Half-width of the ``"grid"`` rule, in prior standard deviations.
    min_rel_std
        Smallest relative noise standard deviation the likelihood uses; the
        default is that of :meth:`plant.sensors.CemMeasurement.for_sensor`.
    floor_min
        Dose (min) below which the noise stops shrinking (as ``CemMeasurement``'s).
    """

    d_alpha_range: tuple[float, float] = (-0.3, 0.3)
    d_alpha_count: int = 13
    d_R_range: tuple[float, float] = (-0.3, 0.3)
    d_R_count: int = 13
    shift_range: tuple[float, float] = (-0.6, 0.6)
    shift_count: int = 13
    T_std_C: float = 0.5
    delta_rule: str = "grid"
    delta_count: int = 21
    delta_span_sd: float = 4.0
    min_rel_std: float = 0.02
    floor_min: float = 0.005

    def __post_init__(self) -> None:
        for name, lower in (("d_alpha", -1.0), ("d_R", -1.0), ("shift", -1.0)):
            count = check_count(
                f"BayesGrid {name}_count", getattr(self, f"{name}_count"), maximum=_MAX_NODES
            )
            lo, hi = _check_range(f"{name}_range", getattr(self, f"{name}_range"), count, lower)
            object.__setattr__(self, f"{name}_range", (lo, hi))
        check_std("BayesGrid T_std_C", self.T_std_C)
        if self.delta_rule not in DELTA_RULES:
            raise ConfigError(
                f"BayesGrid delta_rule must be 'grid' or 'hermite', got {self.delta_rule!r}"
            )
        check_count("BayesGrid delta_count", self.delta_count, maximum=_MAX_NODES)
        check_positive("BayesGrid delta_span_sd", self.delta_span_sd)
        check_positive("BayesGrid min_rel_std", self.min_rel_std)
        check_positive("BayesGrid floor_min", self.floor_min)

    @classmethod
    def for_study(cls, study: StudyConfig, **overrides: object) -> BayesGrid:
        """The default grid with the study's ``[prior] T_std_C`` and ``[measurement] floor_min``."""
        settings: dict[str, object] = {
            "T_std_C": study.prior.T_std_C,
            "floor_min": study.measurement.floor_min,
        }
        settings.update(overrides)
        return cls(**settings)  # type: ignore[arg-type]

    @property
    def d_alpha_nodes(self) -> np.ndarray:
        """Nodes of ``d_alpha`` (equal prior weights)."""
        return _nodes(*self.d_alpha_range, self.d_alpha_count)

    @property
    def d_R_nodes(self) -> np.ndarray:
        """Nodes of ``d_R`` (equal prior weights)."""
        return _nodes(*self.d_R_range, self.d_R_count)

    @property
    def shift_nodes(self) -> np.ndarray:
        """Nodes of ``shift`` (equal prior weights)."""
        return _nodes(*self.shift_range, self.shift_count)

    def delta_nodes(self) -> tuple[np.ndarray, np.ndarray]:
        """Nodes of the body offset (C) and their prior weights (summing to 1)."""
        sd, n = self.T_std_C, self.delta_count
        if sd == 0.0 or n == 1:
            return np.zeros(1), np.ones(1)
        if self.delta_rule == "hermite":
            x, w = hermegauss(n)
            return sd * x, w / w.sum()
        edges = np.linspace(-self.delta_span_sd, self.delta_span_sd, n + 1)
        mass = np.diff(ndtr(edges))
        return sd * 0.5 * (edges[1:] + edges[:-1]), mass / mass.sum()

    @property
    def size(self) -> int:
        """Grid points in all."""
        n_delta = 1 if self.T_std_C == 0.0 else self.delta_count
        return self.d_alpha_count * self.d_R_count * self.shift_count * n_delta


@dataclass(frozen=True, slots=True)
class BayesPosterior:
    """Filtering posterior moments at every step (given the readings up to it).

    Attributes
    ----------
    T_mean_C, T_std_C
        Temperature at the target depth (C), shape (K + 1,).
    cem_mean_min, cem_std_min
        CEM43 at the target depth (min).
    d_alpha_mean, d_alpha_std, d_R_mean, d_R_std, shift_mean, shift_std
        The plant and sensor parameters.
    delta_mean_C, delta_std_C
        The body-temperature offset (C).
    fallback
        Steps whose posterior is that of the Gaussian law of equal variance
        because no grid point was consistent with the uniform law (bool).
    """

    T_mean_C: np.ndarray
    T_std_C: np.ndarray
    cem_mean_min: np.ndarray
    cem_std_min: np.ndarray
    d_alpha_mean: np.ndarray
    d_alpha_std: np.ndarray
    d_R_mean: np.ndarray
    d_R_std: np.ndarray
    shift_mean: np.ndarray
    shift_std: np.ndarray
    delta_mean_C: np.ndarray
    delta_std_C: np.ndarray
    fallback: np.ndarray

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            arr = np.array(getattr(self, name))
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_fallback(self) -> int:
        """Steps that fell back to the Gaussian law."""
        return int(np.count_nonzero(self.fallback))


@functools.lru_cache(maxsize=8)
def _family_responses(
    nominal: PlantConfig, d_alphas: tuple[float, ...], steps: int, depth_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Free and unit-step responses at the target of each ``d_alpha`` node, (n_a, K + 1)."""
    free, unit = [], []
    for d in d_alphas:
        f, s = plant_responses(Diffusivity(d).plant(nominal), steps, (depth_m,))
        free.append(f[:, 0])
        unit.append(s[:, 0])
    out = np.array(free), np.array(unit)
    for arr in out:
        arr.setflags(write=False)
    return out


def _nominal_body(
    nominal: PlantConfig, depth_m: float, u: np.ndarray, d_alphas: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``T_37(u)`` and the unit-step response ``S`` of each ``d_alpha``, (n_a, K + 1)."""
    K = u.size - 1
    free, unit = _family_responses(nominal, tuple(float(d) for d in d_alphas), K, float(depth_m))
    du = np.diff(u[:K], prepend=nominal.tissue.T_blood_C)  # du[j] = u[j] - u[j-1]
    # T_37[k] = free[k] + sum_{j<k} du[j] unit[k - j]  (unit[0] = 0)
    return free + np.array([np.convolve(du, s)[: K + 1] for s in unit]), unit


def _interpolants(
    nominal: PlantConfig, depth_m: float, u: np.ndarray, knots: np.ndarray
) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
    """``T_37`` and ``S`` as functions of ``d_alpha``: cubic splines through FEM knots.

    The not-a-knot cubic spline through the knots' responses (one FEM solve per
    knot, memoised); a single knot gives constants. ``T_37`` is linear in the
    unit-step response, so interpolating it is interpolating the responses.
    """
    T37, unit = _nominal_body(nominal, depth_m, u, knots)
    if knots.size == 1:
        return (
            lambda d: np.repeat(T37, np.size(d), axis=0),
            lambda d: np.repeat(unit, np.size(d), axis=0),
        )
    return CubicSpline(knots, T37, axis=0), CubicSpline(knots, unit, axis=0)


def family_temperatures(
    nominal: PlantConfig,
    depth_m: float,
    u_C: np.ndarray,
    d_alphas: np.ndarray,
    deltas_C: np.ndarray,
    knots: np.ndarray | None = None,
) -> np.ndarray:
    """Target temperatures of every ``(d_alpha, delta)`` plant under the inputs ``u_C``.

    Parameters
    ----------
    nominal
        The nominal plant (no errors applied; body at its ``T_blood_C``).
    depth_m
        Target depth (m).
    u_C
        Inputs (C), shape (K + 1,); ``u_C[k]`` acts during step k -> k+1 (the
        last one acts after the last sample and is not used).
    d_alphas, deltas_C
        Diffusivity errors and body offsets (C).
    knots
        ``None``: one FEM step response per ``d_alpha``. Otherwise increasing
        ``d_alpha`` knots spanning ``d_alphas``: the responses are the cubic
        spline through the knots' (what the continuous posterior uses).

    Returns
    -------
    numpy.ndarray
        Temperatures (C), shape (len(d_alphas), len(deltas_C), K + 1):
        ``T_37(u) + delta (1 - S)`` from the step responses of each ``d_alpha``.
    """
    u = np.asarray(u_C, dtype=float)
    d_alphas = np.asarray(d_alphas, dtype=float)
    if knots is None:
        T37, unit = _nominal_body(nominal, depth_m, u, d_alphas)
    else:
        f_T, f_S = _interpolants(nominal, depth_m, u, np.asarray(knots, dtype=float))
        T37, unit = f_T(d_alphas), f_S(d_alphas)
    deltas = np.asarray(deltas_C, dtype=float)
    return T37[:, None, :] + deltas[None, :, None] * (1.0 - unit[:, None, :])


def family_doses(
    T_C: np.ndarray, dt_s: float, R_high: np.ndarray, nominal: PlantConfig
) -> np.ndarray:
    """Cumulative trapezoid CEM43 (min) of temperature series under several ``R_high``.

    The arithmetic of :class:`plant.target.TargetPlant`: the step's mean is
    ``0.5 (T_k + T_{k+1})``, its increment ``R^(43 - mean) dt / 60`` (numpy's
    array power, as :func:`plant.dose.cem43_increment_scalar`), summed in order.

    Parameters
    ----------
    T_C
        Temperatures (C), shape (n_a, n_d, K + 1).
    dt_s
        Step (s).
    R_high
        Bases at or above the breakpoint, shape (n_R,).
    nominal
        Plant whose ``R_low`` and breakpoint apply.

    Returns
    -------
    numpy.ndarray
        CEM43 (min), shape (n_a, n_R, n_d, K + 1); index 0 is 0.
    """
    T = np.asarray(T_C, dtype=float)
    R_high = np.asarray(R_high, dtype=float)
    bp, R_low = nominal.cem.breakpoint_C, nominal.cem.R_low
    exponent = bp - 0.5 * (T[..., :-1] + T[..., 1:])  # 43 - the step's mean, (n_a, n_d, K)
    # Below the breakpoint the rate does not depend on R_high: one power for every d_R.
    rate = np.repeat(np.power(R_low, exponent)[:, None], R_high.size, axis=1)
    a, d, k = np.nonzero(exponent <= 0.0)  # mean >= bp
    rate[a, :, d, k] = np.power(R_high[None, :], exponent[a, d, k][:, None])
    rate *= dt_s / 60.0
    out = np.zeros((*rate.shape[:-1], T.shape[-1]))
    np.cumsum(rate, axis=-1, out=out[..., 1:])
    return out


@dataclass(frozen=True, slots=True)
class _Stats:
    """Cumulative sufficient statistics per (d_alpha, d_R, delta) grid point and step."""

    base: np.ndarray  # sum of the log densities that do not depend on the shift
    A: np.ndarray | None = None  # Gaussian: log L = base - (Q - 2 B s + A s^2) / 2
    B: np.ndarray | None = None
    Q: np.ndarray | None = None
    lo: np.ndarray | None = None  # uniform: L > 0 only for lo <= s <= hi
    hi: np.ndarray | None = None


def _gaussian_terms(
    cem: np.ndarray, y: np.ndarray, obs: np.ndarray, sigma: float, floor: float
) -> _Stats:
    """Gaussian law, each reading's terms: ``log L(s) = base - (Q - 2 B s + A s^2) / 2``."""
    V = cem * cem
    V += floor * floor
    V *= sigma * sigma
    log_norm = np.log(V)
    log_norm += math.log(2.0 * math.pi)
    log_norm *= -0.5
    log_norm[..., ~obs] = 0.0  # a dropout contributes nothing
    w = np.reciprocal(V, out=V)  # 1 / V
    w[..., ~obs] = 0.0
    r = y - cem  # the residual at s = 0
    wc = w * cem
    A = wc * cem
    B = wc * r
    w *= r
    w *= r  # Q's terms
    return _Stats(base=log_norm, A=A, B=B, Q=w)


def _uniform_terms(
    cem: np.ndarray,
    y: np.ndarray,
    obs: np.ndarray,
    sigma: float,
    floor: float,
    positive: bool = False,
) -> _Stats:
    """Uniform law, each reading's terms: ``log L(s) = base`` for ``lo <= s <= hi``.

    ``positive`` promises no dose of 0 (the checks for one are skipped).
    """
    half = cem * cem
    half += floor * floor
    np.sqrt(half, out=half)
    half *= math.sqrt(3.0) * sigma  # the half-width of the reading about CEM (1 + s)
    base = np.log(half)
    base += math.log(2.0)
    base *= -1.0
    base[..., ~obs] = 0.0  # a dropout contributes nothing
    with np.errstate(divide="ignore"):
        inv = np.reciprocal(cem)
    if not positive:
        inv[cem == 0.0] = 0.0  # handled below
    ratio = y * inv
    ratio -= 1.0
    half *= inv
    lo = ratio - half
    hi = ratio
    hi += half
    # No dose: the reading is consistent with every shift, or with none.
    zero = () if positive else np.nonzero(cem == 0.0)
    if zero and zero[0].size:
        inside = np.abs(y[zero[-1]]) <= np.sqrt(3.0) * sigma * floor
        lo[zero] = np.where(inside, -np.inf, np.inf)
        hi[zero] = np.where(inside, np.inf, -np.inf)
    lo[..., ~obs] = -np.inf
    hi[..., ~obs] = np.inf
    return _Stats(base=base, lo=lo, hi=hi)


def _accumulate(terms: _Stats, carry: _Stats | None = None) -> _Stats:
    """The terms summed (intervals intersected) along time, in place, after ``carry``.

    ``carry`` holds the statistics at the step before the first (no time axis).
    """
    if terms.A is not None:
        arrays = (terms.base, terms.A, terms.B, terms.Q)
        before = (None,) * 4 if carry is None else (carry.base, carry.A, carry.B, carry.Q)
        for arr, prev in zip(arrays, before, strict=True):
            np.cumsum(arr, axis=-1, out=arr)
            if prev is not None:
                arr += prev[..., None]
        return terms
    np.cumsum(terms.base, axis=-1, out=terms.base)
    if carry is not None:
        np.add(terms.base, carry.base[..., None], out=terms.base)
        np.maximum(terms.lo[..., 0], carry.lo, out=terms.lo[..., 0])
        np.minimum(terms.hi[..., 0], carry.hi, out=terms.hi[..., 0])
    np.maximum.accumulate(terms.lo, axis=-1, out=terms.lo)
    np.minimum.accumulate(terms.hi, axis=-1, out=terms.hi)
    return terms


def _gaussian_stats(
    cem: np.ndarray, y: np.ndarray, obs: np.ndarray, sigma: float, floor: float
) -> _Stats:
    """Gaussian law: ``log L(s) = base - (Q - 2 B s + A s^2) / 2`` so far."""
    return _accumulate(_gaussian_terms(cem, y, obs, sigma, floor))


def _uniform_stats(
    cem: np.ndarray, y: np.ndarray, obs: np.ndarray, sigma: float, floor: float
) -> _Stats:
    """Uniform law: ``log L(s) = base`` for ``lo <= s <= hi`` so far, else -inf."""
    return _accumulate(_uniform_terms(cem, y, obs, sigma, floor))


def _weights(
    stats: _Stats, log_prior_d: np.ndarray, shifts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Unnormalised weights per (d_alpha, d_R, delta) and per shift at every step.

    Each step is scaled by its own largest weight (log-sum-exp), so the largest
    is 1; a step where every weight is 0 (uniform law, no consistent point) has
    all-zero weights. Only candidates are evaluated at every shift node: under
    the Gaussian law the points whose largest weight over the shift range (the
    quadratic's maximum there, an upper bound of that over the nodes) is within
    ``exp(-_LOG_CUTOFF)`` of a weight the step has; under the uniform law those
    whose interval of consistent shifts meets the range. The others together
    change a sum by less than a rounding error.

    Returns
    -------
    W_ard : (n_a, n_R, n_d, K + 1)
    W_s : (n_s, K + 1)
    """
    shape = stats.base.shape
    K1 = shape[-1]
    base = (stats.base + log_prior_d[None, None, :, None]).reshape(-1, K1)
    s = shifts[:, None]
    if stats.A is not None:
        A, B = stats.A.reshape(-1, K1), stats.B.reshape(-1, K1)
        c0 = base
        c0 -= 0.5 * stats.Q.reshape(-1, K1)  # log w = c0 + s (B - s A / 2)
        vertex = np.divide(B, A, out=np.zeros_like(B), where=A > 0)
        np.clip(vertex, shifts[0], shifts[-1], out=vertex)
        bound = vertex * (B - 0.5 * vertex * A)
        bound += c0
        top = bound.argmax(axis=0)
        steps = np.arange(K1)
        a, b, c = A[top, steps], B[top, steps], c0[top, steps]
        reached = (c + s * (b - 0.5 * s * a)).max(axis=0)  # a weight the step has
        i, k = np.nonzero(bound >= reached - _LOG_CUTOFF)
        a, b = A[i, k], B[i, k]
        lw = c0[i, k] + s * (b - 0.5 * s * a)  # (n_s, candidates)
    else:
        lo, hi = stats.lo.reshape(-1, K1), stats.hi.reshape(-1, K1)
        i, k = np.nonzero((lo <= hi) & (lo <= shifts[-1]) & (hi >= shifts[0]))
        inside = (lo[i, k] <= s) & (s <= hi[i, k])
        lw = np.where(inside, base[i, k], -np.inf)
    M = np.full(K1, -np.inf)
    np.maximum.at(M, k, lw.max(axis=0, initial=-np.inf))
    M[~np.isfinite(M)] = 0.0  # no consistent point: weights 0, not NaN
    w = np.exp(lw - M[k])
    W_ard = np.zeros(base.shape)
    W_ard[i, k] = w.sum(axis=0)
    W_s = np.array([np.bincount(k, weights=wq, minlength=K1) for wq in w])
    return W_ard.reshape(shape), W_s


def _moments(
    p: np.ndarray, values: np.ndarray, axis: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sd over ``axis`` of ``values`` under normalised weights ``p``."""
    mean = np.sum(p * values, axis=axis)
    dev = values - np.expand_dims(mean, axis)
    var = np.sum(p * dev * dev, axis=axis)
    return mean, np.sqrt(np.maximum(var, 0.0))


def _check_series(u_C: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = np.asarray(u_C, dtype=float)
    yy = np.asarray(y, dtype=float)
    if u.ndim != 1 or u.size < 2:
        raise DataError(f"u_C must have shape (K + 1,) with K >= 1, got {u.shape}")
    if yy.shape != u.shape:
        raise DataError(f"y must have the shape of u_C {u.shape}, got {yy.shape}")
    if not np.all(np.isfinite(u)):
        raise DataError("u_C contains NaN or infinite values")
    if np.any(np.isinf(yy)):
        raise DataError("y contains infinite values (a missing reading is NaN)")
    return u, yy


def grid_posterior(
    nominal: PlantConfig,
    depth_m: float,
    u_C: np.ndarray,
    y_cem_min: np.ndarray,
    law: CemSensor,
    grid: BayesGrid = BayesGrid(),
) -> BayesPosterior:
    """The exact filtering posterior over the plant family on ``grid``.

    Parameters
    ----------
    nominal
        The nominal plant (no errors applied): the family is built around it.
    depth_m
        Target depth (m).
    u_C
        Inputs (C), shape (K + 1,); ``u_C[k]`` acts during step k -> k+1.
    y_cem_min
        Dose readings (min), shape (K + 1,); NaN where missing.
    law
        The true sensor law: its ``random_halfwidth`` and ``noise`` are used; its
        ``shift`` is the unknown the grid integrates over, and dropouts are read
        from the NaNs of ``y_cem_min``.
    grid
        Prior, discretisation and likelihood guards.

    Returns
    -------
    BayesPosterior
        Moments at each step k given ``y_0 .. y_k``.
    """
    u, y = _check_series(u_C, y_cem_min)
    if law.noise not in NOISE_LAWS:  # pragma: no cover - CemSensor checks it
        raise ConfigError(f"noise must be 'uniform' or 'gaussian', got {law.noise!r}")
    d_alphas, d_Rs, shifts = grid.d_alpha_nodes, grid.d_R_nodes, grid.shift_nodes
    deltas, prior_d = grid.delta_nodes()
    R_high = np.array([nominal.cem.with_errors(float(d)).R_high for d in d_Rs])
    dt = nominal.scheme.dt_s

    T = family_temperatures(nominal, depth_m, u, d_alphas, deltas)  # (n_a, n_d, K+1)
    cem = family_doses(T, dt, R_high, nominal)  # (n_a, n_R, n_d, K+1)
    obs = np.isfinite(y)
    y0 = np.where(obs, y, 0.0)
    sigma = max(law.rel_std, grid.min_rel_std)
    log_prior_d = np.log(prior_d)

    if law.noise == "uniform":
        W_ard, W_s = _weights(
            _uniform_stats(cem, y0, obs, sigma, grid.floor_min), log_prior_d, shifts
        )
        fallback = W_ard.sum(axis=(0, 1, 2)) == 0.0
        if fallback.any():
            G_ard, G_s = _weights(
                _gaussian_stats(cem, y0, obs, sigma, grid.floor_min), log_prior_d, shifts
            )
            W_ard = np.where(fallback, G_ard, W_ard)
            W_s = np.where(fallback, G_s, W_s)
    else:
        W_ard, W_s = _weights(
            _gaussian_stats(cem, y0, obs, sigma, grid.floor_min), log_prior_d, shifts
        )
        fallback = np.zeros(u.size, dtype=bool)

    Z = W_ard.sum(axis=(0, 1, 2))
    p = W_ard / Z  # (n_a, n_R, n_d, K+1)
    p_ad = p.sum(axis=1)
    T_mean, T_std = _moments(p_ad, T, (0, 1))
    cem_mean, cem_std = _moments(p, cem, (0, 1, 2))
    p_a = p_ad.sum(axis=1)
    p_R = p.sum(axis=(0, 2))
    p_d = p_ad.sum(axis=0)
    p_s = W_s / W_s.sum(axis=0)
    da_mean, da_std = _moments(p_a, d_alphas[:, None], (0,))
    dR_mean, dR_std = _moments(p_R, d_Rs[:, None], (0,))
    s_mean, s_std = _moments(p_s, shifts[:, None], (0,))
    dl_mean, dl_std = _moments(p_d, deltas[:, None], (0,))
    return BayesPosterior(
        T_mean_C=T_mean,
        T_std_C=T_std,
        cem_mean_min=cem_mean,
        cem_std_min=cem_std,
        d_alpha_mean=da_mean,
        d_alpha_std=da_std,
        d_R_mean=dR_mean,
        d_R_std=dR_std,
        shift_mean=s_mean,
        shift_std=s_std,
        delta_mean_C=dl_mean,
        delta_std_C=dl_std,
        fallback=fallback,
    )


def nominal_plant(study: StudyConfig) -> PlantConfig:
    """The study's plant before any condition's errors (as :func:`studies.runs.study_truth`)."""
    p = study.plant
    return build_plant(dim=p.dim, cells_x=p.cells_x, tissue=BRAIN)


def condition_posterior(
    study: StudyConfig,
    cond: Condition,
    u_C: np.ndarray,
    y_cem_min: np.ndarray,
    grid: BayesGrid | None = None,
) -> BayesPosterior:
    """:func:`grid_posterior` of a run of ``cond`` in ``study``.

    The family is built around the study's nominal plant; the likelihood takes
    the condition's sensor law (its random error and noise kind). ``grid``
    defaults to :meth:`BayesGrid.for_study`.
    """
    nominal = nominal_plant(study)
    _, law = apply_errors(cond.error_models(), nominal, CemSensor())
    return grid_posterior(
        nominal,
        study.plant.depth_m,
        u_C,
        y_cem_min,
        law,
        BayesGrid.for_study(study) if grid is None else grid,
    )
