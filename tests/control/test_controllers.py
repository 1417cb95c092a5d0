"""The controllers on their own: what each decides from the time, the belief and the measurement."""

from __future__ import annotations

import numpy as np
import pytest

from control import (
    CONTROLLERS,
    NO_STOP,
    OFF_C,
    ControlContext,
    SimulationRecord,
    make_controller,
    needs_estimator,
    simulate,
)
from estimators import Gaussian
from plant.errors import ConfigError


class _Names:
    """A stand-in model: only its state names matter to the stop rules built here."""

    dt_s = 1.0

    def __init__(self, *names: str) -> None:
        self.state_names = names


def _context(plan=None, plant=None, names=("T_C", "CEM_min")) -> ControlContext:
    return ControlContext(dt_s=1.0, steps=10, dynamics=_Names(*names), plan_C=plan, plant=plant)


def _belief(T_C: float, names=("T_C", "CEM_min")) -> Gaussian:
    mean = np.zeros(len(names))
    mean[names.index("T_C")] = T_C
    return Gaussian(mean, np.eye(len(names)) * 1e-4)


NO_Y = np.array([0.0])


def test_paper_stop_reads_T_by_name_and_latches_off() -> None:
    names = ("z", "CEM_min", "T_C")
    c = make_controller(
        "paper", _context(names=names), {"T_limit_C": 46.0, "buffer_C": 1.5, "level_C": 60.0}
    )
    assert c.act(0.0, _belief(44.49, names), NO_Y) == 60.0 and c.stop_reason == NO_STOP
    assert c.act(1.0, _belief(44.5, names), NO_Y) == OFF_C and c.stop_reason == "temperature"
    # Off for good, whatever comes next.
    assert c.act(2.0, _belief(37.0, names), NO_Y) == OFF_C and c.stop_reason == "temperature"


def test_necrosis_feedback_comes_before_the_temperature_rule() -> None:
    c = make_controller("paper", _context(), {"cem_target_min": 2.0})
    assert c.act(0.0, _belief(40.0), np.array([1.99])) == 70.0
    assert c.act(1.0, _belief(50.0), np.array([2.0])) == OFF_C
    assert c.stop_reason == "necrosis"


def test_a_missing_measurement_never_triggers_necrosis_feedback() -> None:
    c = make_controller("necrosis", _context(), {"cem_target_min": 1.0})
    assert c.act(0.0, None, np.array([np.nan])) == 70.0 and c.stop_reason == NO_STOP
    assert c.act(1.0, None, np.array([5.0])) == OFF_C and c.stop_reason == "necrosis"


def test_stops_play_the_conditions_protocol_until_they_stop() -> None:
    plan = np.array([50.0, 55.0, 60.0, 65.0, 70.0])
    c = make_controller("necrosis", _context(plan=plan), {"cem_target_min": 1.0})
    assert [c.act(float(k), None, NO_Y) for k in range(3)] == [50.0, 55.0, 60.0]
    assert c.act(3.0, None, np.array([1.5])) == OFF_C


def test_playback_plays_the_plan_and_needs_one() -> None:
    plan = np.array([70.0, 70.0, 37.0])
    c = make_controller("protocol", _context(plan=plan))
    assert [c.act(float(k), None, NO_Y) for k in range(3)] == [70.0, 70.0, 37.0]
    assert c.stop_reason == NO_STOP
    with pytest.raises(ConfigError, match="needs a protocol"):
        make_controller("protocol", _context())


class _LinearPlant:
    """Target temperature 37 + sum of 0.1 (u - 37) over past steps (forecast only)."""

    def __init__(self, T0: float) -> None:
        self.T = T0
        self.plans: list[np.ndarray] = []

    def forecast_T_C(self, plan: np.ndarray) -> np.ndarray:
        self.plans.append(np.asarray(plan))
        return self.T + np.cumsum(0.1 * (np.asarray(plan) - 37.0))


def test_oracle_asks_the_true_plant_about_one_more_step_then_off() -> None:
    plant = _LinearPlant(45.0)
    c = make_controller("oracle", _context(plant=plant), {"horizon_s": 3.0, "T_limit_C": 48.3})
    # One more step at 70 gives 45 + 3.3 = 48.3: at the limit, so stop now.
    assert c.act(0.0, None, NO_Y) == OFF_C and c.stop_reason == "temperature"
    np.testing.assert_array_equal(plant.plans[0], [70.0, 37.0, 37.0, 37.0])
    relaxed = make_controller(
        "oracle", _context(plant=_LinearPlant(45.0)), {"horizon_s": 3.0, "T_limit_C": 48.31}
    )
    assert relaxed.act(0.0, None, NO_Y) == 70.0
    with pytest.raises(ConfigError, match="needs the true plant"):
        make_controller("oracle", _context())


def test_registry_lists_names_and_checks_settings() -> None:
    assert set(CONTROLLERS.available()) >= {"protocol", "paper", "predictive", "necrosis", "oracle"}
    assert needs_estimator("paper") and not needs_estimator("oracle")
    with pytest.raises(ConfigError, match=r"unknown controller 'papr'.*paper"):
        CONTROLLERS.get("papr")
    with pytest.raises(ConfigError, match="unknown setting 'bufer'"):
        make_controller("paper", _context(), {"bufer": 1.0})
    with pytest.raises(ConfigError, match="level_C 80 C is outside the device range"):
        make_controller("paper", _context(), {"level_C": 80.0})
    with pytest.raises(ConfigError, match="horizon_s"):
        make_controller("predictive", _context(), {"horizon_s": 0.0})


class _Plant:
    """T rises 1 C per step at u > 37 and falls 1 C per step at 37; dose = steps above 40."""

    dt_s = 1.0

    def reset(self):
        self.T, self.cem = 37.0, 0.0
        return self

    @property
    def T_C(self):
        return self.T

    @property
    def CEM_min(self):
        return self.cem

    profile_C = None

    def step(self, u):
        self.T += 1.0 if u > 37.0 else -1.0
        self.cem += float(self.T > 40.0)
        return self


class _Exact:
    def observe(self, truth, k, rng):
        return np.array([truth.CEM_min])


def test_simulate_records_decisions_and_the_first_stop() -> None:
    c = make_controller("necrosis", _context(), {"cem_target_min": 3.0})
    rec = simulate(_Plant(), _Exact(), None, c, 10, np.random.default_rng(0))
    assert isinstance(rec, SimulationRecord)
    # T: 37, 38, ..., 43 at k = 6; the dose counts the samples above 40: 3 at k = 6,
    # whose decision is the first off.
    np.testing.assert_array_equal(rec.T_true_C[:7], np.arange(37.0, 44.0))
    assert rec.stop_index == 6 and rec.stop_reason == "necrosis"
    np.testing.assert_array_equal(rec.u_C[:6], 70.0)
    np.testing.assert_array_equal(rec.u_C[6:], OFF_C)
    np.testing.assert_array_equal(rec.T_true_C[7:], [42.0, 41.0, 40.0, 39.0])
    assert rec.mean is None and rec.cov is None and np.isnan(rec.nis).all()
    np.testing.assert_array_equal(rec.y[:, 0], rec.cem_true_min)


def test_simulate_needs_a_prior_with_an_estimator() -> None:
    c = make_controller("necrosis", _context())
    with pytest.raises(ValueError, match="prior"):
        simulate(_Plant(), _Exact(), object(), c, 3, np.random.default_rng(0))


def test_the_step_index_is_the_time_over_the_time_step() -> None:
    plan = np.array([50.0, 55.0, 60.0, 65.0])
    ctx = ControlContext(dt_s=2.0, steps=3, dynamics=_Names("T_C", "CEM_min"), plan_C=plan)
    assert [make_controller("protocol", ctx).act(t, None, NO_Y) for t in (0.0, 2.0, 6.0)] == [
        50.0,
        55.0,
        65.0,
    ]
    assert make_controller("necrosis", ctx).act(4.0, None, NO_Y) == 60.0


def test_the_predictive_stop_passes_its_settings_to_the_rule() -> None:
    from control.forecast import predictive_rule
    from nss import load_dynamics

    dyn = load_dynamics("paper")
    settings = {"z": 6.0, "margin_C": 0.4, "horizon_s": 8.0, "T_limit_C": 45.0}
    # A time step of 2 s makes the horizon 4 steps, not 8 (nor 16).
    ctx = ControlContext(dt_s=2.0, steps=10, dynamics=dyn)
    decisions, by_rule, other_z, other_horizon = [], [], [], []
    x = dyn.rest_state()
    for _ in range(70):  # the model heated at 70 C: states with a real profile behind T
        x = dyn.f(x, 70.0)
        g = Gaussian(x, np.diag([0.05, 1e-4, 1e-4, 1e-4, 1e-4]))
        c = make_controller("predictive", ctx, settings)
        decisions.append(c.act(0.0, g, NO_Y) == OFF_C)
        kw = {"u_now_C": 70.0, "T_limit_C": 45.0, "margin_C": 0.4}
        by_rule.append(predictive_rule(dyn, g, z=6.0, horizon_steps=4, **kw)[0])
        other_z.append(predictive_rule(dyn, g, z=2.0, horizon_steps=4, **kw)[0])
        other_horizon.append(predictive_rule(dyn, g, z=6.0, horizon_steps=16, **kw)[0])
    assert decisions == by_rule
    # The grid tells the settings apart, so a controller that dropped one would fail.
    assert by_rule != other_z and by_rule != other_horizon


@pytest.mark.parametrize(
    ("name", "settings", "message"),
    [
        ("paper", {"T_limit_C": float("nan")}, "T_limit_C"),
        ("paper", {"cem_target_min": -1.0}, "cem_target_min"),
        ("paper", {"buffer_C": -0.1}, "buffer_C"),
        ("predictive", {"margin_C": -0.1}, "margin_C"),
        ("predictive", {"z": -1.0}, "z must"),
        ("predictive", {"horizon_s": 0.0}, "horizon_s must be"),
        ("predictive", {"horizon_s": 2e6}, "horizon_s must be at most"),
        ("oracle", {"horizon_s": -5.0}, "horizon_s must be"),
        ("necrosis", {"level_C": 30.0}, "level_C 30 C is outside"),
    ],
)
def test_every_setting_is_checked_by_name(name, settings, message) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        CONTROLLERS.params(name, settings)
    assert "\n" not in str(info.value)


def test_only_stop_rules_are_said_to_only_stop() -> None:
    from control.registry import only_stops

    assert [only_stops(n) for n in ("paper", "predictive", "necrosis", "oracle")] == [True] * 4
    assert [only_stops(n) for n in ("mpc", "governor", "protocol")] == [False] * 3
