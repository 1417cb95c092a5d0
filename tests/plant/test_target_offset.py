"""The body-temperature offset of :class:`plant.target.TargetPlant` against a direct FEM solve."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from plant.bioheat import BioheatStepper
from plant.dataset import simulate_at_depth
from plant.dose import cem43_increment_scalar
from plant.error_models import build_plant
from plant.errors import ConfigError
from plant.target import TargetPlant
from plant.tissue import BRAIN

DEPTH_M = 0.005
STEPS = 120


def _inputs() -> np.ndarray:
    t = np.arange(STEPS)
    return np.where(t < 80, 60.0 + 10.0 * np.sin(t / 9.0), 37.0)


@pytest.mark.parametrize("perfusion", [0.0, 5.0])
@pytest.mark.parametrize("offset_C", [-0.7, 0.45])
def test_offset_body_equals_fem_of_a_warmer_body(offset_C: float, perfusion: float) -> None:
    """Tissue and blood at 37 + delta: the FEM solved from that field, stepped directly."""
    tissue = dataclasses.replace(BRAIN, perfusion_kg_per_m3_s=perfusion)
    nominal = build_plant(dim=1, cells_x=40, tissue=tissue)
    warm_tissue = dataclasses.replace(tissue, T_blood_C=tissue.T_blood_C + offset_C)
    warm = build_plant(dim=1, cells_x=40, tissue=warm_tissue)
    direct = BioheatStepper(warm.operator(), 1, (DEPTH_M, 0.002))
    plant = TargetPlant(nominal, STEPS, DEPTH_M, (DEPTH_M, 0.002), body_offset_C=offset_C)

    T_direct = [float(direct.readout()[0, 0])]
    truths = [plant.reset()]
    for u in _inputs():
        T_direct.append(float(direct.step(u)[0, 0]))
        truths.append(plant.step(u))
    T = np.array([tr.T_C for tr in truths])
    np.testing.assert_allclose(T, T_direct, atol=1e-9)
    assert T[0] == pytest.approx(37.0 + offset_C, abs=1e-12)
    np.testing.assert_allclose([tr.profile_C[0] for tr in truths], T, atol=1e-9)
    # The dose is that of the offset temperatures (trapezoid rule).
    cem = sum(
        cem43_increment_scalar(0.5 * (a + b), nominal.scheme.dt_s, nominal.cem)
        for a, b in itertools.pairwise(T_direct)
    )
    assert truths[-1].CEM_min == pytest.approx(cem, rel=1e-9)
    assert cem > 0.01
    # ``simulate_at_depth`` (``necrotherm simulate --body-temperature``) agrees
    T_sim, cem_sim = simulate_at_depth(_inputs(), DEPTH_M, nominal, body_offset_C=offset_C)
    np.testing.assert_allclose(T_sim, T_direct, atol=1e-9)
    assert cem_sim[-1] == pytest.approx(cem, rel=1e-9)


def test_forecast_of_an_offset_body_is_its_future() -> None:
    nominal = build_plant(dim=1, cells_x=40)
    plant = TargetPlant(nominal, STEPS, DEPTH_M, body_offset_C=0.3)
    u = _inputs()
    for v in u[:30]:
        plant.step(v)
    forecast = plant.forecast_T_C(u[30:])
    future = [plant.step(v).T_C for v in u[30:]]
    np.testing.assert_allclose(forecast, future, atol=1e-12)


def test_zero_offset_is_bit_identical_and_non_finite_is_refused() -> None:
    nominal = build_plant(dim=1, cells_x=40)
    a, b = TargetPlant(nominal, STEPS, DEPTH_M), TargetPlant(nominal, STEPS, DEPTH_M, (), 0.0)
    for u in _inputs():
        assert a.step(u) == b.step(u)
    with pytest.raises(ConfigError, match="finite"):
        TargetPlant(nominal, STEPS, DEPTH_M, body_offset_C=float("nan"))
