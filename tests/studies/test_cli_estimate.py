"""``necrotherm estimate`` and ``necrotherm estimators`` end to end.

The dynamics come from ``nss.load_dynamics``; these tests replace it with the
analytic dose model of tests/estimators/conftest.py, so they do not depend on a
trained network.
"""

from __future__ import annotations

import numpy as np
import pytest

import nss
from plant.io import read_csv_columns, write_csv_columns
from studies.cli import main
from tests.estimators.conftest import DoseToy, RelativeCem, simulate_toy

OUT_COLUMNS = "t_s,T_mean_C,T_std_C,CEM_mean_min,CEM_std_min"


@pytest.fixture
def toy_model(monkeypatch):
    calls = []

    def load_dynamics(name_or_path="default"):
        calls.append(name_or_path)
        return DoseToy()

    monkeypatch.setattr(nss, "load_dynamics", load_dynamics, raising=False)
    return calls


@pytest.fixture
def sim_csv(tmp_path):
    rng = np.random.default_rng(4)
    K = 160
    u = np.where(np.arange(K + 1) < 100, 70.0, 37.0)
    x, y = simulate_toy(DoseToy(), RelativeCem(), u[:-1], rng)
    y_rows = np.concatenate([[np.nan], y])
    y_rows[50] = np.nan
    path = tmp_path / "sim.csv"
    write_csv_columns(
        path, {"t_s": np.arange(K + 1.0), "u_C": u, "T_C": x[:, 0], "y_CEM_min": y_rows}
    )
    return path, x


@pytest.mark.parametrize("name", ["openloop", "ekf", "ukf", "pf", "fls"])
def test_estimate_writes_one_row_per_input_row(tmp_path, capsys, toy_model, sim_csv, name):
    path, x = sim_csv
    out = tmp_path / f"est-{name}.csv"
    argv = ["estimate", str(path), "--estimator", name, "--out", str(out), "--seed", "3"]
    if name == "pf":
        argv += ["--config", "n_particles=500"]
    assert main(argv) == 0
    assert out.read_text().splitlines()[0] == OUT_COLUMNS
    cols = read_csv_columns(out, OUT_COLUMNS.split(","))
    np.testing.assert_array_equal(cols["t_s"], np.arange(161.0))
    # row 0 is the prior (for the particle filter: its 500-particle sample, whose
    # mean lies within 6 standard errors 6 * 0.5 / sqrt(500) = 0.13 C of 37)
    tol = 0.13 if name == "pf" else 1e-12
    assert cols["T_mean_C"][0] == pytest.approx(37.0, abs=tol)
    assert cols["T_std_C"][0] == pytest.approx(0.5, rel=0.1 if name == "pf" else 1e-6)
    assert cols["CEM_mean_min"][0] == pytest.approx(0.0, abs=0.01)
    assert np.all(np.isfinite(cols["T_mean_C"])) and np.all(cols["T_std_C"] > 0)
    assert toy_model == ["default"]
    assert f"wrote {out}" in capsys.readouterr().out
    if name != "openloop":
        # the toy model is exact, so the estimate tracks the true temperature
        assert np.max(np.abs(cols["T_mean_C"][60:] - x[60:, 0])) < 1.5


def test_same_seed_same_file_and_model_option(tmp_path, toy_model, sim_csv):
    path, _ = sim_csv
    outs = []
    for i in range(2):
        out = tmp_path / f"pf{i}.csv"
        argv = ["estimate", str(path), "--estimator", "pf", "--config", "n_particles=200"]
        assert main([*argv, "--model", "my.safetensors", "--out", str(out)]) == 0
        outs.append(out.read_text())
    assert outs[0] == outs[1]
    assert toy_model == ["my.safetensors", "my.safetensors"]


def _write(path, t, u, y):
    write_csv_columns(
        path,
        {
            "t_s": np.asarray(t, float),
            "u_C": np.asarray(u, float),
            "y_CEM_min": np.asarray(y, float),
        },
    )


@pytest.mark.parametrize(
    ("t", "u", "message"),
    [
        ([0, 1, 1, 2], [70, 70, 70, 37], "not increasing"),
        ([0, 1, 2, 4], [70, 70, 70, 37], "not uniform"),
        ([0, 2, 4, 6], [70, 70, 70, 37], "differs from the model's dt_s"),
        ([0, 1, 2, 3], [70, np.nan, 70, 37], "u_C is empty or NaN"),
        ([0, 1, 2, 3], [70, 80, 70, 37], "outside the device range"),
    ],
)
def test_bad_input_is_one_line_exit_2_no_file(tmp_path, capsys, toy_model, t, u, message):
    src = tmp_path / "bad.csv"
    _write(src, t, u, [np.nan, 0.1, 0.2, 0.3])
    out = tmp_path / "est.csv"
    assert main(["estimate", str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--estimator", "kf"], "unknown estimator 'kf'"),
        (["--config", "iteratons=2"], "unknown config key 'iteratons'"),
        (["--config", "iterations"], "expects KEY=VALUE"),
        (["--config", "iterations=x"], "must be an integer"),
        (["--random-halfwidth", "-0.1"], "--random-halfwidth"),
        (["--seed", "-2"], "argument --seed: value must be an integer >= 0"),
        (["--prior-T", "nan"], "argument --prior-T: value must be a finite number"),
        (["--prior-T", "370"], "--prior-T must lie in [30, 70] C"),
        (["--prior-T-std", "inf"], "argument --prior-T-std: value must be a finite number"),
        (["--q-scale", "0"], "argument --q-scale: value must be > 0"),
    ],
)
def test_bad_options_exit_2(tmp_path, capsys, toy_model, sim_csv, extra, message):
    path, _ = sim_csv
    out = tmp_path / "est.csv"
    assert main(["estimate", str(path), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not out.exists()


def test_missing_column_exit_2(tmp_path, capsys, toy_model):
    src = tmp_path / "bad.csv"
    write_csv_columns(src, {"t_s": np.arange(3.0), "u_C": np.full(3, 40.0)})
    assert main(["estimate", str(src), "--out", str(tmp_path / "e.csv")]) == 2
    assert "y_CEM_min" in capsys.readouterr().err


def test_estimators_lists_names_with_summaries(capsys):
    assert main(["estimators"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    names = [line.split()[0] for line in lines]
    assert names[:5] == ["openloop", "ekf", "ukf", "pf", "fls"]
    assert all(len(line.split(None, 1)) == 2 for line in lines)


def test_estimate_on_a_simulated_run_with_the_shipped_model(tmp_path, capsys):
    """End to end with the real pieces: FEM plant CSV in, shipped NSS, EKF out."""
    try:
        nss.load_dynamics("default")
    except Exception as exc:
        pytest.skip(f"shipped NSS not available: {exc}")
    sim = tmp_path / "sim.csv"
    argv = ["simulate", "--protocol", "step-off:100", "--alpha-error", "0.2", "--random", "0.2"]
    assert main([*argv, "--dim", "1", "--steps", "150", "--out", str(sim)]) == 0
    out = tmp_path / "est.csv"
    assert main(["estimate", str(sim), "--estimator", "ekf", "--out", str(out)]) == 0
    est = read_csv_columns(out, OUT_COLUMNS.split(","))
    truth = read_csv_columns(sim, ["T_C"])
    assert len(est["t_s"]) == 151
    # issue 4's bound: max |T error| before the switch-off below 1 C
    assert np.max(np.abs(est["T_mean_C"][:101] - truth["T_C"][:101])) < 1.0


def test_estimate_shift_adds_the_parameter_columns_and_finds_the_shift(tmp_path, capsys) -> None:
    """On the shipped model: a sensor that over-reads by 30 % is estimated, not absorbed."""
    sim = tmp_path / "sim.csv"
    argv = ["simulate", "--dim", "1", "--cells-x", "60", "--protocol", "step-off:100"]
    assert main([*argv, "--random", "0.2", "--shift", "0.3", "--seed", "1", "--out", str(sim)]) == 0
    truth = read_csv_columns(sim, ("t_s", "CEM_min"))
    out = tmp_path / "est.csv"
    assert main(["estimate", str(sim), "--estimate-shift", "--out", str(out)]) == 0
    header = out.read_text().splitlines()[0]
    assert header == OUT_COLUMNS + ",sensor_shift_mean,sensor_shift_std"
    est = read_csv_columns(out, ("sensor_shift_mean", "sensor_shift_std", "CEM_mean_min"))
    assert est["sensor_shift_std"][0] == pytest.approx(0.6 / np.sqrt(3), rel=1e-9)
    assert abs(est["sensor_shift_mean"][-1] - 0.3) < 2 * est["sensor_shift_std"][-1]
    assert est["sensor_shift_std"][-1] < 0.6 * est["sensor_shift_std"][0]
    # the dose the shift-aware filter believes is the true one, not the over-read one
    plain = tmp_path / "plain.csv"
    assert main(["estimate", str(sim), "--out", str(plain)]) == 0
    cem_true = truth["CEM_min"][-1]
    cem_plain = read_csv_columns(plain, ("CEM_mean_min",))["CEM_mean_min"][-1]
    assert abs(est["CEM_mean_min"][-1] - cem_true) < 0.5 * abs(cem_plain - cem_true)
    capsys.readouterr()
    assert main(["estimate", str(sim), "--prior-d-R-halfwidth", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--prior-d-R-halfwidth must be < 1" in err and len(err.splitlines()) == 1


def test_estimate_body_offset_learns_a_warm_body(tmp_path, capsys) -> None:
    """A body at 37.8 C: the offset is a state; the model of a body at 37 C alone ends colder."""
    sim = tmp_path / "sim.csv"
    argv = ["simulate", "--dim", "1", "--cells-x", "60", "--random", "0.2", "--seed", "2"]
    assert main([*argv, "--body-temperature", "37.8", "--out", str(sim)]) == 0
    truth = read_csv_columns(sim, ("T_C",))["T_C"]
    assert truth[0] == pytest.approx(37.8, abs=1e-9)
    out, plain = tmp_path / "est.csv", tmp_path / "plain.csv"
    model = ["--model", "parametric"]
    assert main(["estimate", str(sim), *model, "--estimate-body-offset", "--out", str(out)]) == 0
    assert main(["estimate", str(sim), *model, "--out", str(plain)]) == 0
    header = out.read_text().splitlines()[0]
    assert header.endswith(",body_offset_C_mean,body_offset_C_std")
    est = read_csv_columns(out, ("T_mean_C", "body_offset_C_mean", "body_offset_C_std"))
    assert est["body_offset_C_mean"][0] == 0.0 and est["body_offset_C_std"][0] == 0.5
    assert abs(est["body_offset_C_mean"][-1] - 0.8) < 2 * est["body_offset_C_std"][-1]
    T_plain = read_csv_columns(plain, ("T_mean_C",))["T_mean_C"]
    after = slice(200, None)  # the coast after the switch-off at 100 s
    err = np.abs(est["T_mean_C"][after] - truth[after]).mean()
    assert err < 0.7 * np.abs(T_plain[after] - truth[after]).mean()
    capsys.readouterr()
    assert main(["simulate", "--body-temperature", "45", "--out", str(sim)]) == 2
    err_line = capsys.readouterr().err.strip()
    assert "--body-temperature must lie in [30, 42] C" in err_line
    assert len(err_line.splitlines()) == 1
