"""Study configuration: presets load, unknown keys and bad values are one-line errors."""

from __future__ import annotations

import re

import pytest

from plant.errors import ConfigError
from studies.config import Condition, load_study, preset_names, study_from_dict


def test_presets_cover_the_papers_experiments() -> None:
    assert set(preset_names()) >= {"fig5", "fig6", "fig7", "fig8", "fig9", "paper", "sweep"}
    fig6 = load_study("fig6")[0]
    assert [c.d_alpha for c in fig6.conditions] == [0.0, -0.2, -0.1, 0.1, 0.2]
    fig8 = load_study("fig8")[0]
    assert {c.name for c in fig8.conditions} == {
        "random20pct",
        "random40pct",
        "shift-50pct",
        "shift-20pct",
        "shift+20pct",
        "shift+50pct",
    }
    fig9 = load_study("fig9")[0]
    (table2,) = fig9.conditions
    assert (table2.d_alpha, table2.d_R, table2.random_halfwidth) == (0.2, -0.2, 0.2)
    assert fig9.kind == "closed_loop" and fig9.stop.T_limit_C == 46 and fig9.stop.buffer_C == 1.5
    assert [s.name for s in load_study("paper")] == ["fig5", "fig6", "fig7", "fig8", "fig9"]
    assert len(load_study("sweep")[0].conditions) == 81


def test_grid_expands_and_names_are_derived() -> None:
    s = study_from_dict({"grid": {"d_alpha": [0.1, 0.2], "random_halfwidth": [0, 0.4]}})
    assert [c.name for c in s.conditions] == [
        "alpha+10pct",
        "alpha+10pct_random40pct",
        "alpha+20pct",
        "alpha+20pct_random40pct",
    ]
    assert Condition().name == "nominal"


def test_fingerprint_ignores_runs_only() -> None:
    s = load_study("fig6")[0]
    assert s.with_runs(3).fingerprint() == s.fingerprint()
    assert study_from_dict({"seed": 1}).fingerprint() != study_from_dict({"seed": 2}).fingerprint()


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"runz": 3}, "unknown key 'runz' in study"),
        ({"runs": -1}, "runs must be an integer in [1, "),
        ({"seed": -1}, "seed must be an integer >= 0"),
        ({"steps": 10**9}, "steps must be an integer in [2, "),
        ({"q_scale": float("inf")}, "q_scale must be a finite number"),
        ({"eval_until_s": float("nan")}, "eval_until_s must be a finite number"),
        ({"conditions": [{"d_alpha": float("inf")}]}, "d_alpha must be a finite number"),
        ({"conditions": [{"d_alpha": -1.0}]}, "d_alpha must lie in (-1, inf)"),
        ({"conditions": [{"d_R": 1.5}]}, "d_R must lie in (-1, 1)"),
        ({"conditions": [{"d_R": "big"}]}, "d_R must be a number"),
        ({"conditions": [{"random_halfwidth": 5}]}, "gives negative sensed doses"),
        ({"conditions": [{"shift": -0.6, "random_halfwidth": 0.5}]}, "negative sensed doses"),
        ({"conditions": [{"noise": "gaussian", "random_halfwidth": 0.4}]}, "Gaussian noise"),
        ({"conditions": [{"dropout_prob": float("nan")}]}, "dropout_prob must be a finite"),
        ({"conditions": [{"protocol": "step-off:inf"}]}, "t_off must be a finite number"),
        ({"conditions": [{"protocol": "random:-2"}]}, "seed must be an integer >= 0"),
        ({"conditions": [{"protocol": 5}]}, "protocol must be a string"),
        ({"stop": {"level_C": 90.0}}, "level_C 90 C is outside the device range"),
        ({"stop": {"horizon_s": float("inf")}}, "horizon_s must be a finite number"),
        ({"prior": {"T_std_C": float("nan")}}, "T_std_C must be a finite number"),
        ({"measurement": {"rel_std": 0.0}}, "rel_std must be > 0"),
        ({"plant": {"dim": 3}}, "dim must be an integer in [1, 2]"),
        ({"name": "a/b"}, "study name 'a/b'"),
        ({"runs": 2.5}, "runs must be an integer"),
        ({"kind": "sideways"}, "kind must be"),
        ({"conditions": [{"d_alfa": 0.1}]}, "unknown key 'd_alfa' in conditions[0]"),
        ({"grid": {"depth": [1]}}, "unknown key 'depth' in [grid]"),
        ({"conditions": [{"protocol": "constant:90"}]}, "outside the device range"),
        ({"stop": {"rules": ["magic"]}}, "stop rules"),
        ({"estimators": [{"nam": "ekf"}]}, "unknown key 'nam'"),
        ({"conditions": [{"name": "a"}, {"name": "a"}]}, "duplicate condition"),
    ],
)
def test_bad_study_dicts(raw: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        study_from_dict(raw)


def test_bad_files(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("runs = = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_study(bad)
    with pytest.raises(ConfigError, match="unknown study 'fig99'"):
        load_study("fig99")
    with pytest.raises(ConfigError, match="cannot read"):
        load_study(tmp_path / "missing.toml")


#: The presets' fingerprints since runs draw their truth (``[prior] truth_from_prior``):
#: directories written before hold other numbers and must not resume; since then, a new
#: field at its default must leave these unchanged. fig9's since it has the ``bayes`` stop
#: beside its rules (a new row: its directories from before must not resume either).
_PRESET_FINGERPRINTS = {
    "fig5": "e49ebb8123ce4542b607dd71ebf6a1aef710ce08f3c73d7e45ea51ef9832bb00",
    "fig6": "c16e5a5308c5dd332b42ec8f9285bda1d9494422a00bf7dfd0f474ddd383fac8",
    "fig7": "84c77ba92fe7e09298e815c07ada238601e6185b6d88125a35e1016a2129bd83",
    "fig8": "49fd87b324d9a9c515728cb89d3df4c290aeaf705240b7c04bb454f13ac8598b",
    "fig9": "64515308a6a12b3592ce865465bbe960c11bb091ee7bdfb730b0681ec2ac3950",
    "sweep": "b1f592610910f09497edafa9251ad3059f78176200effe970ffaae45d5910b2a",
}


@pytest.mark.parametrize("name", sorted(_PRESET_FINGERPRINTS))
def test_preset_fingerprints_are_unchanged(name: str) -> None:
    (study,) = load_study(name)
    assert study.fingerprint() == _PRESET_FINGERPRINTS[name]


def test_new_fields_change_the_fingerprint_once_used() -> None:
    base = {"name": "s", "kind": "closed_loop", "estimators": ["ekf"]}
    plain = study_from_dict(base).fingerprint()
    assert study_from_dict({**base, "controllers": ["paper"]}).fingerprint() != plain
    assert study_from_dict({**base, "prior": {"parameter_std": 0.3}}).fingerprint() != plain
    errors = [{"model": "shift", "shift": 0.1}]
    assert study_from_dict({**base, "conditions": [{"errors": errors}]}).fingerprint() != plain
    # An empty protocol means the kind's default: in open loop that is step-off:100.
    a = study_from_dict({"name": "s", "conditions": [{"protocol": ""}]})
    b = study_from_dict({"name": "s", "conditions": [{"protocol": "step-off:100"}]})
    assert a.fingerprint() == b.fingerprint()


def test_condition_fields_and_errors_become_error_models_in_order() -> None:
    c = Condition(
        d_alpha=0.1,
        d_R=-0.1,
        random_halfwidth=0.2,
        shift=0.05,
        dropout_prob=0.1,
        errors=[{"model": "shift", "shift": 0.2}],
    )
    names = [type(e).__name__ for e in c.error_models()]
    assert names == [
        "Diffusivity",
        "DoseConstant",
        "RandomSensorError",
        "SensorShift",
        "Dropout",
        "SensorShift",
    ]
    assert c.errors == (("shift", (("shift", 0.2),)),)
    assert Condition().error_models() == ()


def test_the_safety_preset_tries_every_error_both_ways_and_the_worst_pairs() -> None:
    (study,) = load_study("safety")
    assert study.kind == "closed_loop" and study.runs == 100
    errors = {(c.d_alpha, c.d_R, c.shift) for c in study.conditions}
    for single in [(-0.2, 0, 0), (0.2, 0, 0), (0, -0.2, 0), (0, 0.2, 0), (0, 0, -0.2), (0, 0, 0.2)]:
        assert single in errors, single
    assert {(0.2, 0.2, 0), (0.2, 0, -0.2), (0.2, -0.2, 0)} <= errors
    # Every run differs: the sensor's random error is on in every condition.
    assert all(c.random_halfwidth == 0.2 for c in study.conditions)
    # The references first (the truth's stop, the exact posterior's), then the rules.
    names = [r.controller.name for r in study.rows()]
    assert names[:4] == ["oracle", "bayes", "paper", "predictive"]


def test_an_include_file_sets_fields_of_every_study_it_includes(tmp_path) -> None:
    inner = tmp_path / "inner.toml"
    inner.write_text(
        'include = ["fig6", "fig9"]\nset = { q_scale = 3.0, stop = { margin_C = 0.4 } }\n'
    )
    outer = tmp_path / "outer.toml"
    outer.write_text(
        f'include = ["{inner}"]\n'
        "set = { q_scale = 2.0, measurement = { estimate_shift = true }, runs = 7 }\n"
    )
    fig6, fig9 = load_study(outer)
    (plain6,) = load_study("fig6")
    assert (fig6.name, fig9.name) == ("fig6", "fig9")
    assert fig6.q_scale == 2.0 and fig6.runs == 7  # the outer file wins
    assert fig6.measurement.estimate_shift and fig9.measurement.estimate_shift
    # merged sections keep the study's own keys
    (plain9,) = load_study("fig9")
    assert fig9.stop.margin_C == 0.4 and fig9.stop.rules == plain9.stop.rules
    assert fig6.conditions == plain6.conditions and fig6.estimators == plain6.estimators
    bad = tmp_path / "bad.toml"
    bad.write_text('include = ["fig6"]\nset = { name = "x" }\n')
    with pytest.raises(ConfigError, match="cannot set a study's name"):
        load_study(bad)
    bad.write_text('include = ["fig6"]\nset = { d_alpha = 0.1 }\n')
    with pytest.raises(ConfigError, match="unknown key 'd_alpha'"):
        load_study(bad)


def test_the_joint_presets_estimate_the_parameters_of_the_papers_errors() -> None:
    (joint,) = load_study("joint")
    assert joint.model == "parametric" and joint.measurement.estimate_shift and joint.has_bayes
    # Figs. 6-8's errors, every one with the sensor noise the estimators assume
    alpha = {c.d_alpha for c in joint.conditions if c.d_alpha and not c.d_R}
    assert alpha == {-0.2, -0.1, 0.1, 0.2}
    assert {c.d_R for c in joint.conditions if c.d_R and not c.d_alpha} == {-0.2, -0.1, 0.1, 0.2}
    assert {c.shift for c in joint.conditions if c.shift} == {-0.5, -0.2, 0.2, 0.5}
    assert all(c.random_halfwidth >= 0.2 for c in joint.conditions)
    assert "mm" in [e.label for e in joint.estimators]
    # the latent walk only while heating, but for the particle filter, which needs it
    drives = {e.label: e.latent_drive or joint.latent_drive for e in joint.estimators}
    assert drives == {"openloop": "heating", "ekf": "heating", "ukf": "heating",
                      "pf": "constant", "fls": "heating", "mm": "heating"}  # fmt: skip
    fig9, safety = load_study("joint-safety")
    (plain,) = load_study("safety")
    assert (
        safety.conditions == plain.conditions
        and fig9.conditions == load_study("fig9")[0].conditions
    )
    for s in (fig9, safety):
        assert s.model == "parametric" and s.measurement.estimate_shift and s.stop.margin_C == 0.0
        assert [e.label for e in s.estimators] == ["openloop", "ekf", "ukf", "pf", "fls", "mm"]


def test_a_condition_may_set_its_own_number_of_runs() -> None:
    from studies.runs import make_specs

    raw = {"name": "s", "runs": 2, "conditions": [{"name": "a", "runs": 5}, {"name": "b"}]}
    s = study_from_dict(raw)
    assert [s.runs_of(c) for c in s.conditions] == [5, 2] and s.total_runs == 7
    assert [(x.condition_index, x.run_index) for x in make_specs(s)][4:6] == [(0, 4), (1, 0)]
    assert s.runs_text() == "runs per condition: a 5, b 2"
    # the command line's --runs gives every condition the same count
    assert s.with_runs(3).total_runs == 6 and s.with_runs(3).runs_text() == "3 runs per condition"
    # a count is not a result: resuming with more runs stays possible
    same = study_from_dict({**raw, "conditions": [{"name": "a"}, {"name": "b"}]})
    assert s.fingerprint() == same.fingerprint()
    with pytest.raises(ConfigError, match=r"condition runs must be an integer in \[0, "):
        study_from_dict({"conditions": [{"runs": -1}]})
    with pytest.raises(ConfigError, match="unknown key 'runs' in \\[grid\\]"):
        study_from_dict({"grid": {"runs": [1, 2]}})


def test_a_controller_duration_shorter_than_a_step_is_rejected_when_configured() -> None:
    base = {"name": "s", "kind": "closed_loop", "estimators": ["ekf"]}
    for setting in ("block_s", "resolve_s", "plan_s", "coast_s"):
        controllers = [{"name": "mpc", "settings": {setting: 0.3}}]
        with pytest.raises(ConfigError, match=f"{setting} must be at least one step \\(1 s\\)"):
            study_from_dict({**base, "controllers": controllers})


def test_the_mpc_preset_runs_table2_longer_over_both_models() -> None:
    studies = load_study("mpc")
    assert [s.name for s in studies] == ["mpc-parametric", "mpc-default"]
    for s in studies:
        assert s.kind == "closed_loop" and s.steps == 1500
        assert [c.name for c in s.conditions] == [
            "table2",
            "random20pct",
            "alpha-20pct_random20pct",
            "alpha+20pct_random20pct",
            "R-20pct_random20pct",
            "R+20pct_random20pct",
        ]
        assert [s.runs_of(c) for c in s.conditions] == [100, 20, 20, 20, 20, 20]
        assert {c.random_halfwidth for c in s.conditions} == {0.2}
        labels = [r.label for r in s.rows()]
        assert labels[:2] == ["oracle", "governor"]
        assert {f"{e}/mpc" for e in ("ekf", "ukf", "pf")} <= set(labels)
        assert {"ekf/paper", "ekf/predictive"} <= set(labels)
    parametric, default = studies
    assert (parametric.model, default.model) == ("parametric", "default")
    assert parametric.measurement.estimate_shift and not default.measurement.estimate_shift
    assert parametric.seed == default.seed  # the same truths under both models


def test_late_readings_setting_is_checked_and_keeps_old_fingerprints() -> None:
    with pytest.raises(
        ConfigError, match=r"\[measurement\] late must be one of own_time, on_arrival"
    ):
        study_from_dict({"measurement": {"late": "never"}})
    plain = study_from_dict({"name": "s"}).fingerprint()
    assert (
        study_from_dict({"name": "s", "measurement": {"late": "own_time"}}).fingerprint() == plain
    )
    assert (
        study_from_dict({"name": "s", "measurement": {"late": "on_arrival"}}).fingerprint() != plain
    )


def test_the_realistic_preset_applies_each_monitoring_error() -> None:
    (study,) = load_study("realistic")
    assert study.runs == 100 and not study.has_bayes and study.model == "parametric"
    used = {name for c in study.conditions for name, _ in c.errors}
    assert used == {"perfusion", "timing", "detection_floor"}
    assert {c.random_halfwidth for c in study.conditions} == {0.2}
