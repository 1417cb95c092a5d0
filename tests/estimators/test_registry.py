"""Registry: create by name, configs from strings, and plug-ins through entry points."""

from __future__ import annotations

import dataclasses
import shutil
import typing
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from estimators import (
    EKFConfig,
    EstimatorConfigError,
    PFConfig,
    available,
    create,
    make_config,
    registry,
)
from estimators.testing import check_estimator, linear_problem


@pytest.fixture
def problem():
    return linear_problem(np.random.default_rng(0))


def test_available_lists_builtins_with_summaries():
    names = available()
    for name in ("openloop", "ekf", "ukf", "pf", "fls"):
        assert name in names and names[name] and "\n" not in names[name]


@pytest.mark.parametrize("name", ["openloop", "ekf", "ukf", "pf", "fls"])
def test_name_and_config_rebuild_an_identical_estimator(problem, name):
    outs = []
    for _ in range(2):
        est = create(name, problem.dynamics, problem.measurement, None, np.random.default_rng(3))
        assert est.name == name
        est.reset(problem.prior)
        outs.append(est.run(problem.u, problem.y).means)
    np.testing.assert_array_equal(outs[0], outs[1])


def test_config_from_strings_is_typed():
    cfg = make_config(
        EKFConfig,
        {
            "iterations": "3",
            "nonnegative_states": "CEM_min",
            "nondecreasing_states": "T_C, CEM_min",
        },
        name="ekf",
    )
    assert cfg == EKFConfig(
        iterations=3, nonnegative_states=("CEM_min",), nondecreasing_states=("T_C", "CEM_min")
    )
    # deprecated integer indices, from text as from TOML, are kept for the filter to resolve
    assert make_config(EKFConfig, {"nonnegative_states": "1"}).nonnegative_states == ("1",)
    assert make_config(EKFConfig, {"nonnegative_states": [1]}).nonnegative_states == (1,)
    assert make_config(EKFConfig, {"nonnegative_states": ""}).nonnegative_states == ()
    pf = make_config(
        PFConfig, {"n_particles": "500", "resampler": "stratified", "roughening": "0.1"}
    )
    assert pf == PFConfig(n_particles=500, resampler="stratified", roughening=0.1)
    fls = make_config(registry.get("fls").config_type, {"huber_k": "none", "lag_steps": "5"})
    assert fls.huber_k is None and fls.lag_steps == 5
    assert make_config(registry.get("fls").config_type, {"huber_k": "1.5"}).huber_k == 1.5
    assert make_config(EKFConfig, None) == EKFConfig()
    assert make_config(EKFConfig, {"iterations": 2}).iterations == 2


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"iteratons": "2"}, "unknown config key 'iteratons'"),
        ({"iterations": "two"}, "must be an integer"),
        ({"iterations": "0"}, "iterations must be >= 1"),
        ({"nonnegative_states": "c"}, "nonnegative_states: no state named 'c'; states: a, b$"),
        ({"nondecreasing_states": "-1"}, "state index -1 out of range"),
        ({"nonnegative_states": [-1]}, "must hold state names"),
        ("iterations=2", "config must be"),
    ],
)
def test_bad_configs_give_one_line_errors(problem, config, message):
    with pytest.raises(EstimatorConfigError, match=message) as info:
        create("ekf", problem.dynamics, problem.measurement, config)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", ["pf", "ukf", "fls"])
@pytest.mark.parametrize("value", ["nan", "inf", "-inf", float("nan"), float("inf")])
def test_non_finite_float_settings_are_rejected_for_every_estimator(problem, name, value):
    """Whatever the float field, NaN and infinities are refused by name, as text or number."""
    config_type = registry.get(name).config_type
    hints = typing.get_type_hints(config_type)
    key = next(f.name for f in dataclasses.fields(config_type) if hints[f.name] is float)
    with pytest.raises(EstimatorConfigError, match=f"{name}.{key} must be a finite number") as info:
        create(name, problem.dynamics, problem.measurement, {key: value})
    assert "\n" not in str(info.value)


def test_bad_literal_and_bool(problem):
    with pytest.raises(EstimatorConfigError, match="must be one of"):
        make_config(PFConfig, {"resampler": "residual"}, name="pf")
    with pytest.raises(EstimatorConfigError, match="unknown estimator 'kf'"):
        create("kf", problem.dynamics, problem.measurement)


def test_pf_requires_an_explicit_rng(problem):
    with pytest.raises(EstimatorConfigError, match="Generator"):
        create("pf", problem.dynamics, problem.measurement)


def test_config_of_wrong_type_is_rejected(problem):
    with pytest.raises(EstimatorConfigError, match="config must be"):
        create("ekf", problem.dynamics, problem.measurement, PFConfig())


def _install_plugin(root: Path, value: str) -> None:
    shutil.copy(Path(__file__).with_name("plugin_example.py"), root / "necro_plugin_example.py")
    dist = root / "necro_plugin_example-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: necro-plugin-example\nVersion: 0.1\n"
    )
    (dist / "entry_points.txt").write_text(f"[necrotherm.estimators]\n{value}\n")


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    _install_plugin(tmp_path, "info-ekf = necro_plugin_example:REGISTRATION")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.reload_entry_points()
    yield
    monkeypatch.undo()
    registry.reload_entry_points()


def test_plugin_is_listed_created_and_conformant(plugin, problem):
    assert available()["info-ekf"] == "information-form EKF (test plug-in)"
    est = create("info-ekf", problem.dynamics, problem.measurement, {"scale_q": "1.0"})
    assert type(est).__name__ == "InformationEKF"
    failures = []
    for check in check_estimator(partial(create, "info-ekf")):
        try:
            check()
        except AssertionError as exc:
            failures.append(f"{check.__name__}: {exc}")
    assert not failures, failures


def test_plugin_factory_entry_point(tmp_path, monkeypatch, problem):
    _install_plugin(tmp_path, "bare-ekf = necro_plugin_example:make")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.reload_entry_points()
    try:
        assert available()["bare-ekf"] == "Information-form EKF (example plug-in)."
        est = create("bare-ekf", problem.dynamics, problem.measurement)
        est.reset(problem.prior)
        assert np.isfinite(est.step(1.0, 0.5).mean).all()
    finally:
        monkeypatch.undo()
        registry.reload_entry_points()
    assert "bare-ekf" not in available()


def test_broken_plugin_is_reported_not_fatal(tmp_path, monkeypatch, problem):
    _install_plugin(tmp_path, "broken = necro_plugin_missing:make")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.reload_entry_points()
    try:
        assert available()["broken"].startswith("(broken)")
        assert "ekf" in available()
        with pytest.raises(EstimatorConfigError, match="failed to load"):
            create("broken", problem.dynamics, problem.measurement)
    finally:
        monkeypatch.undo()
        registry.reload_entry_points()


def test_entry_points_are_not_loaded_at_import():
    import subprocess
    import sys

    code = (
        "import estimators, sys; from estimators import registry; "
        "print(registry._entry_points_loaded, 'filterpy' in sys.modules, 'gtsam' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False", "False"]
