"""The oracle safety governor: the largest safe input each step, on the true FEM plant."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from control import ControlContext, make_controller, needs_estimator
from control.governor import largest_safe_input
from plant import Domain, PlantConfig
from plant.errors import ConfigError
from plant.target import TargetPlant

#: The 1D plant: the same physics as the paper's 2D one, fast enough for a unit test.
PLANT_1D = PlantConfig(domain=Domain(dim=1))


def test_largest_safe_input_solves_the_affine_forecast() -> None:
    # forecast at 37 and at 70; the second entry binds: 44 + (47 - 44) (u - 37) / 33 <= 45
    low = np.array([40.0, 44.0, 43.0])
    high = np.array([41.0, 47.0, 43.0])
    assert largest_safe_input(low, high, 37.0, 70.0, 45.0) == pytest.approx(37.0 + 11.0)
    # nothing rises: full power
    assert largest_safe_input(low, low, 37.0, 70.0, 45.0) == 70.0
    # even off is too hot: no safe input
    assert largest_safe_input(low + 2.0, high, 37.0, 70.0, 45.0) is None


def _run(config: PlantConfig, body_offset_C: float, **settings):
    plant = TargetPlant(config, 1800, 0.005, (), body_offset_C)
    ctx = ControlContext(dt_s=1.0, steps=1500, dynamics=None, plant=plant)
    gov = make_controller("governor", ctx, {"margin_C": 0.1, "cem_target_min": 70.0, **settings})
    T, u = [plant.truth.T_C], []
    for k in range(1500):
        u.append(gov.act(float(k), None, np.array([np.nan])))
        T.append(plant.step(u[-1]).T_C)
        if gov.stop_reason != "none":
            break
    return gov, np.array(T), np.array(u), plant


@pytest.mark.parametrize("body_offset_C", [0.0, 0.8])
def test_the_governor_ablates_and_never_passes_its_limit(body_offset_C: float) -> None:
    gov, T, u, plant = _run(PLANT_1D, body_offset_C)
    assert gov.stop_reason == "necrosis"
    assert plant.truth.CEM_min >= 70.0
    assert T.max() <= 45.9
    assert T.max() >= 45.85  # it rides the limit
    assert np.all((u >= 37.0) & (u <= 70.0))
    # what it leaves behind after the switch-off stays safe too
    coast = plant.forecast_T_C(np.full(200, 37.0))
    assert coast.max() <= 45.9


def test_each_input_is_the_largest_safe_one() -> None:
    """0.05 C more at any step of the ride would have passed the limit after a switch-off."""
    plant = TargetPlant(PLANT_1D, 400, 0.005)
    ctx = ControlContext(dt_s=1.0, steps=300, dynamics=None, plant=plant)
    gov = make_controller("governor", ctx, {"margin_C": 0.1, "cem_target_min": 0.0})
    for k in range(250):
        u = gov.act(float(k), None, np.array([np.nan]))
        if u < 70.0:
            more = plant.forecast_T_C(np.array([u + 0.05] + [37.0] * 120))
            assert more.max() > 45.9 - 1e-3
        plant.step(u)


def test_a_slower_tissue_takes_longer() -> None:
    slow = dataclasses.replace(PLANT_1D, tissue=PLANT_1D.tissue.with_errors(-0.2))
    _, T_nominal, _, _ = _run(PLANT_1D, 0.0)
    _, T_slow, _, _ = _run(slow, 0.0)
    assert T_slow.size > T_nominal.size


def test_needs_the_true_plant_and_validates_settings() -> None:
    assert not needs_estimator("governor")
    with pytest.raises(ConfigError, match="needs the true plant"):
        make_controller("governor", ControlContext(dt_s=1.0, steps=10, dynamics=None))
    ctx = ControlContext(dt_s=1.0, steps=10, dynamics=None, plant=TargetPlant(PLANT_1D, 20, 0.005))
    with pytest.raises(ConfigError, match="input range"):
        make_controller("governor", ctx, {"u_min_C": 50.0, "u_max_C": 40.0})
    with pytest.raises(ConfigError, match="margin_C"):
        make_controller("governor", ctx, {"margin_C": -1.0})
