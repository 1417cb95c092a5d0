"""Regulated datasets: inputs as a safety governor gives them, long holds at the target."""

from __future__ import annotations

import numpy as np
import pytest

from plant import Domain, PlantConfig
from plant.bioheat import simulate_superposition, step_response
from plant.dataset import (
    REGULATED_HORIZON_STEPS,
    governed_inputs,
    make_regulated_dataset,
    regulated_inputs,
)
from plant.errors import ConfigError

SMALL = PlantConfig(domain=Domain(dim=1, cells_x=60))
K = 400


def _responses():
    free, unit = step_response(SMALL.operator(), K + REGULATED_HORIZON_STEPS, (0.005,))
    return free[:, 0], unit[:, 0]


@pytest.mark.parametrize("level_C", [43.0, 47.5])
def test_the_governor_rides_its_level_and_never_passes_it(level_C: float) -> None:
    free, unit = _responses()
    level = np.full((2, K), level_C)
    u = governed_inputs(free, unit, level, np.array([70.0, 55.0]), np.array([K, 250]))
    T = simulate_superposition(u, SMALL.operator(), (0.005,))[..., 0]
    assert T.max() <= level_C + 1e-9
    # it holds the target near the level (a governor's bang-bang keeps it within a few
    # tenths of a degree below) for most of the treatment
    riding = np.abs(T[0, 1:] - level_C) < 0.6
    assert riding[150:].mean() > 0.9
    assert np.all((u >= 37.0) & (u <= np.array([[70.0], [55.0]]) + 1e-12))
    assert np.all(u[1, 250:] == 37.0)  # off after its end
    # full power first, from rest: the governor is the largest safe input
    assert u[0, 0] == 70.0 and u[1, 0] == 55.0


def test_switching_off_after_any_step_keeps_the_peak_under_the_level() -> None:
    """The governor's promise, checked at every step by simulating the switch-off."""
    free, unit = _responses()
    level = np.full((1, 120), 45.0)
    u = governed_inputs(free, unit, level, np.array([70.0]), np.array([120]))
    for k in range(0, 120, 7):
        stopped = np.r_[u[0, : k + 1], np.full(REGULATED_HORIZON_STEPS, 37.0)]
        T = simulate_superposition(stopped, SMALL.operator(), (0.005,))[..., 0]
        assert T.max() <= 45.0 + 1e-9


def test_regulated_inputs_are_seeded_long_holds_in_range() -> None:
    a = regulated_inputs(SMALL, 6, K, np.random.default_rng(3))
    b = regulated_inputs(SMALL, 6, K, np.random.default_rng(3))
    c = regulated_inputs(SMALL, 6, K, np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (6, K) and a.min() >= 37.0 and a.max() <= 70.0
    T = simulate_superposition(a, SMALL.operator(), (0.005,))[..., 0]
    assert T.max() <= 51.5 + 1e-9  # the highest level: 50 C and 1.5 C of modulation
    assert np.median((T > 42.0).sum(axis=1)) > 0.3 * K  # long holds, not excursions


def test_the_dataset_records_its_seed_and_refuses_no_episodes() -> None:
    ds = make_regulated_dataset(SMALL, n_episodes=3, steps=60, seed=2)
    assert ds.name == "regulated" and ds.meta["seed"] == 2
    assert ds.u_C.shape == (3, 60) and ds.T_C.shape == (3, 61)
    with pytest.raises(ConfigError, match="n_episodes"):
        make_regulated_dataset(SMALL, n_episodes=0, steps=60)


def test_parametric_regulated_episodes_are_under_their_own_errors() -> None:
    from plant.dataset import simulate_at_depth
    from plant.dose import cumulative_cem43

    nominal = make_regulated_dataset(SMALL, n_episodes=6, steps=80, seed=5)
    ds = make_regulated_dataset(SMALL, n_episodes=6, steps=80, seed=5, halfwidth=0.3, n_alpha=3)
    assert ds.name == "parametric-regulated" and ds.meta["alpha_values"] == [-0.3, 0.0, 0.3]
    np.testing.assert_array_equal(ds.u_C, nominal.u_C)  # the governor's nominal inputs
    d_alpha, d_R = ds.parameters["d_alpha"], ds.parameters["d_R"]
    assert set(d_alpha) <= {-0.3, 0.0, 0.3} and np.all(np.abs(d_R) <= 0.3)
    for i in range(6):  # each episode is the plant with its own diffusivity and R_high
        plant = SMALL.__class__(
            domain=SMALL.domain, tissue=SMALL.tissue.with_errors(float(d_alpha[i]))
        )
        T = simulate_at_depth(ds.u_C[i : i + 1], 0.005, plant)[0][0]
        np.testing.assert_allclose(ds.T_C[i], T, atol=1e-9)
        cem = cumulative_cem43(T, 1.0, SMALL.cem.with_errors(float(d_R[i])))
        np.testing.assert_allclose(ds.cem_min[i], cem, rtol=1e-12)
    with pytest.raises(ConfigError, match="halfwidth"):
        make_regulated_dataset(SMALL, n_episodes=2, steps=20, halfwidth=1.5)
