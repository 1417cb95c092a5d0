"""The errors of real monitoring: perfusion the model ignores, a detection floor, sensor timing."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant.detection_floor import DetectionFloor, FlooredSensor
from plant.error_models import ERROR_MODELS, build_plant, error_model, wrap_sensor
from plant.errors import ConfigError
from plant.perfusion import Perfusion
from plant.sensor_timing import SensorTiming, TimedSensor, latency_steps
from plant.target import TargetPlant, Truth
from plant.tissue import BRAIN


def test_the_three_are_registered_by_name() -> None:
    assert {"perfusion", "timing", "detection_floor"} <= set(ERROR_MODELS.available())
    assert error_model("perfusion", {"perfusion_kg_per_m3_s": 8.0}) == Perfusion(8.0)
    assert error_model("timing", {"frame_interval_s": 3, "latency_s": 2}) == SensorTiming(3, 2)
    assert error_model("detection_floor", {"floor_min": 0.1}) == DetectionFloor(0.1)


def test_perfusion_reaches_the_plant_only_and_cools_the_target() -> None:
    errors = [error_model("diffusivity", {"d_alpha": 0.2}), Perfusion(8.0)]
    config = build_plant(dim=1, cells_x=60, errors=errors)
    assert config.tissue.perfusion_kg_per_m3_s == 8.0
    assert config.tissue.k_W_per_m_C == pytest.approx(BRAIN.k_W_per_m_C * 1.2)
    # the same plant as one built from a perfused tissue directly
    tissue = dataclasses.replace(BRAIN.with_errors(0.2), perfusion_kg_per_m3_s=8.0)
    direct = build_plant(dim=1, cells_x=60, tissue=tissue)
    plain = build_plant(dim=1, cells_x=60, errors=errors[:1])
    T = {}
    for name, c in (("error", config), ("direct", direct), ("plain", plain)):
        plant = TargetPlant(c, 200, 0.005)
        T[name] = [plant.step(70.0).T_C for _ in range(200)][-1]
    assert T["error"] == T["direct"]
    # 8 kg/m3/s (grey matter) carries heat away: after 200 s at 70 C, 5 mm is 7 C cooler
    assert 5.0 < T["plain"] - T["error"] < 9.0


def test_perfused_target_settles_at_the_pennes_steady_state() -> None:
    """theta'' = m^2 theta, theta(0) = 70 - 37, insulated at 20 mm: a cosh profile."""
    config = build_plant(dim=1, cells_x=200, errors=[Perfusion(8.0)])
    plant = TargetPlant(config, 3000, 0.005)
    T = [plant.step(70.0).T_C for _ in range(3000)][-1]
    t = config.tissue
    m = math.sqrt(t.perfusion_kg_per_m3_s * t.c_blood_J_per_kg_C / t.k_W_per_m_C)
    L = config.domain.depth_m
    theta = 33.0 * math.cosh(m * (L - 0.005)) / math.cosh(m * L)
    assert T - 37.0 == pytest.approx(theta, rel=5e-3)


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"perfusion_kg_per_m3_s": -1.0}, "perfusion_kg_per_m3_s must be >= 0"),
        ({"perfusion_kg_per_m3_s": 500.0}, "must be at most 100 kg/m3/s"),
        ({"perfusion_kg_per_m3_s": math.inf}, "must be a finite number"),
    ],
)
def test_perfusion_settings_are_checked(settings, message) -> None:
    with pytest.raises(ConfigError, match=message):
        error_model("perfusion", settings)


class _Fixed:
    """Reports the values given, one per step."""

    def __init__(self, values) -> None:
        self.values = values

    def observe(self, truth, k, rng):
        return np.array([self.values[k]])


def test_detection_floor_hides_faint_doses_and_adds_noise_to_the_rest() -> None:
    values = [0.0, 0.05, 0.099, 0.1, 0.5, math.nan, 2.0]
    sensor = DetectionFloor(floor_min=0.1, noise_std_min=0.03).sensor(_Fixed(values))
    assert isinstance(sensor, FlooredSensor)
    rng, ref = np.random.default_rng(3), np.random.default_rng(3)
    got = [sensor.observe(Truth(0.0, 0.0), k, rng)[0] for k in range(len(values))]
    noise = ref.normal(0.0, 0.03, size=len(values))  # one draw per step, seen or not
    assert np.isnan(got[:3]).all() and np.isnan(got[5])
    np.testing.assert_allclose(
        [got[3], got[4], got[6]], np.array([0.1, 0.5, 2.0]) + noise[[3, 4, 6]]
    )
    # without noise nothing is drawn: the run's other random numbers stay as they were
    quiet = DetectionFloor(floor_min=0.1).sensor(_Fixed(values))
    rng = np.random.default_rng(3)
    assert quiet.observe(Truth(0.0, 0.0), 4, rng)[0] == 0.5
    assert rng.normal() == np.random.default_rng(3).normal()
    with pytest.raises(ConfigError, match="noise_std_min must be >= 0"):
        DetectionFloor(0.1, -0.01)


def test_sensor_timing_wraps_the_sensor_and_says_its_latency() -> None:
    timing = SensorTiming(frame_interval_s=4.0, latency_s=3.0)
    sensor = wrap_sensor([timing], _Fixed(list(range(20))))
    assert isinstance(sensor, TimedSensor)
    assert (sensor.frame_steps, sensor.latency_steps) == (4, 3)
    got = [sensor.observe(Truth(0.0, 0.0), k, None)[0] for k in range(12)]
    assert [k for k, v in enumerate(got) if not math.isnan(v)] == [3, 7, 11]
    assert [got[3], got[7], got[11]] == [0.0, 4.0, 8.0]
    assert latency_steps([timing, Perfusion(1.0)]) == 3 and latency_steps([]) == 0


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"frame_interval_s": 0.5}, "frame_interval_s must be a whole number of 1 s steps"),
        ({"frame_interval_s": 0.0}, "frame_interval_s must be > 0"),
        ({"latency_s": 2.5}, "latency_s must be a whole number of 1 s steps"),
        ({"latency_s": -1.0}, "latency_s must be >= 0"),
        ({"latency_s": 1e6}, "latency_s must be at most 600 s"),
    ],
)
def test_sensor_timing_settings_are_checked(settings, message) -> None:
    with pytest.raises(ConfigError, match=message):
        error_model("timing", settings)


def test_a_floor_over_a_late_sensor_keeps_its_timing_visible() -> None:
    """The loop replays late frames only if it sees the latency, whatever the order."""
    timed = SensorTiming(frame_interval_s=2.0, latency_s=3.0)
    floored = wrap_sensor([timed, DetectionFloor(0.1)], _Fixed([1.0] * 12))
    assert isinstance(floored, FlooredSensor) and floored.latency_steps == 3
    assert [floored.acquires(k) for k in range(4)] == [True, False, True, False]
    got = [floored.observe(Truth(0.0, 0.0), k, None)[0] for k in range(8)]
    assert [k for k, v in enumerate(got) if not math.isnan(v)] == [3, 5, 7]
    plain = DetectionFloor(0.1).sensor(_Fixed([1.0]))
    assert plain.latency_steps == 0 and plain.acquires(5)
