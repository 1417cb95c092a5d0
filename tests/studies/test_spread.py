"""Conditions whose errors each run draws (``d_alpha = {mean = 0.2, sd = 0.05}``), and the
truth every run draws from the estimators' prior."""

from __future__ import annotations

import numpy as np
import pytest

from plant import BRAIN
from plant.error_models import Diffusivity, DoseConstant, SensorShift
from plant.errors import ConfigError
from studies.cli import main
from studies.config import Condition, study_from_dict
from studies.runs import RunSpec, execute_run, run_truth
from studies.spread import Spread


def test_draws_are_a_normal_truncated_at_four_sd() -> None:
    s = Spread(0.2, 0.05)
    rng = np.random.default_rng(0)
    x = np.array([s.draw(rng) for _ in range(40_000)])
    assert x.min() >= s.low == pytest.approx(0.0) and x.max() <= s.high == pytest.approx(0.4)
    # truncation at 4 sd removes 6e-5 of the mass: mean and sd as given, within sampling error
    assert x.mean() == pytest.approx(0.2, abs=4 * 0.05 / np.sqrt(x.size))
    assert x.std() == pytest.approx(0.05, rel=0.02)
    zero = Spread(-0.1, 0.0)
    before = rng.bit_generator.state
    assert zero.draw(rng) == -0.1 and rng.bit_generator.state == before


def test_a_condition_reads_spreads_and_draws_them_per_run() -> None:
    c = Condition(d_alpha={"mean": 0.2, "sd": 0.05}, d_R=-0.1, shift={"mean": 0.0, "sd": 0.1})
    assert c.d_alpha == Spread(0.2, 0.05) and c.has_spreads
    assert c.name == "alpha+20pct-sd5pct_R-10pct_shift+0pct-sd10pct"
    # at the means: the shift's mean is 0, so no shift model
    assert c.error_models() == (Diffusivity(0.2), DoseConstant(-0.1))
    a = c.drawn(np.random.default_rng(4))
    rng = np.random.default_rng(4)
    by_hand = (Spread(0.2, 0.05).draw(rng), Spread(0.0, 0.1).draw(rng))
    assert (a.d_alpha, a.d_R, a.shift) == (by_hand[0], -0.1, by_hand[1])
    assert a.name == c.name and not a.has_spreads
    assert a.error_models() == (
        Diffusivity(by_hand[0]),
        DoseConstant(-0.1),
        SensorShift(by_hand[1]),
    )
    plain = Condition(d_alpha=0.2)
    rng = np.random.default_rng(1)
    assert plain.drawn(rng) is plain and rng.random() == np.random.default_rng(1).random()


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ({"mean": 0.2}, "d_alpha as a spread is {mean = M, sd = S}: missing key"),
        ({"mean": 0.2, "sd": 0.1, "law": "u"}, "unknown key 'law'"),
        ({"mean": 0.2, "sd": -0.1}, "d_alpha: spread sd must be"),
        ({"mean": "x", "sd": 0.1}, "d_alpha: spread mean must be a number"),
        ({"mean": -0.5, "sd": 0.2}, "mean +- 4 sd"),  # -1.3 can be drawn: no diffusivity
    ],
)
def test_bad_spreads_are_one_error(value, message) -> None:
    with pytest.raises(ConfigError) as info:
        Condition(d_alpha=value)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_the_sensor_law_is_checked_at_the_spreads_extremes() -> None:
    """shift + random error beyond -100 % would sense negative doses: refused at load."""
    Condition(shift={"mean": -0.3, "sd": 0.05}, random_halfwidth=0.4)
    with pytest.raises(ConfigError, match="mean \\+- 4 sd"):
        Condition(shift={"mean": -0.3, "sd": 0.1}, random_halfwidth=0.4)


def test_spreads_in_a_study_file_grid_and_fingerprint(tmp_path, capsys) -> None:
    raw = {
        "name": "s",
        "grid": {"d_alpha": [{"mean": 0.1, "sd": 0.02}, 0.1]},
    }
    study = study_from_dict(raw)
    a, b = study.conditions
    assert a.d_alpha == Spread(0.1, 0.02) and b.d_alpha == 0.1
    again = study_from_dict(study.to_dict())
    assert again.conditions == study.conditions
    assert again.fingerprint() == study.fingerprint()
    other = study_from_dict({**raw, "grid": {"d_alpha": [{"mean": 0.1, "sd": 0.03}, 0.1]}})
    assert other.fingerprint() != study.fingerprint()
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\n[[conditions]]\nd_R = { mean = 0.1, sd = 0.1, x = 1 }\n')
    assert main(["study", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown key 'x'" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


TINY = {
    "name": "t",
    "runs": 3,
    "steps": 30,
    "seed": 2,
    "model": "paper",
    "plant": {"dim": 1, "cells_x": 30},
    "conditions": [{"name": "spread", "d_alpha": {"mean": 0.1, "sd": 0.05}, "d_R": 0.2}],
    "estimators": ["openloop"],
}


def test_each_run_draws_its_truth_on_its_own_streams() -> None:
    study = study_from_dict(TINY)
    truths = [execute_run(RunSpec(study, 0, r)).truth for r in range(3)]
    for r, truth in enumerate(truths):
        spec = RunSpec(study, 0, r)
        offset = np.random.default_rng(spec.seed(3, 0)).normal(0.0, study.prior.T_std_C)
        d_alpha = Spread(0.1, 0.05).draw(np.random.default_rng(spec.seed(3, 1)))
        assert truth == pytest.approx(
            {
                "T0_C": BRAIN.T_blood_C + offset,
                "d_alpha": d_alpha,
                "d_R": 0.2,
                "shift": 0.0,
                "body_offset_C": offset,
            },
            abs=1e-12,
        )
        assert run_truth(spec) == (
            study.conditions[0].drawn(np.random.default_rng(spec.seed(3, 1))),
            offset,
        )
    assert len({t["T0_C"] for t in truths}) == 3 and len({t["d_alpha"] for t in truths}) == 3
    # the body offset does not depend on whether the condition has spreads
    fixed = study_from_dict({**TINY, "conditions": [{"name": "spread", "d_alpha": 0.1}]})
    assert execute_run(RunSpec(fixed, 0, 1)).truth["T0_C"] == truths[1]["T0_C"]


def test_truth_from_prior_off_starts_every_run_at_blood_temperature() -> None:
    study = study_from_dict({**TINY, "prior": {"truth_from_prior": False}})
    res = execute_run(RunSpec(study, 0, 0))
    assert res.truth["T0_C"] == BRAIN.T_blood_C
    assert res.series["openloop"]["T_true_C"][0] == BRAIN.T_blood_C
    assert study.fingerprint() != study_from_dict(TINY).fingerprint()
    with pytest.raises(ConfigError, match="truth_from_prior must be true or false"):
        study_from_dict({**TINY, "prior": {"truth_from_prior": 1}})
