"""FEM plant against analytic solutions, convergence rates and conservation laws."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.special import erfc

from plant import (
    BRAIN,
    BioheatOperator,
    BioheatStepper,
    Boundaries,
    Domain,
    ResponseStepper,
    TimeScheme,
    simulate,
    simulate_superposition,
)
from plant.errors import ConfigError

ALPHA = BRAIN.alpha_m2_per_s  # 0.51 / (1046 * 3630) = 1.343e-7 m^2/s


def semi_infinite_C(x_m: float, t_s: np.ndarray, T0: float = 37.0, Ts: float = 70.0) -> np.ndarray:
    """Surface stepped from T0 to Ts at t = 0 on a semi-infinite solid (Carslaw & Jaeger)."""
    t = np.maximum(np.asarray(t_s, dtype=float), 1e-12)
    return T0 + (Ts - T0) * erfc(x_m / (2.0 * np.sqrt(ALPHA * t)))


def test_reference_value_is_the_papers_geometry() -> None:
    # The 20 mm domain behaves as semi-infinite for t <= 100 s: the image term of the
    # far boundary at 35 mm is below 1e-4 C.
    assert semi_infinite_C(0.005, np.array([100.0]))[0] == pytest.approx(48.045, abs=1e-3)
    assert 33 * erfc(0.035 / (2 * np.sqrt(ALPHA * 100))) < 1e-4


@pytest.mark.parametrize("dim", [1, 2])
def test_step_matches_semi_infinite_solution(dim: int) -> None:
    op = BioheatOperator(Domain(dim=dim))
    T = simulate(np.full(100, 70.0), op, (0.005,))[0, :, 0]
    exact = semi_infinite_C(0.005, np.arange(101.0))
    assert T[100] == pytest.approx(exact[100], abs=0.05)
    assert np.max(np.abs(T - exact)) < 0.1
    # Tighter than the bound: the damped Crank-Nicolson scheme is within 2e-3 C.
    assert np.max(np.abs(T - exact)) < 2e-3


def test_boundary_value_acts_from_the_start_of_the_step() -> None:
    # A half-step-late boundary would track the analytic curve at t - 0.5 s, which
    # differs from the one at t by more than 0.03 C around 50-100 s; ours tracks t.
    op = BioheatOperator(Domain(dim=1))
    t = np.arange(101.0)
    T = simulate(np.full(100, 70.0), op, (0.005,))[0, :, 0]
    on_time = np.abs(T - semi_infinite_C(0.005, t))[50:].max()
    late = np.abs(T - semi_infinite_C(0.005, t - 0.5))[50:].max()
    assert on_time < 0.002
    assert late > 0.03


def _final_T(cells: int, dt_s: float, theta: float, horizon_s: float = 50.0) -> np.ndarray:
    scheme = TimeScheme(dt_s=dt_s, theta=theta, damping_fraction=0.0)
    op = BioheatOperator(Domain(dim=1, cells_x=cells), scheme=scheme)
    depths = np.linspace(0.0, 0.01, 11)  # nodes of every mesh below
    return simulate(np.full(round(horizon_s / dt_s), 70.0), op, depths)[0, -1]


@pytest.mark.parametrize(("theta", "order"), [(0.5, 2.0), (1.0, 1.0)])
def test_time_convergence_order(theta: float, order: float) -> None:
    ref = _final_T(400, 1 / 32, theta)
    err = [np.abs(_final_T(400, dt, theta) - ref).max() for dt in (2.0, 1.0, 0.5)]
    rates = np.log2(np.array(err[:-1]) / np.array(err[1:]))
    assert np.all(np.abs(rates - order) < 0.25), rates


def test_space_convergence_order() -> None:
    # P1 elements: nodal error falls at about h^2 (dt small enough not to matter).
    ref = _final_T(800, 0.25, 0.5)
    err = [np.abs(_final_T(c, 0.25, 0.5) - ref).max() for c in (20, 40, 80)]
    rates = np.log2(np.array(err[:-1]) / np.array(err[1:]))
    assert np.all(rates > 1.7), rates


def test_2d_midline_equals_1d_with_insulated_sides() -> None:
    u = np.where(np.arange(300) < 120, 70.0, 37.0)
    depths = (0.002, 0.005, 0.008)
    T1 = simulate(u, BioheatOperator(Domain(dim=1)), depths)
    T2 = simulate(u, BioheatOperator(Domain(dim=2, cells_y=4)), depths)
    assert np.max(np.abs(T1 - T2)) < 0.02


def test_2d_is_uniform_in_height_with_insulated_sides() -> None:
    op = BioheatOperator(Domain(dim=2, cells_y=4))
    fields = op.initial_field()
    for _ in range(60):
        fields = op.advance(fields, 70.0)
    x = op.node_x_m
    at_5mm = np.isclose(x, 0.005)
    assert np.ptp(fields[at_5mm, 0]) < 5e-3  # triangle diagonals break the symmetry slightly


def test_perfusion_relaxes_uniform_field_exponentially() -> None:
    tissue = dataclasses.replace(BRAIN, perfusion_kg_per_m3_s=5.0)
    op = BioheatOperator(
        Domain(dim=1, cells_x=20), tissue, TimeScheme(), Boundaries(surface="insulated")
    )
    fields = np.full((op.n_nodes, 1), 45.0)
    rate = tissue.perfusion_rate_per_s  # w_b c_b / (rho c) = 4.76e-3 1/s
    for _ in range(200):
        fields = op.advance(fields, 0.0)
    assert rate == pytest.approx(5.0 * 3617.0 / (1046.0 * 3630.0))
    expected = 37.0 + 8.0 * np.exp(-rate * 200.0)
    np.testing.assert_allclose(fields[:, 0], expected, rtol=0, atol=1e-4)
    # Exactly the scheme's amplification: backward Euler over 0.1 s, then CN over 0.9 s.
    h_be, h_cn = 0.1, 0.9
    g = (1 - rate * h_cn / 2) / (1 + rate * h_cn / 2) / (1 + rate * h_be)
    np.testing.assert_allclose(fields[:, 0], 37.0 + 8.0 * g**200, rtol=0, atol=1e-10)


def test_insulated_domain_conserves_energy_and_uniform_source_heats_linearly() -> None:
    op = BioheatOperator(
        Domain(dim=2, cells_x=40, cells_y=4),
        scheme=TimeScheme(),
        boundaries=Boundaries(surface="insulated"),
    )
    x = op.node_x_m
    fields = (37.0 + 20.0 * np.exp(-(((x - 0.004) / 0.002) ** 2)))[:, None]
    energy0 = float(np.asarray(op.M.sum(axis=0)).ravel() @ fields[:, 0])
    for _ in range(100):
        fields = op.advance(fields, 0.0)
    assert float(np.asarray(op.M.sum(axis=0)).ravel() @ fields[:, 0]) == pytest.approx(
        energy0, rel=1e-12
    )
    assert np.ptp(fields) < 20.0  # it diffused

    heated = dataclasses.replace(BRAIN, Q_W_per_m3=1e5)
    op_q = BioheatOperator(
        Domain(dim=1, cells_x=20), heated, TimeScheme(), Boundaries(surface="insulated")
    )
    f = op_q.initial_field()
    for _ in range(10):
        f = op_q.advance(f, 0.0)
    rise = 1e5 / (1046.0 * 3630.0) * 10.0  # Q t / (rho c)
    np.testing.assert_allclose(f[:, 0], 37.0 + rise, atol=1e-10)


def test_edges_held_at_body_temperature_cool_the_far_side() -> None:
    held = BioheatOperator(
        Domain(dim=1, depth_m=0.008, cells_x=80), boundaries=Boundaries(held_at_body=("deep",))
    )
    f = held.initial_field()
    for _ in range(2000):
        f = held.advance(f, 70.0)
    # Steady state of a rod between 70 C and 37 C is linear in depth.
    np.testing.assert_allclose(f[:, 0], 70.0 - 33.0 * held.node_x_m / 0.008, atol=0.02)


def test_batched_simulation_equals_episode_by_episode() -> None:
    op = BioheatOperator(Domain(cells_x=60, cells_y=2))
    rng = np.random.default_rng(1)
    u = rng.uniform(37.0, 70.0, size=(4, 40))
    batched = simulate(u, op, (0.003, 0.005))
    single = np.stack([simulate(row, op, (0.003, 0.005))[0] for row in u])
    np.testing.assert_allclose(batched, single, rtol=0, atol=1e-10)


def test_superposition_equals_direct_simulation() -> None:
    op = BioheatOperator(Domain(cells_x=60, cells_y=2))
    rng = np.random.default_rng(2)
    u = rng.uniform(37.0, 70.0, size=(5, 80))
    np.testing.assert_allclose(
        simulate_superposition(u, op, (0.005, 0.01)),
        simulate(u, op, (0.005, 0.01)),
        rtol=0,
        atol=1e-10,
    )


def test_stepper_equals_simulate_and_resets() -> None:
    op = BioheatOperator(Domain(dim=1))
    u = np.stack([np.full(30, 70.0), np.linspace(37, 70, 30), np.full(30, 50.0)])
    stepper = BioheatStepper(op, n_runs=3, depths_m=(0.005,))
    out = np.stack([stepper.step(u[:, k])[:, 0] for k in range(30)], axis=1)
    np.testing.assert_allclose(out, simulate(u, op)[:, 1:, 0], rtol=0, atol=1e-12)
    stepper.reset()
    assert stepper.k == 0
    np.testing.assert_array_equal(stepper.readout(), 37.0)


def test_bad_parameters_raise_one_line_errors() -> None:
    with pytest.raises(ConfigError, match="positive"):
        dataclasses.replace(BRAIN, k_W_per_m_C=-0.5)
    with pytest.raises(ConfigError, match="theta"):
        TimeScheme(theta=0.3)
    with pytest.raises(ConfigError, match="unknown boundary"):
        Boundaries(held_at_body=("left",))
    with pytest.raises(ConfigError, match="readout depths"):
        BioheatOperator(Domain(dim=1)).readout_matrix(np.array([0.03]))
    with pytest.raises(ConfigError, match="shape"):
        BioheatStepper(BioheatOperator(Domain(dim=1)), n_runs=2).step(np.ones(3))


def test_modelling_error_scales_diffusivity_without_mutating() -> None:
    hot = BRAIN.with_errors(0.2)
    assert hot.alpha_m2_per_s == pytest.approx(1.2 * BRAIN.alpha_m2_per_s)
    assert BRAIN.k_W_per_m_C == 0.51
    assert hot.rho_kg_per_m3 == BRAIN.rho_kg_per_m3


def test_response_stepper_equals_field_stepper() -> None:
    op = BioheatOperator(Domain(cells_x=60, cells_y=2))
    rng = np.random.default_rng(5)
    fields = BioheatStepper(op, n_runs=3, depths_m=(0.004, 0.005))
    response = ResponseStepper(op, n_runs=3, max_steps=60, depths_m=(0.004, 0.005))
    for _ in range(60):
        u = rng.uniform(37.0, 70.0, size=3)
        np.testing.assert_allclose(response.step(u), fields.step(u), rtol=0, atol=1e-10)
    with pytest.raises(ConfigError, match="horizon"):
        response.step(np.full(3, 50.0))
    response.reset()
    np.testing.assert_array_equal(response.readout(), 37.0)


def test_response_stepper_forecast_equals_stepping_on() -> None:
    """The forecast's convolutions at once equal the steps they stand for, for several
    runs and depths, from the start, mid-way and up to the horizon."""
    op = BioheatOperator(Domain(dim=1))
    rng = np.random.default_rng(3)
    history = rng.uniform(37.0, 70.0, size=(35, 3))
    for k in (0, 17, 35):
        a = ResponseStepper(op, n_runs=3, max_steps=50, depths_m=(0.004, 0.005))
        b = ResponseStepper(op, n_runs=3, max_steps=50, depths_m=(0.004, 0.005))
        for u in history[:k]:
            a.step(u)
            b.step(u)
        plan = rng.uniform(37.0, 70.0, size=(3, 50 - k))
        got = a.forecast(plan)
        want = np.stack([b.step(plan[:, i]) for i in range(plan.shape[1])], axis=1)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        with pytest.raises(ConfigError, match="horizon"):
            a.forecast(np.full(50 - k + 1, 50.0))


def test_response_stepper_forecast_leaves_state_unchanged() -> None:
    op = BioheatOperator(Domain(dim=1))
    a = ResponseStepper(op, n_runs=1, max_steps=80)
    for _ in range(40):
        a.step(70.0)
    before = a.readout().copy()
    future = a.forecast(np.full(30, 37.0))
    np.testing.assert_array_equal(a.readout(), before)
    assert a.k == 40
    b = BioheatStepper(op, n_runs=1)
    for _ in range(40):
        b.step(70.0)
    direct = np.stack([b.step(37.0) for _ in range(30)], axis=1)
    np.testing.assert_allclose(future, direct, rtol=0, atol=1e-10)
    # the tissue keeps heating after the switch-off (thermal inertia)
    assert future[0, :, 0].max() > before[0, 0] + 0.3
