"""The latent process noise scaled by the heating drive (``latent_drive = "heating"``)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from estimators import StateLayout
from estimators.interfaces import linearize_dynamics, linearized_rollout
from plant.errors import ConfigError
from plant.io import read_csv_columns
from studies.cli import main
from studies.config import EstimatorSpec, study_from_dict
from studies.report import _latent_noise_text
from studies.runs import RunSpec, execute_run, run_dynamics
from studies.study_toml import study_toml
from studies.wiring import InflatedNoise, build_dynamics, heating_drive

STD = 0.004
STUDY = {
    "name": "drive",
    "runs": 1,
    "steps": 120,
    "seed": 5,
    "model": "paper",
    "latent_std": STD,
    "plant": {"dim": 1, "cells_x": 30},
    "conditions": [{"d_alpha": 0.2, "random_halfwidth": 0.2}],
    "estimators": [
        {"name": "ekf"},
        {"name": "ekf", "label": "ekf-constant", "latent_drive": "constant"},
        {"name": "ekf", "label": "ekf-heating", "latent_drive": "heating"},
    ],
    "bayes": False,
}


@pytest.fixture(scope="module")
def models():
    base = build_dynamics("paper")
    return base, InflatedNoise(base, 1.0, STD), InflatedNoise(base, 1.0, STD, "heating")


def _state(dim: int) -> np.ndarray:
    return np.r_[41.0, 0.2, np.full(dim - 2, 0.05)]


def test_the_drive_is_the_surfaces_excess_over_the_body_clipped_to_the_device() -> None:
    u = [30.0, 37.0, 45.25, 53.5, 70.0, 80.0]
    expected = [0.0, 0.0, 0.25, 0.5, 1.0, 1.0]
    np.testing.assert_allclose(heating_drive(u), expected, rtol=0, atol=1e-15)
    assert heating_drive(np.full((3, 1), 70.0)).shape == (3, 1)


@pytest.mark.parametrize(("u_C", "drive"), [(37.0, 0.0), (53.5, 0.5), (70.0, 1.0)])
def test_the_latent_sd_is_latent_std_times_the_drive(models, u_C, drive) -> None:
    base, constant, heating = models
    x = _state(base.dim)
    latent = [StateLayout.of(base).index(n) for n in StateLayout.of(base).group("latent")]
    Q0 = np.asarray(base.process_noise(x, u_C))
    added = np.zeros_like(Q0)
    added[latent, latent] = (STD * drive) ** 2
    np.testing.assert_allclose(heating.process_noise(x, u_C), Q0 + added, rtol=1e-14, atol=0)
    _, _, Q = heating.linearize(x, np.array([u_C]))
    np.testing.assert_allclose(Q, Q0 + added, rtol=1e-14, atol=0)
    # at full drive it is the constant walk, exactly
    if drive == 1.0:
        np.testing.assert_array_equal(Q, constant.linearize(x, np.array([u_C]))[2])


def test_batches_take_one_input_for_all_or_one_per_state(models) -> None:
    base, _, heating = models
    X = np.stack([_state(base.dim) + 0.1 * i for i in range(4)])
    U = np.array([37.0, 45.0, 60.0, 70.0])
    each = np.stack([heating.process_noise(X[i], U[i]) for i in range(4)])
    np.testing.assert_allclose(heating.process_noise(X, U[:, None]), each, rtol=1e-12, atol=0)
    one = np.stack([heating.process_noise(X[i], 60.0) for i in range(4)])
    np.testing.assert_allclose(heating.process_noise(X, 60.0), one, rtol=1e-12, atol=0)


def test_the_rollout_noise_follows_each_steps_input(models) -> None:
    base, _, heating = models
    x0 = _state(base.dim)
    u = np.r_[np.full(5, 70.0), np.full(5, 37.0)]
    X, _, _, Q = linearized_rollout(heating, x0, u)
    for k in range(u.size):
        np.testing.assert_allclose(Q[k], linearize_dynamics(heating, X[k], u[k])[2], rtol=1e-12)
    z = StateLayout.of(base).index(StateLayout.of(base).group("latent")[0])
    Q_base = linearized_rollout(base, x0, u)[3]
    assert np.all(Q[:5, z, z] - Q_base[:5, z, z] == pytest.approx(STD**2, rel=1e-9))
    np.testing.assert_array_equal(Q[5:], Q_base[5:])  # the device off: the model's own


def test_an_unknown_drive_is_one_error() -> None:
    with pytest.raises(ConfigError, match="latent_drive must be one of constant, heating"):
        InflatedNoise(build_dynamics("paper"), 1.0, STD, "cooling")
    for raw in ({**STUDY, "latent_drive": "hot"}, {**STUDY, "estimators": [
        {"name": "ekf", "latent_drive": 1}
    ]}):  # fmt: skip
        with pytest.raises(ConfigError) as info:
            study_from_dict(raw)
        assert "latent_drive must be one of constant, heating" in str(info.value)
        assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="latent_drive"):
        EstimatorSpec(name="ekf", latent_drive="Heating")


def test_a_rows_drive_replaces_the_studys() -> None:
    study = study_from_dict(STUDY)
    assert run_dynamics(study).latent_drive == "constant"
    assert run_dynamics(study, None, "heating").latent_drive == "heating"
    res = execute_run(RunSpec(study, 0, 0))
    plain, constant, heating = (res.series[k] for k in ("ekf", "ekf-constant", "ekf-heating"))
    np.testing.assert_array_equal(constant["cov"], plain["cov"])
    np.testing.assert_array_equal(constant["T_mean_C"], plain["T_mean_C"])
    # the paper's protocol: 70 C to 100 s, where the heating drive is 1 (the same walk),
    # then off, where it adds none and only the constant walk keeps widening the band
    np.testing.assert_array_equal(heating["cov"][:101], plain["cov"][:101])
    assert np.all(heating["cov"][105:, 0, 0] < plain["cov"][105:, 0, 0])


def test_the_setting_round_trips_and_old_studies_keep_their_fingerprint() -> None:
    study = study_from_dict(STUDY)
    again = study_from_dict(tomllib.loads(study_toml(study)))
    assert [e.latent_drive for e in again.estimators] == [None, "constant", "heating"]
    assert again.fingerprint() == study.fingerprint()
    plain = {**STUDY, "estimators": [{"name": "ekf"}]}
    assert "latent_drive" not in study_from_dict(plain).to_dict()["estimators"][0]
    explicit = study_from_dict({**plain, "latent_drive": "constant"})
    assert explicit.fingerprint() == study_from_dict(plain).fingerprint()
    heating = study_from_dict({**plain, "latent_drive": "heating"})
    assert heating.fingerprint() != explicit.fingerprint()
    assert study_from_dict(tomllib.loads(study_toml(heating))).latent_drive == "heating"


def test_the_report_says_which_rows_assume_another_drive() -> None:
    assert _latent_noise_text(study_from_dict(STUDY)) == (
        "Latent process noise (sd per step): 0.004 at every step "
        "(ekf-heating: 0.004 times the heating drive)."
    )
    heating = study_from_dict({**STUDY, "latent_drive": "heating"})
    assert _latent_noise_text(heating) == (
        "Latent process noise (sd per step): 0.004 times the heating drive "
        "(ekf-constant: 0.004 at every step)."
    )


def test_the_estimate_command_takes_it(tmp_path, capsys) -> None:
    sim = tmp_path / "sim.csv"
    argv = ["simulate", "--dim", "1", "--cells-x", "30", "--protocol", "step-off:40"]
    assert main([*argv, "--steps", "80", "--random", "0.2", "--out", str(sim)]) == 0
    outs = {}
    for drive in ("constant", "heating"):
        outs[drive] = tmp_path / f"{drive}.csv"
        cmd = ["estimate", str(sim), "--model", "paper", "--latent-drive", drive]
        assert main([*cmd, "--out", str(outs[drive])]) == 0
    sd = {k: read_csv_columns(p, ("T_std_C",))["T_std_C"] for k, p in outs.items()}
    np.testing.assert_array_equal(sd["heating"][:41], sd["constant"][:41])
    assert np.all(sd["heating"][60:] < sd["constant"][60:])
    capsys.readouterr()
    bad = tmp_path / "bad.csv"
    assert main(["estimate", str(sim), "--latent-drive", "hot", "--out", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--latent-drive" in err and "invalid choice" in err.splitlines()[-1]
    assert not bad.exists()
