"""The Bayesian reference: the posterior over the physics plant family.

Not an estimator of the learned model, but the posterior an observer would hold
who knew the plant up to four numbers:

- ``d_alpha``: relative error of the thermal diffusivity (:class:`~plant.error_models.Diffusivity`);
- ``d_R``: relative error of CEM43's ``R_high`` (:class:`~plant.error_models.DoseConstant`);
- ``shift``: the sensor's constant relative bias (:class:`~plant.error_models.SensorShift`);
- ``delta``: the body temperature's offset from the nominal 37 C (initial field,
  blood, and any edge held at body temperature, all at ``T_b + delta``).

``d_alpha``, ``d_R`` and ``shift`` have uniform priors on their ranges (by
default +-30 %, +-30 % and +-60 %), ``delta`` the Gaussian prior
``N(0, T_std_C^2)`` of the studies' ``[prior] T_std_C``. Every plant of the
family is the FEM plant (through its step responses), its dose the trapezoid
CEM43 of :class:`plant.target.TargetPlant`, and its likelihood the condition's
true sensor law. Two priors are offered:

- the continuous prior (``BayesGrid(continuous=True)``, the default): the
  densities above, as the studies draw their truths (every run's body offset
  from ``N(0, T_std_C^2)``, a condition's spreads uniformly), integrated by
  adaptive quadrature to a measured accuracy (below);
- the discrete prior (``continuous=False``): ``count`` equally spaced nodes
  from end to end of each range with equal weights, and the offset on nodes,
  where the posterior is exact. The default 13 nodes step by 5 %, 5 % and
  10 %: every error of the presets' conditions is a node, and an odd count puts
  a node on 0.

The body offset
---------------
The plant is linear, so a body at ``T_b + delta`` with surface input ``u`` is
``T = delta + T_37(u - delta) = T_37(u) + delta (1 - S(t))`` exactly, with ``T_37``
the nominal-body response and ``S`` the unit-step response at the target. One FEM
solve per ``d_alpha`` node then gives every ``(d_alpha, delta)`` trajectory.

Under the discrete prior ``delta`` is integrated on nodes: by default
(``delta_rule="grid"``) a regular grid of ``delta_count`` cell midpoints over
``+-delta_span_sd`` prior standard deviations, each weighted by the prior mass
of its cell (renormalised over the span; 21 nodes over +-4 sd are 0.19 C apart
for the default 0.5 C); or ``delta_rule="hermite"``, Gauss-Hermite nodes of the
prior. The default is the grid: Gauss-Hermite quadrature is exact for
integrands smooth at the prior's scale, but after a few tens of dose readings
the likelihood in ``delta`` is far narrower than the prior, and then only the
nodes' spacing where it peaks matters; the grid's is uniform, the Hermite
nodes' widens away from 0. (For a body at exactly 37 C, a node of both rules
with an odd count, the two were measured to agree.)

The likelihood
--------------
The sensor reports ``y = CEM (1 + shift + e)`` (NaN when dropped: a dropout
contributes nothing). The law of ``e`` is the condition's, with two guards that
keep every likelihood finite:

- a minimum relative noise: the relative standard deviation used is
  ``sigma = max(r / sqrt(3), min_rel_std)``; a noise-free sensor (``r = 0``)
  would make the likelihood a delta that no grid point meets exactly. Where the
  floor sets it (``r / sqrt(3) < min_rel_std``, a noise-free sensor included) the
  law is the Gaussian whatever the condition's: the floor stands for model error,
  not for a bounded sensor error, and a uniform law at it favours, within the band
  of consistent shifts, the plants that predict the smallest dose (measured on a
  noise-free nominal study, 10 runs: coverage of T 0.455 under the uniform law at
  the floor, 0.908 under the Gaussian);
- a dose floor: the error scales with ``h = sqrt(CEM^2 + floor_min^2)`` instead of
  ``CEM``, as in the estimators' :class:`~plant.sensors.CemMeasurement`
  (``R = rel_std^2 (CEM^2 + floor^2)``), so the readings near ``CEM = 0`` are not
  trusted absolutely.

Then ``"gaussian"``: ``y ~ N(CEM (1 + shift), (sigma h)^2)``; ``"uniform"``: ``y``
uniform within ``+-sqrt(3) sigma h`` of ``CEM (1 + shift)`` (density
``1 / (2 sqrt(3) sigma h)``, zero outside). Under the uniform law a grid can
leave no point consistent with every reading so far; from that step on (the
consistent set only shrinks) the posterior is that of the Gaussian law of
equal variance. Such steps are flagged (:attr:`BayesPosterior.fallback`) and
counted, and no posterior is ever NaN. (The continuous prior first looks for
consistent points on finer grids; it falls back only when none is found, as
when the truth's shift lies outside the range.)

Log-likelihoods accumulate over time as cumulative sums of sufficient statistics
per ``(d_alpha, d_R, delta)`` point: for the Gaussian law the log-likelihood is
a quadratic in ``shift`` (``y_k - CEM_k (1 + s)`` is linear in ``s``), for the
uniform law a sum of log densities times the indicator of ``s`` lying in an
interval (the running intersection of each reading's interval). Each step's
weights are normalised by log-sum-exp, and the posterior moments of ``T``, the
dose and each parameter are those of the mixture. Under the discrete prior the
shift is summed over its nodes.

The continuous prior
--------------------
The dose pins the parameters far more finely than any fixed grid of the
prior's ranges could follow (after 300 s on the presets' 2D plant under a
uniform +-20 % the posterior sd of ``T`` is about 0.01-0.05 C, that of
``delta`` 0.03 C, of ``d_R`` 0.001), and a truth between the nodes of a fixed
grid is then covered by no band. So:

- the shift is integrated exactly, per ``(d_alpha, d_R, delta)``: under the
  Gaussian law a truncated normal integral over its range (with its
  conditional mean and variance), under the uniform law the length of the
  interval of consistent shifts within the range;
- ``d_alpha`` between the ``d_alpha_count`` FEM knots (the discrete prior's
  nodes) takes the not-a-knot cubic spline through the knots' step responses
  (measured within 3e-5 C of the FEM at +-29 %, 1e-6 C inside, on both plants);
- ``(d_alpha, d_R, delta)`` is integrated by the midpoint rule on a sequence of
  grids, each an affine box ``mu + L z`` (``L`` lower triangular, the cells
  equal in ``z``) stepped forward through the readings. The first spans the
  prior's ranges (``d_alpha_count`` x ``d_R_count`` x ``delta_count`` cells,
  ``delta`` over ``+-delta_span_sd`` sd). A grid gives each step while it
  resolves it: the posterior's least standard deviation along any direction is
  at least ``resolution`` node spacings, no edge inside the prior's ranges
  holds more than 1e-3 of the mass, and some node is consistent. At the first
  step it does not, the next grid is fitted to the last step it did: in that
  posterior's own frame (its Cholesky factor) the box spans the nodes holding
  all but 1e-5 of the mass on either side plus a cell, in cells of
  ``8 / refine_count`` sd, less the slabs outside the prior's ranges; it is
  caught up on the earlier readings and gives again the last steps its
  predecessor resolved least well (where it resolves them better). A grid
  that does not resolve the step it was built for is refined about what it
  measured (``4`` sd plus a cell, 1.5 times as far and with 1.5 times the
  cells if an edge cut it off), at most ``max_levels`` times in a row; a step
  no grid resolves is flagged (:attr:`BayesPosterior.unresolved`, with
  :attr:`BayesPosterior.grid_index` naming each step's grid);
- the weight of a node is the prior's density times the likelihood at the
  node, with two cell averages where the midpoint rule fails: the share of its
  cell inside the prior's ranges of ``d_alpha`` and ``d_R``, and, under the
  uniform law, the length of consistent shifts (or, with the shift known, the
  indicator of consistency), which has a kink (a jump) at the wall of the
  consistent set, averaged over the cell as a linear function (see
  ``_Grid._cell_walls``).

Accuracy
--------
The discrete prior's posterior is exact for that prior. A truth on the nodes
(the presets' conditions: errors at multiples of 5 % or 10 %, the body at
37 C) is pinned down once the dose grows; a truth between nodes is not in the
family, and once the data resolve the gap the posterior settles on a
neighbouring node with a band far too narrow to cover it (measured: d_alpha =
+0.125 between nodes 0.10 and 0.15 covers 30-65 % of the samples before 300 s).

The continuous prior's posterior is that of the continuous prior up to the
quadrature's error, measured (in posterior standard deviations, over every
step) against fixed 400 x 400 quadratures of problems with two unknowns (the
tests'; the shift known, so the walls are jumps): the mean of ``T`` within
0.05-0.11 (0.01-0.04 on average), its sd within 6 %; and on the presets' 2D
plant (``step-off:100``, 300 steps, uniform +-20 %, all four unknowns) against
the same quadrature with cells half as wide and twice the resolution: the mean
of ``T`` within 0.19 (0.11 on average over runs of the largest per run), its
sd within 7 % (4 %). On that plant, with truths drawn from the continuous
prior (``delta ~ N(0, 0.5^2)``, ``d_alpha, d_R ~ U(-0.3, 0.3)``,
``shift ~ U(-0.6, 0.6)``), the 95 % bands cover 0.96 of the samples 1..300 (30
runs; 0.94 of 10 under the Gaussian law); with the truth fixed off the discrete prior's
nodes, 0.95 (``d_alpha = +0.125``) and 0.96 (the body at +0.1 C), and with only
the body drawn (``d_alpha = 0.2``, the study's condition), 0.91 (40 runs: a
truth held fixed need not be covered as often as truths drawn from the prior;
on the run covered least, the quadrature with cells half as wide gives the same
bands). The discrete prior's posterior covers 0.31-0.35 of the same samples.
After 100 s the mean of ``T`` is within 0.17 C of the truth (0.06 C on average
over runs of the largest per run; 0.56-0.68 C and 0.30-0.37 C for the discrete
prior). A 300-step run takes about 0.2 s on the 2D plant once the 13 FEM knots
are solved (memoised), and its arrays peak at about 25 MB
(``tests/bench/bench_bayes.py``): the grids step through the compiled loops of
:mod:`studies.bayes_kernels` (0.85 s and 51 MB in numpy, the same posteriors to
1.5e-12 relative).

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
from studies import bayes_kernels
from studies.config import Condition, StudyConfig

__all__ = [
    "DELTA_RULES",
    "BayesGrid",
    "BayesPosterior",
    "condition_posterior",
    "family_doses",
    "family_temperatures",
    "grid_posterior",
    "likelihood_law",
    "nominal_plant",
]

#: How the body-temperature offset is integrated.
DELTA_RULES = ("grid", "hermite")
#: Largest count of nodes along one axis (a bound on memory, not a recommendation).
_MAX_NODES = 1001
#: Largest count of cells per axis of a refined grid, and deepest refinement.
_MAX_REFINE = 64
_MAX_LEVELS = 40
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
    continuous
        True (default): the posterior of the continuous prior (uniform densities
        on the ranges, the Gaussian offset), by adaptive quadrature; the counts
        are those of its first grid, the ``d_alpha`` nodes its FEM knots, and
        ``shift_count`` is unused (the shift is integrated exactly). False: the
        exact posterior of the discrete prior on the nodes.
    refine_count
        A refined grid's cells are ``2 * 4 / refine_count`` posterior standard
        deviations wide when it is built (continuous prior).
    max_levels
        Deepest refinement (continuous prior); a step still unresolved there is
        flagged (:attr:`BayesPosterior.unresolved`).
    resolution
        A grid resolves a step's posterior when its standard deviation along
        every direction is at least this many node spacings (continuous prior).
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
    continuous: bool = True
    refine_count: int = 12
    max_levels: int = 8
    resolution: float = 0.7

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
        if not isinstance(self.continuous, bool):
            raise ConfigError(
                f"BayesGrid continuous must be true or false, got {self.continuous!r}"
            )
        check_count("BayesGrid refine_count", self.refine_count, minimum=2, maximum=_MAX_REFINE)
        check_count("BayesGrid max_levels", self.max_levels, minimum=0, maximum=_MAX_LEVELS)
        check_positive("BayesGrid resolution", self.resolution)
        if self.continuous:
            if self.delta_rule != "grid":
                raise ConfigError(
                    "BayesGrid delta_rule 'hermite' is a rule of the discrete prior "
                    "(continuous=False)"
                )
            lo, hi = self.d_alpha_range
            if lo < hi and self.d_alpha_count < 2:
                raise ConfigError(
                    "BayesGrid d_alpha_count must be >= 2 (the FEM knots of the continuous "
                    f"prior), got {self.d_alpha_count}"
                )

    @classmethod
    def for_study(cls, study: StudyConfig, **overrides: object) -> BayesGrid:
        """The default grid under the study's prior: ``[prior] T_std_C`` and the ranges
        ``+- d_alpha_halfwidth``, ``+- d_R_halfwidth``, ``+- sensor_shift_halfwidth``
        (the estimators' own), and ``[measurement] floor_min``."""
        p = study.prior
        settings: dict[str, object] = {
            "T_std_C": p.T_std_C,
            "floor_min": study.measurement.floor_min,
        }
        for name, h in (
            ("d_alpha", p.d_alpha_halfwidth),
            ("d_R", p.d_R_halfwidth),
            ("shift", p.sensor_shift_halfwidth),
        ):
            settings[f"{name}_range"] = (-h, h)
            if h == 0.0:
                settings[f"{name}_count"] = 1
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
        """Grid points in all (continuous prior: of the first grid, the shift integrated)."""
        n_delta = 1 if self.T_std_C == 0.0 else self.delta_count
        n_shift = 1 if self.continuous else self.shift_count
        return self.d_alpha_count * self.d_R_count * n_shift * n_delta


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
    grid_index
        Which grid of the continuous posterior's sequence gave each step (0: the
        first, on the prior's box; always 0 for the discrete prior).
    unresolved
        Steps whose posterior no grid down to ``max_levels`` resolved (bool;
        continuous prior).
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
    grid_index: np.ndarray | None = None
    unresolved: np.ndarray | None = None

    def __post_init__(self) -> None:
        steps = np.shape(self.fallback)
        if self.grid_index is None:
            object.__setattr__(self, "grid_index", np.zeros(steps, dtype=int))
        if self.unresolved is None:
            object.__setattr__(self, "unresolved", np.zeros(steps, dtype=bool))
        for name in self.__dataclass_fields__:
            arr = np.array(getattr(self, name))
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_fallback(self) -> int:
        """Steps that fell back to the Gaussian law."""
        return int(np.count_nonzero(self.fallback))

    @property
    def n_unresolved(self) -> int:
        """Steps that no grid resolved."""
        return int(np.count_nonzero(self.unresolved))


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
) -> _Stats:
    """Uniform law, each reading's terms: ``log L(s) = base`` for ``lo <= s <= hi``."""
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
    inv[cem == 0.0] = 0.0  # handled below
    ratio = y * inv
    ratio -= 1.0
    half *= inv
    lo = ratio - half
    hi = ratio
    hi += half
    # No dose: the reading is consistent with every shift, or with none.
    zero = np.nonzero(cem == 0.0)
    if zero[0].size:
        inside = np.abs(y[zero[-1]]) <= np.sqrt(3.0) * sigma * floor
        lo[zero] = np.where(inside, -np.inf, np.inf)
        hi[zero] = np.where(inside, np.inf, -np.inf)
    lo[..., ~obs] = -np.inf
    hi[..., ~obs] = np.inf
    return _Stats(base=base, lo=lo, hi=hi)


def _accumulate(terms: _Stats) -> _Stats:
    """The terms summed (intervals intersected) along time, in place."""
    if terms.A is not None:
        for arr in (terms.base, terms.A, terms.B, terms.Q):
            np.cumsum(arr, axis=-1, out=arr)
        return terms
    np.cumsum(terms.base, axis=-1, out=terms.base)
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


# -------------------------------------------------------------- the continuous prior

#: A refined grid reaches this many posterior standard deviations either side of
#: the mean of each of its steps ...
_BOX_SD = 4.0
#: ... plus this many node spacings of the grid that measured it (a posterior
#: collapsed onto a node lies within about a spacing of it).
_BOX_PAD = 1.0
#: A grid edge inside the prior's support cuts a step's posterior off when the
#: cells along it hold more than this share of its mass.
_EDGE_MASS = 1e-3
#: ... and the next grid reaches this many times as far, with as many more cells
#: (twice in a row at most).
_WIDEN = 1.5
#: A grid fitted to a posterior leaves out at most this mass beyond either end of each axis.
_TAIL_MASS = 1e-5
#: Steps a grid takes between checks that it still resolves the posterior.
_CHUNK = 16
#: A new grid gives again the (at most _REVISIT_STEPS) steps just before it whose grid
#: resolved them with a sharpness below _REVISIT.
_REVISIT = 1.0
_REVISIT_STEPS = 32
#: A margin of consistent shifts this wide is as good as any wider.
_FAR = 10.0


@dataclass(frozen=True, slots=True)
class _Family:
    """What every grid of the continuous posterior shares: the plant family and the data."""

    T37: Callable[[np.ndarray], np.ndarray]  # d_alpha (n,) -> nominal-body T (n, K + 1)
    unit: Callable[[np.ndarray], np.ndarray]  # d_alpha (n,) -> unit-step response
    ln_R_high: float
    ln_R_low: float
    breakpoint_C: float
    dt_min: float
    y: np.ndarray  # readings, 0 where missing
    obs: np.ndarray
    noise: str
    sigma: float
    floor: float
    shift: tuple[float, float]
    T_std_C: float
    lo: np.ndarray  # (3,) the box of (d_alpha, d_R, delta) the first grid spans
    hi: np.ndarray
    active: np.ndarray  # (3,) axes of nonzero width
    resolution: float


@dataclass(frozen=True, slots=True)
class _Result:
    """Posterior moments at a run of consecutive steps (leading axis: the steps)."""

    T_mean: np.ndarray
    T_var: np.ndarray
    cem_mean: np.ndarray
    cem_var: np.ndarray
    theta_mean: np.ndarray  # (S, 3) in the order (d_alpha, d_R, delta)
    theta_cov: np.ndarray  # (S, 3, 3)
    s_mean: np.ndarray
    s_var: np.ndarray
    fallback: np.ndarray
    sharpness: np.ndarray  # the posterior's least sd along any direction, in node spacings
    resolved: np.ndarray  # sharpness >= resolution
    cut: np.ndarray  # a grid edge inside the prior's support holds mass
    p: np.ndarray  # the weights, (n1, n2, n3, S)


def _z_nodes(count: int) -> np.ndarray:
    """Midpoints of ``count`` equal cells of [-1, 1] (0 for one)."""
    return (np.arange(count) + 0.5) * (2.0 / count) - 1.0


def _shift_integral(
    stats: _Stats, shift: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``log int L ds`` over the shift's range, and the shift's conditional moments.

    Exact: under the Gaussian law ``L`` is Gaussian in ``s`` (a truncated normal
    integral, :func:`studies.bayes_kernels.gaussian_weights`'s), under the uniform
    law constant on the interval of consistent shifts (its length). A range of zero
    width evaluates ``L`` at its one shift. The uniform prior's density, a constant,
    is left out.

    Returns
    -------
    log_w, s_mean, s_var
        Shaped as the statistics; ``log_w`` is ``-inf`` where no shift is consistent.
    """
    s_lo, s_hi = shift
    if stats.A is None:  # uniform law
        lo = np.maximum(stats.lo, s_lo)
        hi = np.minimum(stats.hi, s_hi)
        length = hi - lo
        ok = length >= 0.0 if s_lo == s_hi else length > 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            log_length = 0.0 if s_lo == s_hi else np.log(np.where(ok, length, 1.0))
            log_w = np.where(ok, stats.base + log_length, -np.inf)
        return log_w, 0.5 * (lo + hi), np.where(ok, length * length / 12.0, 0.0)
    parts = np.broadcast_arrays(stats.base, stats.A, stats.B, stats.Q)
    packed = np.stack([np.ravel(v) for v in parts]).astype(np.float64, copy=False)
    n = packed.shape[1]
    out = [np.empty((1, 1, n, 1)) for _ in range(3)]
    bayes_kernels.gaussian_weights(  # (the kernel's grid: every point a delta node)
        packed.reshape(4, 1, 1, n, 1), np.zeros((1, 1, n)), float(s_lo), float(s_hi), *out
    )
    log_w, mean, var = (np.reshape(v, parts[0].shape) for v in out)
    return log_w, mean, var


def _inside_share(lo: np.ndarray, *, hi: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """Share of each node's cell where a linear coordinate lies within its range.

    ``lo`` and ``hi`` are the node's distances to the range's ends (positive
    inside), ``grad`` the coordinate's change across the cell along each axis;
    the cell's spread along it is taken as uniform of equal variance. Exact for
    an end that cuts the cell across one axis; the first grid's cells, inside
    the range, have share 1.
    """
    w = math.sqrt(float(np.sum(grad * grad)))
    if w == 0.0:
        return ((lo >= 0.0) & (hi >= 0.0)).astype(float)
    return np.clip(lo / w + 0.5, 0.0, 1.0) * np.clip(hi / w + 0.5, 0.0, 1.0)


def _clip_box(
    fam: _Family, mu: np.ndarray, L: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The box ``mu + L z`` less the slabs of ``z_j`` outside the prior's range of ``d_alpha``
    and ``d_R`` for every value of the earlier ``z``: the same posterior on finer cells.

    Returns the box and which ends of each ``z`` axis now lie on the range's end
    (every node beyond them is outside it), (3, 2).
    """
    mu, L = mu.copy(), L.copy()
    sides = np.zeros((3, 2), dtype=bool)
    for j in (0, 1):
        if not fam.active[j] or L[j, j] <= 0.0:
            continue
        slack = np.abs(L[j, :j]).sum()  # how far the earlier axes move theta_j
        z_lo = (fam.lo[j] - mu[j] - slack) / L[j, j]
        z_hi = (fam.hi[j] - mu[j] + slack) / L[j, j]
        sides[j] = z_lo > -1.0, z_hi < 1.0
        z_lo, z_hi = max(-1.0, z_lo), min(1.0, z_hi)
        if not z_lo < z_hi:
            continue  # nothing of the box inside: leave it (it weighs nothing)
        mu += 0.5 * (z_lo + z_hi) * L[:, j]
        L[:, j] *= 0.5 * (z_hi - z_lo)
    return mu, L, sides


class _Grid:
    """One grid of the continuous posterior, stepped forward through the readings.

    Its nodes are ``theta = mu + L z`` with ``theta = (d_alpha, d_R, delta)``,
    ``L`` lower triangular (so ``d_alpha`` takes ``counts[0]`` values, one spline
    evaluation each) and ``z`` the midpoints of ``counts`` equal cells of
    ``[-1, 1]^3``: the midpoint rule of an affine box, each node weighted by the
    prior's density. The dose and the likelihood's statistics are carried from
    step to step, so a grid built late first catches up on the earlier readings.

    Parameters
    ----------
    fam
        The family and the data.
    mu, L, counts
        The box and its cells (count 1, a zero row and column of ``L``, on an
        axis of zero width).
    prior_sides
        (3, 2): which ends of each ``z`` axis lie on the prior's range (the first
        grid's ``d_alpha`` and ``d_R`` ends; a clipped box's): mass there is no cut.
    widen
        Its box reaches ``widen * _BOX_SD`` standard deviations (grows after a cut).
    depth
        How many times in a row a grid was refined for one step to get this one.
    gaussian
        Carry the Gaussian law's statistics under the uniform law too (the
        fallback when no node is consistent with it).
    """

    def __init__(
        self,
        fam: _Family,
        mu: np.ndarray,
        L: np.ndarray,
        counts: tuple[int, int, int],
        *,
        prior_sides: np.ndarray | None = None,
        widen: float = 1.0,
        depth: int = 0,
        gaussian: bool = False,
    ) -> None:
        self.fam, self.mu, self.L, self.counts = fam, mu, L, counts
        self.widen, self.depth = widen, depth
        self.prior_sides = np.zeros((3, 2), dtype=bool) if prior_sides is None else prior_sides
        z0, z1, z2 = self.z = [_z_nodes(n) for n in counts]
        a = mu[0] + L[0, 0] * z0
        R = mu[1] + L[1, 0] * z0[:, None] + L[1, 1] * z1[None, :]
        self.delta = (
            mu[2]
            + L[2, 0] * z0[:, None, None]
            + L[2, 1] * z1[None, :, None]
            + L[2, 2] * z2[None, None, :]
        )
        # The prior's density up to a constant, times the share of each node's cell
        # inside the ranges of d_alpha and d_R (nodes outside are evaluated at the edge).
        h = np.array([2.0 / n for n in counts])
        share = _inside_share(a - fam.lo[0], hi=fam.hi[0] - a, grad=L[0] * h)[:, None]
        share = share * _inside_share(R - fam.lo[1], hi=fam.hi[1] - R, grad=L[1] * h)
        with np.errstate(divide="ignore"):
            log_prior = np.log(share)[:, :, None]
        if fam.T_std_C > 0.0:
            log_prior = log_prior - 0.5 * (self.delta / fam.T_std_C) ** 2
        self.log_prior = np.array(np.broadcast_to(log_prior, counts), dtype=float)
        a = np.clip(a, fam.lo[0], fam.hi[0])
        # writable C-contiguous copies: the kernels' one argument type
        self.T37 = np.array(fam.T37(a), dtype=float, order="C")  # (n1, K + 1)
        self.unit = np.array(fam.unit(a), dtype=float, order="C")
        self.delta = np.array(np.broadcast_to(self.delta, counts), dtype=float)
        ln_R = fam.ln_R_high + np.log1p(np.clip(R, fam.lo[1], fam.hi[1]))
        self.ln_R = np.array(np.broadcast_to(ln_R, counts[:2]), dtype=float)
        self.laws = ["uniform"] if fam.noise == "uniform" else []
        if gaussian or fam.noise == "gaussian":
            self.laws.append("gaussian")
        self.next = 0  # the first step not yet taken
        self.cem = np.zeros(counts)  # at the last step taken
        # The statistics carried at the last step taken: (base, lo, hi) of the uniform
        # law, (base, A, B, Q) of the Gaussian; none (a leading axis of 0) for a law not used.
        self.carry = {
            "uniform": np.zeros((3 if "uniform" in self.laws else 0, *counts)),
            "gaussian": np.zeros((4 if "gaussian" in self.laws else 0, *counts)),
        }
        if "uniform" in self.laws:
            self.carry["uniform"][1] = -np.inf  # every shift consistent with no reading
            self.carry["uniform"][2] = np.inf

    def advance(self, k_end: int, moments: bool = True) -> _Result | None:
        """Take the readings up to ``k_end``; the posterior at each step taken, if ``moments``."""
        fam, k0 = self.fam, self.next
        S = k_end - k0 + 1 if moments else 0
        n1, n2, n3 = self.counts
        T = np.empty((n1, n2, n3, S))
        cem = np.empty((n1, n2, n3, S))
        out = {law: np.empty((c.shape[0], n1, n2, n3, S)) for law, c in self.carry.items()}
        bayes_kernels.advance(
            self.T37,
            self.unit,
            self.delta,
            self.ln_R,
            fam.ln_R_low,
            fam.breakpoint_C,
            fam.dt_min,
            k0,
            k_end,
            fam.y,
            fam.obs,
            fam.sigma,
            fam.floor,
            self.cem,
            self.carry["uniform"],
            self.carry["gaussian"],
            T,
            cem,
            out["uniform"],
            out["gaussian"],
        )
        self.next = k_end + 1
        if not moments:
            return None
        return self._moments(T, cem, out)

    def _moments(self, T: np.ndarray, cem: np.ndarray, stats: dict[str, np.ndarray]) -> _Result:
        """The posterior at each step from the nodes' values and the laws' statistics."""
        fam = self.fam
        law = self.laws[0]
        gaussian = _Stats(*stats["gaussian"]) if "gaussian" in self.laws else None
        if law == "uniform":
            log_w, s_m, s_v = (np.empty(T.shape) for _ in range(3))
            bayes_kernels.uniform_weights(
                stats["uniform"],
                self.log_prior,
                *fam.shift,
                _FAR,
                log_w,
                s_m,
                s_v,
            )
        else:
            log_w, s_m, s_v = (np.empty(T.shape) for _ in range(3))
            bayes_kernels.gaussian_weights(
                stats["gaussian"], self.log_prior, *fam.shift, log_w, s_m, s_v
            )
        fallback = np.zeros(log_w.shape[-1], dtype=bool)
        if law == "uniform":
            fallback = ~np.isfinite(log_w).any(axis=(0, 1, 2))
            if fallback.any() and gaussian is not None:  # the Gaussian law of equal variance
                g = gaussian
                sub = _Stats(*(v[..., fallback] for v in (g.base, g.A, g.B, g.Q)))
                gw, gm, gv = _shift_integral(sub, fam.shift)
                log_w[..., fallback] = gw + self.log_prior[..., None]
                s_m[..., fallback] = gm
                s_v[..., fallback] = gv
        n1, n2, n3, S = log_w.shape
        n = max(n1, n2, n3)
        mom, marginals, pairs = np.empty((7, S)), np.empty((3, n, S)), np.empty((3, n, n, S))
        p = log_w
        bayes_kernels.normalise_moments(p, T, cem, s_m, s_v, mom, marginals, pairs)
        T_mean, T_var, cem_mean, cem_var, s_mean, s_var, total = mom
        empty = total == 0.0

        # theta = mu + L z: the moments of z from its marginals.
        zs = self.z
        marg = [marginals[0, :n1], marginals[1, :n2], marginals[2, :n3]]  # (n_j, S)
        Ez = np.stack([z @ m for z, m in zip(zs, marg, strict=True)], axis=1)  # (S, 3)
        zc = [z[:, None] - Ez[None, :, j] for j, z in enumerate(zs)]  # (n_j, S), centred
        Czz = np.empty((S, 3, 3))
        for j in range(3):
            Czz[:, j, j] = np.einsum("is,is,is->s", zc[j], zc[j], marg[j])
        pair_marg = {
            (0, 1): pairs[0, :n1, :n2],
            (0, 2): pairs[1, :n1, :n3],
            (1, 2): pairs[2, :n2, :n3],
        }
        for (i, j), p_ij in pair_marg.items():
            Czz[:, i, j] = Czz[:, j, i] = np.einsum("is,js,ijs->s", zc[i], zc[j], p_ij)
        act = fam.active
        if act.any():
            h = np.array([2.0 / n for n in self.counts])[act]  # node spacings in z
            scaled = Czz[:, act][:, :, act] / np.outer(h, h)
            sharpness = np.sqrt(np.maximum(np.linalg.eigvalsh(scaled)[:, 0], 0.0))
        else:
            sharpness = np.full(S, np.inf)
        cut = np.zeros(S, dtype=bool)
        for j in np.flatnonzero(act):
            low, high = ~self.prior_sides[j]
            cut |= (low & (marg[j][0] > _EDGE_MASS)) | (high & (marg[j][-1] > _EDGE_MASS))
        return _Result(
            T_mean=T_mean,
            T_var=T_var,
            cem_mean=cem_mean,
            cem_var=cem_var,
            theta_mean=self.mu + Ez @ self.L.T,
            theta_cov=self.L @ Czz @ self.L.T,
            s_mean=s_mean,
            s_var=s_var,
            fallback=fallback | empty,
            sharpness=sharpness,
            resolved=(sharpness >= fam.resolution) & ~empty,
            cut=cut,
            p=p,
        )

    def nodes(self) -> np.ndarray:
        """Every node's ``(d_alpha, d_R, delta)``, (n1 n2 n3, 3) in the order of the weights."""
        z = np.stack(np.meshgrid(*self.z, indexing="ij"), axis=-1).reshape(-1, 3)
        return self.mu + z @ self.L.T

    def fitted(self, p: np.ndarray, mean: np.ndarray, cov: np.ndarray, refine_count: int) -> _Grid:
        """A grid on the support of a posterior this grid resolved (weights ``p``).

        In the posterior's own frame, ``u = chol(cov)^-1 (theta - mean)``, the box
        spans along each axis the nodes' range that leaves out at most
        ``_TAIL_MASS`` on either side, plus a cell of this grid (the posterior may
        reach the neighbouring nodes, which weigh nothing, as at a wall); its cells
        are ``2 W / refine_count`` standard deviations wide (``W = _BOX_SD``), as
        many as that takes. The later posteriors, which narrow, lie within it
        until they are too narrow for its cells.
        """
        fam = self.fam
        act = np.flatnonzero(fam.active)
        chol = np.linalg.cholesky(cov[np.ix_(act, act)])
        inv = np.linalg.inv(chol)
        u = (self.nodes()[:, act] - mean[act]) @ inv.T  # (N, D)
        w = p.ravel()
        cell = inv @ (self.L @ np.diag([2.0 / n for n in self.counts]))[act]
        pad = np.abs(cell).sum(axis=1)  # a cell's extent along each u axis
        lo, hi = np.empty(act.size), np.empty(act.size)
        for j in range(act.size):
            order = np.argsort(u[:, j])
            mass = np.cumsum(w[order])
            mass /= mass[-1]
            lo[j] = u[order[min(np.searchsorted(mass, _TAIL_MASS), w.size - 1)], j]
            hi[j] = u[order[min(np.searchsorted(mass, 1.0 - _TAIL_MASS), w.size - 1)], j]
        lo -= pad
        hi += pad
        spacing = 2.0 * _BOX_SD / refine_count
        n = np.clip(np.ceil((hi - lo) / spacing), 2, _MAX_REFINE).astype(int)
        L = np.zeros((3, 3))
        L[np.ix_(act, act)] = chol * (0.5 * (hi - lo))[None, :]
        mu = self.mu.copy()
        mu[act] = mean[act] + chol @ (0.5 * (lo + hi))
        counts = [1, 1, 1]
        for j, m in zip(act, n, strict=True):
            counts[j] = int(m)
        mu, L, sides = _clip_box(fam, mu, L)
        return _Grid(fam, mu, L, tuple(counts), prior_sides=sides)

    def refined(
        self,
        mean: np.ndarray,
        cov: np.ndarray,
        *,
        pad: bool,
        widen: float,
        depth: int,
        refine_count: int,
    ) -> _Grid:
        """A grid on the box of a posterior (``mean``, ``cov``) this grid measured.

        The box is the ellipsoid ``C' = (f W)^2 C (+ P^2 H)``: ``C`` the
        posterior's covariance, ``W = _BOX_SD``, ``f = widen``, and when the
        posterior may be unresolved (``pad``) ``P = _BOX_PAD`` cells ``H`` of this
        grid (a posterior collapsed onto a node lies within about a spacing of
        it). With ``f n`` cells per axis its spacing is ``2 W / n`` standard deviations.
        """
        fam = self.fam
        act = np.flatnonzero(fam.active)
        want = (_BOX_SD * widen) ** 2 * cov
        if pad:
            cell = self.L @ np.diag([(2.0 / n) ** 2 for n in self.counts]) @ self.L.T
            want = want + _BOX_PAD**2 * cell
        want = want[np.ix_(act, act)]
        L = np.zeros((3, 3))
        L[np.ix_(act, act)] = np.linalg.cholesky(0.5 * (want + want.T))
        mu = self.mu.copy()
        mu[act] = mean[act]
        n = min(math.ceil(refine_count * widen), _MAX_REFINE)
        counts = tuple(n if fam.active[j] else 1 for j in range(3))
        mu, L, sides = _clip_box(fam, mu, L)
        return _Grid(fam, mu, L, counts, prior_sides=sides, widen=widen, depth=depth)


def _continuous_posterior(
    nominal: PlantConfig,
    depth_m: float,
    u: np.ndarray,
    y: np.ndarray,
    law: CemSensor,
    grid: BayesGrid,
) -> BayesPosterior:
    """The posterior of the continuous prior by adaptive quadrature (see the module docstring)."""
    sd = grid.T_std_C
    span = grid.delta_span_sd * sd
    lo = np.array([grid.d_alpha_range[0], grid.d_R_range[0], -span])
    hi = np.array([grid.d_alpha_range[1], grid.d_R_range[1], span])
    for d in grid.d_R_range:  # R_high (1 + d_R) must stay in (0, 1)
        nominal.cem.with_errors(d)
    T37, unit = _interpolants(nominal, depth_m, u, grid.d_alpha_nodes)
    obs = np.isfinite(y)
    fam = _Family(
        T37=T37,
        unit=unit,
        ln_R_high=math.log(nominal.cem.R_high),
        ln_R_low=math.log(nominal.cem.R_low),
        breakpoint_C=nominal.cem.breakpoint_C,
        dt_min=nominal.scheme.dt_s / 60.0,
        y=np.where(obs, y, 0.0),
        obs=obs,
        noise=likelihood_law(law, grid),
        sigma=max(law.rel_std, grid.min_rel_std),
        floor=grid.floor_min,
        shift=grid.shift_range,
        T_std_C=sd,
        lo=lo,
        hi=hi,
        active=hi > lo,
        resolution=grid.resolution,
    )
    counts = tuple(
        n if fam.active[j] else 1
        for j, n in enumerate((grid.d_alpha_count, grid.d_R_count, grid.delta_count))
    )
    sides = np.zeros((3, 2), dtype=bool)
    sides[:2] = True  # the first grid spans the prior's ranges of d_alpha and d_R
    g = _Grid(fam, 0.5 * (lo + hi), np.diag(0.5 * (hi - lo)), counts, prior_sides=sides)
    K1 = u.size
    T_mean, T_var, cem_mean, cem_var, s_mean, s_var = (np.zeros(K1) for _ in range(6))
    theta_mean, theta_cov = np.zeros((K1, 3)), np.zeros((K1, 3, 3))
    fallback, unresolved = np.zeros(K1, dtype=bool), np.zeros(K1, dtype=bool)
    grid_index = np.zeros(K1, dtype=int)
    sharpness = np.full(K1, -np.inf)  # that of the grid that gave each step

    def store(res: _Result, start: int, idx: np.ndarray, flag: np.ndarray, index: int) -> None:
        steps = start + idx
        for out, got in (
            (T_mean, res.T_mean),
            (T_var, res.T_var),
            (cem_mean, res.cem_mean),
            (cem_var, res.cem_var),
            (s_mean, res.s_mean),
            (s_var, res.s_var),
            (theta_mean, res.theta_mean),
            (theta_cov, res.theta_cov),
            (fallback, res.fallback),
            (sharpness, res.sharpness),
        ):
            out[steps] = got[idx]
        unresolved[steps] = flag
        grid_index[steps] = index

    n_grids, gave_up, k = 1, False, 0
    last = None  # (weights, mean, cov) at the last step the current grid resolved
    while k < K1:
        res = g.advance(min(k + _CHUNK, K1) - 1)
        ok = res.resolved & ~res.cut & ~res.fallback
        take = ok.size if gave_up or ok.all() else int(np.argmin(ok))
        if take == 0 and last is None and g.depth >= grid.max_levels:
            # No grid resolved this step: keep the finest, flag what it gives from here on.
            gave_up = True
            g = _Grid(
                fam,
                g.mu,
                g.L,
                g.counts,
                prior_sides=g.prior_sides,
                widen=g.widen,
                depth=g.depth,
                gaussian=True,
            )
            if k > 0:
                g.advance(k - 1, moments=False)
            n_grids += 1
            continue
        store(res, k, np.arange(take), ~ok[:take], n_grids - 1)
        k += take
        if take > 0:
            last = (res.p[..., take - 1], res.theta_mean[take - 1], res.theta_cov[take - 1])
        if take == ok.size:
            continue
        # Step k is the first this grid does not resolve: a new grid, caught up to it.
        widen = min(g.widen * (_WIDEN if res.cut[take] else 1.0), _WIDEN**2)
        if last is not None:  # fitted to the last step it resolved
            g = g.fitted(*last, grid.refine_count)
        else:  # built for step k, and it does not resolve it: refine on what it measured
            g = g.refined(
                res.theta_mean[take],
                res.theta_cov[take],
                pad=True,
                widen=widen,
                depth=g.depth + 1,
                refine_count=grid.refine_count,
            )
        n_grids += 1
        last = None
        # The steps just before k were given near the resolution limit: the new,
        # finer grid gives them again on its way, and its values replace theirs where
        # it resolves them better (and holds them whole).
        j = k
        while j > 0 and k - j < _REVISIT_STEPS and sharpness[j - 1] < _REVISIT:
            j -= 1
        if j > 0:
            g.advance(j - 1, moments=False)
        if j < k:
            again = g.advance(k - 1)
            good = again.resolved & ~again.cut & ~again.fallback
            better = np.flatnonzero(good & (again.sharpness > sharpness[j:k]))
            store(again, j, better, np.zeros(better.size, dtype=bool), n_grids - 1)
    theta_sd = np.sqrt(np.maximum(np.diagonal(theta_cov, axis1=1, axis2=2), 0.0))
    return BayesPosterior(
        T_mean_C=T_mean,
        T_std_C=np.sqrt(T_var),
        cem_mean_min=cem_mean,
        cem_std_min=np.sqrt(cem_var),
        d_alpha_mean=theta_mean[:, 0],
        d_alpha_std=theta_sd[:, 0],
        d_R_mean=theta_mean[:, 1],
        d_R_std=theta_sd[:, 1],
        shift_mean=s_mean,
        shift_std=np.sqrt(s_var),
        delta_mean_C=theta_mean[:, 2],
        delta_std_C=theta_sd[:, 2],
        fallback=fallback,
        grid_index=grid_index,
        unresolved=unresolved,
    )


def likelihood_law(law: CemSensor, grid: BayesGrid) -> str:
    """The law the likelihood takes: the condition's, but the Gaussian where the floor
    ``min_rel_std`` sets the noise (see the module docstring)."""
    if law.noise == "uniform" and law.rel_std >= grid.min_rel_std:
        return "uniform"
    return "gaussian"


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
    if grid.continuous:
        return _continuous_posterior(nominal, float(depth_m), u, y, law, grid)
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

    if likelihood_law(law, grid) == "uniform":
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
