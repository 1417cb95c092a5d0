"""A recorded plant replays the truth of a record, for the inputs it saw and no others."""

from __future__ import annotations

import numpy as np
import pytest

from control import ControlContext, ProtocolPlayback, RecordedPlant, simulate
from plant import Domain, PlantConfig
from plant.protocols import parse as parse_protocol
from plant.sensors import CemSensor, SampledSensor
from plant.target import TargetPlant

STEPS = 40


def _record(plant):
    plan = parse_protocol("step-off:20").values(STEPS + 1, plant.dt_s)
    sensor = SampledSensor(CemSensor(random_halfwidth=0.2), STEPS, np.random.default_rng(4))
    playback = ProtocolPlayback(
        ControlContext(dt_s=plant.dt_s, steps=STEPS, dynamics=None, plan_C=plan)
    )
    return simulate(plant, sensor, None, playback, STEPS, np.random.default_rng(5)), plan


def test_a_replay_is_the_plant_it_recorded_under_the_same_inputs() -> None:
    config = PlantConfig(domain=Domain(dim=1, cells_x=20))
    fem = TargetPlant(config, STEPS, 0.003, (), 0.3)
    record, _ = _record(fem)
    replayed, _ = _record(RecordedPlant(record, fem.dt_s))
    for name in ("u_C", "T_true_C", "cem_true_min", "y"):
        np.testing.assert_array_equal(getattr(replayed, name), getattr(record, name))
    assert record.cem_true_min[-1] > 0.0  # the protocol heats: the dose is not trivially 0


def test_a_replay_refuses_other_inputs_and_steps_past_its_end() -> None:
    config = PlantConfig(domain=Domain(dim=1, cells_x=20))
    record, plan = _record(TargetPlant(config, STEPS, 0.003))
    plant = RecordedPlant(record, 1.0)
    plant.reset()
    plant.step(plan[0])
    with pytest.raises(ValueError, match="applied"):
        plant.step(plan[1] + 1e-9)
    plant.reset()
    for u in plan[:STEPS]:
        plant.step(u)
    with pytest.raises(ValueError, match="ends"):
        plant.step(plan[STEPS])
