"""The grid posterior over the physics plant family, rebuilt by other routes.

The discrete prior (``continuous=False``): every grid point's plant is simulated
on its own (:class:`plant.target.TargetPlant` on a plant whose body, blood
included, is at ``37 + delta``) and its likelihood multiplied out in a plain
loop; the body-offset identity is checked against direct FEM solves; the
posterior's bands are checked for calibration on truths drawn from the grid's
own prior. The continuous prior (the default): the interpolated step responses
against the FEM, the exact shift integral and the adaptive quadrature against
brute-force quadrature, and calibration on truths drawn from the continuous prior.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant import BRAIN, CemParameters, CemSensor, Domain, PlantConfig
from plant.bioheat import Boundaries
from plant.bioheat import simulate as fem_simulate
from plant.dose import cem43_increment_scalar
from plant.errors import ConfigError, DataError
from plant.protocols import parse as parse_protocol
from plant.target import TargetPlant
from studies.bayes import (
    BayesGrid,
    condition_posterior,
    family_doses,
    family_temperatures,
    grid_posterior,
    likelihood_law,
    nominal_plant,
)
from studies.config import Condition, study_from_dict
from studies.runs import study_truth

DOMAIN = Domain(dim=1, cells_x=20)
NOMINAL = PlantConfig(domain=DOMAIN)
DEPTH_M = 0.003
K = 40
U = parse_protocol("step-off:25").values(K + 1, 1.0)
#: 2 x 2 x 3 x 3 points of the discrete prior: small enough to simulate each one on its own.
TINY = dict(
    continuous=False,
    d_alpha_range=(-0.2, 0.2),
    d_alpha_count=2,
    d_R_range=(-0.2, 0.2),
    d_R_count=2,
    shift_range=(-0.3, 0.3),
    shift_count=3,
    delta_count=3,
)


def _plant(d_alpha: float, d_R: float, delta_C: float, base: PlantConfig = NOMINAL) -> PlantConfig:
    """The family's plant: diffusivity and R_high scaled, the whole body at T_b + delta."""
    tissue = base.tissue.with_errors(d_alpha)
    tissue = dataclasses.replace(tissue, T_blood_C=tissue.T_blood_C + delta_C)
    return dataclasses.replace(base, tissue=tissue, cem=base.cem.with_errors(d_R))


def _truth(config: PlantConfig, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Temperature and dose at the target, stepped through :class:`TargetPlant`."""
    steps = u.size - 1
    plant = TargetPlant(config, steps, DEPTH_M)
    T, cem = [plant.truth.T_C], [plant.truth.CEM_min]
    for k in range(steps):
        truth = plant.step(u[k])
        T.append(truth.T_C)
        cem.append(truth.CEM_min)
    return np.array(T), np.array(cem)


def _readings(cem: np.ndarray, law: CemSensor, shift: float, rng: np.random.Generator):
    """``cem (1 + shift + e)`` under the law's noise (any shift, unlike ``CemSensor``)."""
    r = law.random_halfwidth
    if law.noise == "uniform":
        e = rng.uniform(-r, r, cem.shape)
    else:
        e = rng.normal(0.0, law.rel_std, cem.shape)
    return cem * (1.0 + shift + e)


def _log_density(y: float, cem: float, shift: float, law: CemSensor, grid: BayesGrid) -> float:
    """The likelihood of one reading, written out."""
    sigma = max(law.random_halfwidth / math.sqrt(3.0), grid.min_rel_std)
    h = math.sqrt(cem * cem + grid.floor_min**2)
    if law.noise == "uniform":
        half = math.sqrt(3.0) * sigma * h
        return -math.log(2.0 * half) if abs(y - cem * (1.0 + shift)) <= half else -math.inf
    sd = sigma * h
    z = (y - cem * (1.0 + shift)) / sd
    return -0.5 * z * z - math.log(sd) - 0.5 * math.log(2.0 * math.pi)


def _brute_force(u: np.ndarray, y: np.ndarray, law: CemSensor, grid: BayesGrid) -> dict:
    """Posterior moments at each step, one grid point at a time, in plain loops."""
    deltas, prior_d = grid.delta_nodes()
    rows = []  # (d_alpha, d_R, shift, delta, prior, T, cem, cumulative log-likelihood)
    for a in grid.d_alpha_nodes:
        for R in grid.d_R_nodes:
            for d, prior in zip(deltas, prior_d, strict=True):
                T, cem = _truth(_plant(float(a), float(R), float(d)), u)
                for s in grid.shift_nodes:
                    total, series = 0.0, []
                    for k in range(u.size):
                        if not math.isnan(y[k]):
                            total += _log_density(y[k], cem[k], float(s), law, grid)
                        series.append(total)
                    rows.append((a, R, s, d, prior, T, cem, series))
    names = ("T", "cem", "d_alpha", "d_R", "shift", "delta")
    out: dict[str, list[tuple[float, float]]] = {n: [] for n in names}
    for k in range(u.size):
        logw = [math.log(r[4]) + r[7][k] for r in rows]
        top = max(logw)
        w = [math.exp(v - top) for v in logw]
        z = sum(w)
        p = [v / z for v in w]
        values = {
            "T": [r[5][k] for r in rows],
            "cem": [r[6][k] for r in rows],
            "d_alpha": [r[0] for r in rows],
            "d_R": [r[1] for r in rows],
            "shift": [r[2] for r in rows],
            "delta": [r[3] for r in rows],
        }
        for n in names:
            mean = sum(pi * v for pi, v in zip(p, values[n], strict=True))
            var = sum(pi * (v - mean) ** 2 for pi, v in zip(p, values[n], strict=True))
            out[n].append((mean, math.sqrt(var)))
    return {n: np.array(v) for n, v in out.items()}


def _moments(post) -> dict[str, np.ndarray]:
    return {
        "T": np.stack([post.T_mean_C, post.T_std_C], axis=1),
        "cem": np.stack([post.cem_mean_min, post.cem_std_min], axis=1),
        "d_alpha": np.stack([post.d_alpha_mean, post.d_alpha_std], axis=1),
        "d_R": np.stack([post.d_R_mean, post.d_R_std], axis=1),
        "shift": np.stack([post.shift_mean, post.shift_std], axis=1),
        "delta": np.stack([post.delta_mean_C, post.delta_std_C], axis=1),
    }


@pytest.mark.parametrize(
    ("noise", "delta_rule"),
    [("uniform", "grid"), ("gaussian", "grid"), ("gaussian", "hermite"), ("uniform", "hermite")],
)
def test_posterior_equals_the_brute_force_over_the_grid(noise, delta_rule, rng):
    grid = BayesGrid(**TINY, delta_rule=delta_rule)
    law = CemSensor(random_halfwidth=0.2, noise=noise)
    deltas, _ = grid.delta_nodes()
    # The truth is a grid point, so the uniform law always has a consistent point.
    a, R, s, d = grid.d_alpha_nodes[1], grid.d_R_nodes[0], grid.shift_nodes[2], deltas[1]
    _, cem = _truth(_plant(a, R, d), U)
    y = _readings(cem, law, s, rng)
    y[[3, 17, 18, 30]] = np.nan  # dropouts
    post = grid_posterior(NOMINAL, DEPTH_M, U, y, law, grid)
    expected = _brute_force(U, y, law, grid)
    got = _moments(post)
    for name, want in expected.items():
        np.testing.assert_allclose(got[name], want, rtol=1e-10, atol=1e-12, err_msg=name)
    assert not post.fallback.any()
    # Not a trivial posterior: it moves from the prior and is spread for a while.
    assert post.T_std_C.max() > 0.1
    assert post.d_alpha_std[0] > post.d_alpha_std[-1]


def test_uniform_law_without_a_consistent_point_falls_back_to_the_gaussian(rng):
    grid = BayesGrid(**{**TINY, "shift_range": (-0.1, 0.1)})
    law = CemSensor(random_halfwidth=0.05)  # above the floor: the uniform law
    _, cem = _truth(_plant(0.0, 0.0, 0.0), U)
    y = _readings(cem, law, 0.5, rng)  # a shift far outside the grid
    post = grid_posterior(NOMINAL, DEPTH_M, U, y, law, grid)
    gauss = grid_posterior(NOMINAL, DEPTH_M, U, y, dataclasses.replace(law, noise="gaussian"), grid)
    assert 0 < post.n_fallback < U.size
    first = int(np.argmax(post.fallback))
    assert post.fallback[first:].all()  # the consistent set only shrinks
    for name, got in _moments(post).items():
        assert np.all(np.isfinite(got)), name
        np.testing.assert_array_equal(got[first:], _moments(gauss)[name][first:], err_msg=name)
    assert not gauss.fallback.any()


def test_family_doses_are_the_target_plants_arithmetic(rng):
    T = 40.0 + 8.0 * rng.random((2, 3, 60))  # crosses the breakpoint often
    bases = CemParameters()
    R_high = np.array([bases.with_errors(d).R_high for d in (-0.25, 0.0, 0.3)])
    got = family_doses(T, 2.0, R_high, NOMINAL)
    assert got.shape == (2, 3, 3, 60)
    for a in range(2):
        for r, R in enumerate(R_high):
            params = CemParameters(R_low=bases.R_low, R_high=float(R))
            for d in range(3):
                cem, want = 0.0, [0.0]
                for k in range(59):
                    mean = 0.5 * (T[a, d, k] + T[a, d, k + 1])
                    cem = cem + cem43_increment_scalar(mean, 2.0, params)
                    want.append(cem)
                np.testing.assert_allclose(got[a, r, d], want, rtol=1e-12, atol=0.0)


def test_family_temperatures_are_the_target_plants():
    got = family_temperatures(NOMINAL, DEPTH_M, U, np.array([-0.1, 0.25]), np.array([0.0, -0.4]))
    for i, a in enumerate((-0.1, 0.25)):
        for j, d in enumerate((0.0, -0.4)):
            T, _ = _truth(_plant(a, 0.0, d), U)
            np.testing.assert_allclose(got[i, j], T, rtol=0.0, atol=1e-11)


@pytest.mark.parametrize(
    "base",
    [
        PlantConfig(domain=DOMAIN),
        PlantConfig(
            domain=DOMAIN,
            tissue=dataclasses.replace(BRAIN, perfusion_kg_per_m3_s=8.0, Q_W_per_m3=2e4),
            boundaries=Boundaries(held_at_body=("deep",)),
        ),
        PlantConfig(domain=Domain(dim=2, cells_x=20, cells_y=2)),
    ],
    ids=["insulated", "perfused-held-deep", "2d"],
)
def test_a_body_offset_is_the_nominal_response_to_the_shifted_input(base):
    """``T = delta + T_37(u - delta)``, against the FEM solved from a body at 37 + delta."""
    delta = 0.7
    got = family_temperatures(base, DEPTH_M, U, np.array([0.0]), np.array([delta, -delta]))
    for j, d in enumerate((delta, -delta)):
        direct = fem_simulate(U[:-1], _plant(0.0, 0.0, d, base).operator(), (DEPTH_M,))[0, :, 0]
        np.testing.assert_allclose(got[0, j], direct, rtol=0.0, atol=1e-10)


def test_a_body_offset_from_an_explicit_initial_field():
    """Without perfusion the blood plays no part: an offset initial field alone is the body."""
    op = NOMINAL.operator()
    delta = -0.8
    fields = np.full((op.n_nodes, 1), NOMINAL.tissue.T_blood_C + delta)
    readout = op.readout_matrix(np.array([DEPTH_M]))
    direct = [float((readout @ fields)[0, 0])]
    for k in range(K):
        fields = op.advance(fields, U[k])
        direct.append(float((readout @ fields)[0, 0]))
    got = family_temperatures(NOMINAL, DEPTH_M, U, np.array([0.0]), np.array([delta]))[0, 0]
    np.testing.assert_allclose(got, direct, rtol=0.0, atol=1e-10)


def test_posterior_concentrates_on_the_true_grid_point(rng):
    grid = BayesGrid(d_alpha_count=5, d_R_count=5, shift_count=5, delta_count=5, continuous=False)
    steps = 120
    u = parse_protocol("step-off:60").values(steps + 1, 1.0)
    a, R, s = grid.d_alpha_nodes[3], grid.d_R_nodes[1], grid.shift_nodes[3]
    T, cem = _truth(_plant(a, R, 0.0), u)
    law = CemSensor(random_halfwidth=0.02, noise="gaussian")
    post = grid_posterior(NOMINAL, DEPTH_M, u, _readings(cem, law, s, rng), law, grid)
    late = slice(steps - 20, None)
    for mean, sd, truth in (
        (post.d_alpha_mean, post.d_alpha_std, a),
        (post.d_R_mean, post.d_R_std, R),
        (post.shift_mean, post.shift_std, s),
        (post.delta_mean_C, post.delta_std_C, 0.0),
    ):
        np.testing.assert_allclose(mean[late], truth, rtol=0.0, atol=1e-6)
        assert np.all(sd[late] < 1e-3)
    np.testing.assert_allclose(post.T_mean_C[late], T[late], rtol=0.0, atol=1e-6)
    x, w = grid.delta_nodes()  # before any reading, T_0 = 37 + delta
    assert post.T_std_C[0] == pytest.approx(math.sqrt(w @ x**2), rel=1e-12)


@pytest.mark.parametrize("noise", ["gaussian", "uniform"])
def test_bands_cover_truths_drawn_from_the_discrete_prior(noise):
    """Calibration: truths drawn from the grid's prior, 95 % bands cover 95 % of them.

    The posterior is exact for the grid's (discrete) prior, so truths drawn from
    it test the posterior itself; a truth between nodes would test the grid's
    resolution instead. Bands half as wide cover about 85 % here, so the lower
    bound fails a posterior twice too confident.
    """
    grid = BayesGrid(d_alpha_count=7, d_R_count=7, shift_count=7, delta_count=7, continuous=False)
    steps, runs = 60, 30
    u = parse_protocol("step-off:40").values(steps + 1, 1.0)
    law = CemSensor(random_halfwidth=0.2, noise=noise)
    deltas, prior_d = grid.delta_nodes()
    rng = np.random.default_rng(3)
    hits = []
    for _ in range(runs):
        a, R, s = (rng.choice(n) for n in (grid.d_alpha_nodes, grid.d_R_nodes, grid.shift_nodes))
        d = rng.choice(deltas, p=prior_d)
        T, cem = _truth(_plant(a, R, d), u)
        post = grid_posterior(NOMINAL, DEPTH_M, u, _readings(cem, law, s, rng), law, grid)
        err = np.abs(post.T_mean_C - T)[1:]
        hits.append(err <= 1.96 * post.T_std_C[1:] + 1e-9)  # + round-off of the two routes
    coverage = float(np.mean(hits))
    assert 0.9 <= coverage <= 0.995, coverage


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"d_alpha_count": 0}, "d_alpha_count"),
        ({"d_alpha_count": 2.5}, "d_alpha_count"),
        ({"d_R_count": True}, "d_R_count"),
        ({"shift_count": 5000}, "shift_count"),
        ({"d_alpha_range": (0.3, -0.3)}, "d_alpha_range must have low <= high"),
        ({"d_alpha_range": (-1.0, 0.3)}, "d_alpha_range must lie above -1"),
        ({"d_R_range": (0.1, 0.1), "d_R_count": 3}, "d_R_range of zero width"),
        ({"shift_range": (math.nan, 0.1)}, "shift_range low must be a finite"),
        ({"shift_range": (-0.2, math.inf)}, "shift_range high must be a finite"),
        ({"shift_range": 0.5}, "shift_range must be a pair"),
        ({"shift_range": (-0.5, 0.0, 0.5)}, "shift_range must be a pair"),
        ({"T_std_C": -0.1}, "T_std_C"),
        ({"T_std_C": "0.5"}, "T_std_C"),
        ({"delta_rule": "gauss"}, "delta_rule"),
        ({"delta_count": 0}, "delta_count"),
        ({"delta_span_sd": 0.0}, "delta_span_sd"),
        ({"min_rel_std": 0.0}, "min_rel_std"),
        ({"floor_min": -1.0}, "floor_min"),
        ({"continuous": 1}, "continuous must be true or false"),
        ({"refine_count": 1}, "refine_count"),
        ({"refine_count": 65}, "refine_count"),
        ({"max_levels": -1}, "max_levels"),
        ({"resolution": 0.0}, "resolution"),
        ({"delta_rule": "hermite"}, "rule of the discrete prior"),
        ({"d_alpha_count": 1}, "FEM knots"),
    ],
)
def test_bad_grid_values_raise(settings, match):
    with pytest.raises(ConfigError, match=match) as info:
        BayesGrid(**settings)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("continuous", [False, True])
def test_a_dose_constant_beyond_one_raises(continuous):
    grid = BayesGrid(**{**TINY, "d_R_range": (0.0, 1.2), "continuous": continuous})
    with pytest.raises(ConfigError, match="d_R"):  # R_high 0.5 x 2.2 > 1
        grid_posterior(NOMINAL, DEPTH_M, U, np.zeros(U.size), CemSensor(), grid)


@pytest.mark.parametrize(
    ("u", "y", "match"),
    [
        (U, np.zeros(U.size - 1), "y must have the shape"),
        (U[:1], np.zeros(1), "K >= 1"),
        (np.where(np.arange(U.size) == 4, np.nan, U), np.zeros(U.size), "u_C contains NaN"),
        (U, np.full(U.size, np.inf), "infinite"),
    ],
)
@pytest.mark.parametrize("continuous", [False, True])
def test_bad_series_raise(u, y, match, continuous):
    grid = BayesGrid(**{**TINY, "continuous": continuous})
    with pytest.raises(DataError, match=match):
        grid_posterior(NOMINAL, DEPTH_M, u, y, CemSensor(), grid)


def test_grid_nodes_and_delta_rules():
    grid = BayesGrid()
    for nodes in (grid.d_alpha_nodes, grid.d_R_nodes, grid.shift_nodes):
        assert nodes.size == 13 and np.any(np.abs(nodes) < 1e-15)  # 0 is a node
    np.testing.assert_allclose(grid.d_alpha_nodes[[4, 8, 10]], [-0.1, 0.1, 0.2], atol=1e-15)
    np.testing.assert_allclose(grid.shift_nodes[[4, 8, 11]], [-0.2, 0.2, 0.5], atol=1e-15)
    for rule in ("grid", "hermite"):
        x, w = BayesGrid(delta_rule=rule, delta_count=41, continuous=False).delta_nodes()
        assert w.sum() == pytest.approx(1.0)
        assert w @ x == pytest.approx(0.0, abs=1e-12)
        assert w @ x**2 == pytest.approx(0.25, rel=5e-3)  # the prior variance, 0.5^2
    x, w = BayesGrid(T_std_C=0.0).delta_nodes()
    assert x.tolist() == [0.0] and w.tolist() == [1.0]
    assert BayesGrid(**TINY).size == 36
    assert BayesGrid(**{**TINY, "continuous": True}).size == 12  # the shift is integrated
    assert BayesGrid(d_alpha_range=(0.1, 0.1), d_alpha_count=1).d_alpha_nodes.tolist() == [0.1]


def test_condition_posterior_is_the_grid_posterior_of_the_nominal_plant(rng):
    study = study_from_dict(
        {
            "name": "bayes",
            "runs": 1,
            "steps": K,
            "plant": {"dim": 1, "cells_x": 20, "depth_m": DEPTH_M},
            "prior": {"T_std_C": 0.3},
            "measurement": {"floor_min": 0.01},
            "conditions": [
                {"d_alpha": 0.1, "random_halfwidth": 0.2, "noise": "gaussian", "shift": 0.05}
            ],
            "estimators": [{"name": "ekf"}],
        }
    )
    cond = study.conditions[0]
    assert nominal_plant(study) == study_truth(study, Condition(name="nominal"))[0]
    truth_plant, law = study_truth(study, cond)
    _, cem = _truth(truth_plant, U)
    y = law.sample(cem, rng)
    grid = BayesGrid.for_study(study, d_alpha_count=3, d_R_count=3, shift_count=3, delta_count=5)
    assert (grid.T_std_C, grid.floor_min, grid.delta_count) == (0.3, 0.01, 5)
    got = condition_posterior(study, cond, U, y, grid)
    want = grid_posterior(
        NOMINAL, DEPTH_M, U, y, CemSensor(random_halfwidth=0.2, noise="gaussian"), grid
    )
    for name, arr in _moments(got).items():
        np.testing.assert_array_equal(arr, _moments(want)[name], err_msg=name)


# ------------------------------------------------------------------ the continuous prior

#: Every unknown of the continuous prior fixed (zero-width ranges, a known body).
FIXED = dict(
    d_alpha_range=(0.1, 0.1),
    d_alpha_count=1,
    d_R_range=(0.0, 0.0),
    d_R_count=1,
    shift_range=(0.05, 0.05),
    shift_count=1,
    T_std_C=0.0,
)


def _midpoints(lo: float, hi: float, n: int) -> np.ndarray:
    return lo + (np.arange(n) + 0.5) * (hi - lo) / n


def _log_densities(y: float, cem: np.ndarray, shift: np.ndarray, law, grid) -> np.ndarray:
    """:func:`_log_density` over arrays of doses and shifts."""
    sigma = max(law.random_halfwidth / math.sqrt(3.0), grid.min_rel_std)
    h = np.sqrt(cem * cem + grid.floor_min**2)
    if law.noise == "uniform":
        half = math.sqrt(3.0) * sigma * h
        inside = np.abs(y - cem * (1.0 + shift)) <= half
        return np.where(inside, -np.log(2.0 * half), -np.inf)
    sd = sigma * h
    z = (y - cem * (1.0 + shift)) / sd
    return -0.5 * z * z - np.log(sd) - 0.5 * math.log(2.0 * math.pi)


def _quadrature_moments(log_w: np.ndarray, values: dict[str, np.ndarray]) -> dict:
    """Mean and sd of each value (broadcast to ``log_w``) under the weights ``exp(log_w)``."""
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    out = {}
    for name, v in values.items():
        v = np.broadcast_to(v, w.shape)
        mean = float(np.sum(w * v))
        out[name] = (mean, math.sqrt(max(float(np.sum(w * (v - mean) ** 2)), 0.0)))
    return out


@pytest.mark.parametrize(
    "base",
    [PlantConfig(domain=DOMAIN), PlantConfig(domain=Domain(dim=2, cells_x=20, cells_y=2))],
    ids=["1d", "2d"],
)
def test_interpolated_step_responses_are_the_fem_between_knots(base):
    """The continuous prior's ``d_alpha`` between its 13 FEM knots: measured within 2e-5 C.

    (Seven knots miss by 2e-4 C, four by 2e-3 C.)
    """
    knots = BayesGrid().d_alpha_nodes
    a = np.array([-0.2875, -0.13, 0.0123, 0.125, 0.2917])
    deltas = np.array([0.0, -0.9])
    got = family_temperatures(base, DEPTH_M, U, a, deltas, knots=knots)
    want = family_temperatures(base, DEPTH_M, U, a, deltas)
    np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-4)
    on_knots = knots[[2, 7]]
    np.testing.assert_allclose(
        family_temperatures(base, DEPTH_M, U, on_knots, deltas, knots=knots),
        family_temperatures(base, DEPTH_M, U, on_knots, deltas),
        rtol=0.0,
        atol=1e-12,
    )


@pytest.mark.parametrize("noise", ["uniform", "gaussian"])
def test_the_shift_is_integrated_exactly(noise, rng):
    """Only the shift unknown: its posterior against quadrature of the written-out likelihood.

    The truth's shift sits near the range's end, so the prior's truncation matters.
    """
    grid = BayesGrid(**{**FIXED, "shift_range": (-0.3, 0.3)})
    law = CemSensor(random_halfwidth=0.2, noise=noise)
    T, cem = _truth(_plant(0.1, 0.0, 0.0), U)
    y = _readings(cem, law, 0.27, rng)
    y[[5, 20]] = np.nan
    post = grid_posterior(NOMINAL, DEPTH_M, U, y, law, grid)
    s = _midpoints(-0.3, 0.3, 200_000)
    log_l = np.zeros(s.size)
    want = []
    for k in range(U.size):
        if not math.isnan(y[k]):
            log_l += _log_densities(y[k], cem[k], s, law, grid)
        want.append(_quadrature_moments(log_l, {"s": s})["s"])
    want = np.array(want)
    np.testing.assert_allclose(post.shift_mean, want[:, 0], rtol=0.0, atol=1e-5)
    np.testing.assert_allclose(post.shift_std, want[:, 1], rtol=2e-3, atol=1e-6)
    np.testing.assert_allclose(post.T_mean_C, T, rtol=0.0, atol=1e-10)
    np.testing.assert_allclose(post.cem_mean_min, cem, rtol=1e-10, atol=1e-14)
    assert np.all(post.T_std_C == 0.0) and post.n_unresolved == 0
    assert want[-1, 1] < 0.3 * want[1, 1]  # the readings narrow it


#: An off-node truth of the two-unknown checks.
OFF_NODE = {"d_alpha": 0.0731, "d_R": -0.0437, "delta": 0.213}


def _fine_quadrature(free, y, law, grid, cells=400):
    """Posterior moments at each step by the midpoint rule on ``cells`` per free axis."""
    a = _midpoints(-0.3, 0.3, cells) if "d_alpha" in free else np.array([OFF_NODE["d_alpha"]])
    R = _midpoints(-0.3, 0.3, cells) if "d_R" in free else np.array([OFF_NODE["d_R"]])
    span = grid.delta_span_sd * grid.T_std_C
    d = _midpoints(-span, span, cells) if "delta" in free else np.zeros(1)  # a known body
    T = family_temperatures(NOMINAL, DEPTH_M, U, a, d, knots=grid.d_alpha_nodes)
    R_high = np.array([NOMINAL.cem.with_errors(float(r)).R_high for r in R])
    cem = family_doses(T, NOMINAL.scheme.dt_s, R_high, NOMINAL)  # (n_a, n_R, n_d, K + 1)
    log_w = np.zeros(cem.shape[:-1])
    if "delta" in free:
        log_w -= 0.5 * (d / grid.T_std_C) ** 2
    shift = grid.shift_range[0]
    rows = []
    for k in range(U.size):
        log_w += _log_densities(y[k], cem[..., k], shift, law, grid)
        rows.append(
            _quadrature_moments(
                log_w,
                {
                    "T": T[:, None, :, k],
                    "d_alpha": a[:, None, None],
                    "d_R": R[None, :, None],
                    "delta": d[None, None, :],
                },
            )
        )
    return {n: np.array([r[n] for r in rows]) for n in rows[0]}


@pytest.mark.parametrize(
    ("free", "noise"),
    [
        (("d_alpha", "delta"), "uniform"),
        (("d_R", "delta"), "uniform"),
        (("d_alpha", "d_R"), "uniform"),
        (("d_alpha", "delta"), "gaussian"),
    ],
)
def test_the_adaptive_grids_against_a_fine_fixed_one(free, noise, rng):
    """Two unknowns (the shift known), the truth off every node: the adaptive grids against
    the midpoint rule on 400 x 400 cells of the prior (6 or more per posterior sd).

    With the shift known the uniform law's consistent set has hard walls, the
    hardest case. Measured (max / mean over the steps, in posterior sds): the
    mean of ``T`` within 0.05 / 0.014, 0.11 / 0.037, 0.07 / 0.024 for the three
    uniform cases, its sd within 6 % / 1.4 %; the plain midpoint rule (no
    averaging of the walls over the cells) missed by up to 0.33 / 0.16.
    """
    settings: dict[str, object] = {**FIXED, "T_std_C": 0.5 if "delta" in free else 0.0}
    for name in ("d_alpha", "d_R"):
        if name in free:
            settings.update({f"{name}_range": (-0.3, 0.3), f"{name}_count": 13})
        else:
            settings.update({f"{name}_range": (OFF_NODE[name],) * 2})
    grid = BayesGrid(**settings)
    law = CemSensor(random_halfwidth=0.5 if noise == "uniform" else 0.3, noise=noise)
    delta = OFF_NODE["delta"] if "delta" in free else 0.0
    _, cem = _truth(_plant(OFF_NODE["d_alpha"], OFF_NODE["d_R"], delta), U)
    y = _readings(cem, law, grid.shift_range[0], rng)
    post = grid_posterior(NOMINAL, DEPTH_M, U, y, law, grid)
    want = _fine_quadrature(free, y, law, grid)
    got = _moments(post)
    for name in ("T", *free):
        mean, sd = want[name][1:, 0], want[name][1:, 1]
        err = np.abs(got[name][1:, 0] - mean) / sd
        spread = np.abs(got[name][1:, 1] / sd - 1.0)
        assert err.max() <= 0.2 and err.mean() <= 0.06, (name, err.max(), err.mean())
        assert spread.max() <= 0.15 and spread.mean() <= 0.04, (name, spread.max(), spread.mean())
    assert post.n_unresolved == 0 and post.grid_index.max() > 0  # it refined


def test_bands_cover_truths_drawn_from_the_continuous_prior():
    """Calibration on truths drawn from the continuous prior (the studies' runs).

    Every truth is off the nodes. Measured: the bands cover 0.98 here; the
    discrete prior's posterior (``continuous=False``, the default counts) covers
    0.77 of the same truths, so the lower bound fails it.
    """
    grid = BayesGrid()
    steps, runs = 60, 20
    u = parse_protocol("step-off:40").values(steps + 1, 1.0)
    law = CemSensor(random_halfwidth=0.2)
    rng = np.random.default_rng(3)
    hits = []
    for _ in range(runs):
        a, R, s = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-0.6, 0.6)
        d = rng.normal(0.0, grid.T_std_C)
        T, cem = _truth(_plant(a, R, d), u)
        post = grid_posterior(NOMINAL, DEPTH_M, u, _readings(cem, law, s, rng), law, grid)
        assert post.n_unresolved == 0 and not post.fallback.any()
        hits.append(np.abs(post.T_mean_C - T)[1:] <= 1.96 * post.T_std_C[1:])
    coverage = float(np.mean(hits))
    assert 0.9 <= coverage <= 0.995, coverage


def test_continuous_without_a_consistent_node_falls_back_and_flags(rng):
    """A shift far outside the range: no node is consistent with the uniform law; the
    refinement gives up, and from that step on the Gaussian law's posterior is given,
    finite and flagged."""
    grid = BayesGrid(shift_range=(-0.1, 0.1), max_levels=2)
    law = CemSensor(random_halfwidth=0.05)  # above the floor: the uniform law
    _, cem = _truth(_plant(0.0, 0.0, 0.0), U)
    post = grid_posterior(NOMINAL, DEPTH_M, U, _readings(cem, law, 0.5, rng), law, grid)
    assert 0 < post.n_fallback < U.size
    first = int(np.argmax(post.fallback))
    assert post.fallback[first:].all() and post.unresolved[first:].all()
    assert not post.unresolved[:first].any()
    for name, got in _moments(post).items():
        assert np.all(np.isfinite(got)), name
    assert np.all(np.abs(post.shift_mean) <= 0.1)


def test_continuous_grids_too_coarse_flag_what_they_cannot_resolve(rng):
    """Two cells per axis, never refined for a step (``max_levels=0``): the steps no grid
    resolves are flagged (and finite); the defaults resolve every step of the same data."""
    law = CemSensor(random_halfwidth=0.2)
    _, cem = _truth(_plant(0.0731, -0.0437, 0.213), U)
    y = _readings(cem, law, 0.05, rng)
    coarse = grid_posterior(NOMINAL, DEPTH_M, U, y, law, BayesGrid(refine_count=2, max_levels=0))
    fine = grid_posterior(NOMINAL, DEPTH_M, U, y, law, BayesGrid())
    assert coarse.n_unresolved > 0 and fine.n_unresolved == 0
    assert np.all(np.isfinite(coarse.T_mean_C)) and np.all(np.isfinite(coarse.T_std_C))
    assert fine.grid_index.max() > 0 and coarse.grid_index[0] == fine.grid_index[0] == 0


def test_the_floor_takes_the_gaussian_law(rng):
    """Where ``min_rel_std`` sets the noise (a noise-free sensor included) the likelihood is
    the Gaussian's, whatever the condition's law: the same posterior as a Gaussian sensor's."""
    _, cem = _truth(_plant(0.1, 0.0, 0.0), U)
    for grid in (BayesGrid(**TINY), BayesGrid()):  # the discrete prior and the continuous
        for r in (0.0, 0.02):
            y = _readings(cem, CemSensor(random_halfwidth=r), 0.0, rng)
            post = {
                noise: grid_posterior(
                    NOMINAL, DEPTH_M, U, y, CemSensor(random_halfwidth=r, noise=noise), grid
                )
                for noise in ("uniform", "gaussian")
            }
            np.testing.assert_array_equal(post["uniform"].T_mean_C, post["gaussian"].T_mean_C)
            assert likelihood_law(CemSensor(random_halfwidth=r), grid) == "gaussian"
    grid = BayesGrid()
    assert likelihood_law(CemSensor(random_halfwidth=0.05), grid) == "uniform"
    assert likelihood_law(CemSensor(random_halfwidth=0.05, noise="gaussian"), grid) == "gaussian"
