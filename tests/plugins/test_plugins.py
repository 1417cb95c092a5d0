"""A controller and an error model added by plug-ins, each one file plus an entry point.

Each plug-in file is copied into a temporary directory beside a ``*.dist-info``
whose ``entry_points.txt`` registers it, so it arrives through the real
entry-point path; then a study names both and runs.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from control import CONTROLLERS
from plant.error_models import ERROR_MODELS
from plant.errors import ConfigError
from studies.config import load_study, study_from_dict
from studies.runs import RunSpec, execute_run

_HERE = Path(__file__).parent


def _install(root: Path, module: str, group: str, entry: str) -> None:
    shutil.copy(_HERE / f"{module}.py", root / f"necro_{module}.py")
    dist = root / f"necro_{module}-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: necro-{module}\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{group}]\n{entry} = necro_{module}:REGISTRATION\n")


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    _install(tmp_path, "hold_controller", "necrotherm.controllers", "hold")
    _install(tmp_path, "gain_error", "necrotherm.errors", "sparse-gain")
    monkeypatch.syspath_prepend(str(tmp_path))
    CONTROLLERS.reload_entry_points()
    ERROR_MODELS.reload_entry_points()
    yield tmp_path
    monkeypatch.undo()
    CONTROLLERS.reload_entry_points()
    ERROR_MODELS.reload_entry_points()


STUDY = {
    "name": "plugins",
    "kind": "closed_loop",
    "runs": 1,
    "steps": 40,
    "seed": 1,
    "model": "paper",
    "plant": {"dim": 1, "cells_x": 40},
    "stop": {"level_C": 65.0},
    "controllers": [{"name": "hold", "settings": {"off_at_s": 15.0}}],
    "conditions": [{"errors": [{"model": "sparse-gain", "gain": 1.5, "every": 3}]}],
    "estimators": ["ekf"],
}


def test_plugins_are_listed(plugins) -> None:
    assert CONTROLLERS.available()["hold"] == "hold a level, then off at a set time"
    assert "sparse-gain" in ERROR_MODELS.available()


def test_a_study_runs_the_plugin_controller_under_the_plugin_error(plugins) -> None:
    study = study_from_dict(STUDY)
    assert [r.label for r in study.rows()] == ["oracle", "ekf/hold"]
    result = execute_run(RunSpec(study, 0, 0))
    s = result.series["ekf/hold"]
    t = result.t_s
    # The [stop] table's level_C reaches the plug-in's own level_C setting.
    np.testing.assert_array_equal(s["u_C"], np.where(t >= 15.0, 37.0, 65.0))
    assert result.metrics["ekf/hold"]["stop_reason"] == "timer"
    assert result.pairs["ekf/hold"] == ("ekf", "hold")
    # The sensor reads 1.5 x the true dose (no random error), every third step only.
    k = np.arange(t.size)
    expected = np.where(k % 3 == 0, 1.5 * s["cem_true_min"], np.nan)
    np.testing.assert_array_equal(s["y_cem_min"], expected)
    assert np.isnan(s["nis"][k % 3 != 0]).all() and np.isfinite(s["nis"][3::3]).all()
    # The oracle's row is under the same error, on its own plant.
    o = result.series["oracle"]
    np.testing.assert_array_equal(
        o["y_cem_min"], np.where(k % 3 == 0, 1.5 * o["cem_true_min"], np.nan)
    )


def test_a_toml_study_names_them_too(plugins, tmp_path) -> None:
    path = tmp_path / "plugins.toml"
    path.write_text(
        'name = "plugins"\nkind = "closed_loop"\nruns = 1\nsteps = 40\nmodel = "paper"\n'
        "[plant]\ndim = 1\ncells_x = 40\n"
        '[[controllers]]\nname = "hold"\nlabel = "hold15"\nsettings = { off_at_s = 15.0 }\n'
        '[[conditions]]\nerrors = [{ model = "sparse-gain", gain = 1.5, every = 3 }]\n'
        '[[estimators]]\nname = "ekf"\n'
    )
    (study,) = load_study(path)
    assert [r.label for r in study.rows()] == ["oracle", "ekf/hold15"]
    assert study.conditions[0].name == "sparse-gain_every=3_gain=1.5"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"controllers": [{"name": "hold", "settings": {"off_at": 1.0}}]},
            "unknown setting 'off_at'",
        ),
        ({"controllers": [{"name": "hold", "settings": {"level_C": 90.0}}]}, "level_C must lie"),
        ({"controllers": [{"name": "hols"}]}, "unknown controller 'hols'"),
        (
            {"conditions": [{"errors": [{"model": "sparse-gain", "gain": -1.0}]}]},
            "gain must be > 0",
        ),
        ({"conditions": [{"errors": [{"model": "sparse-gain", "every": 0}]}]}, "every must be"),
        ({"conditions": [{"errors": [{"model": "gain"}]}]}, "unknown error model 'gain'"),
        ({"conditions": [{"errors": [{"gain": 1.0}]}]}, "must be a table with a model name"),
    ],
)
def test_bad_plugin_settings_are_one_line_errors(plugins, change, message) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        study_from_dict({**STUDY, **change})
    assert "\n" not in str(info.value)
