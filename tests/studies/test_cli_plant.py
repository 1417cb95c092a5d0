"""``necrotherm simulate`` and ``necrotherm dataset`` end to end."""

from __future__ import annotations

import numpy as np
import pytest

from plant import load_dataset
from plant.io import read_csv_columns
from studies.cli import main


def test_simulate_writes_the_documented_columns(tmp_path, capsys) -> None:
    out = tmp_path / "sim.csv"
    assert (
        main(
            [
                "simulate",
                "--protocol",
                "step-off:100",
                "--random",
                "0.2",
                "--dim",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    header = out.read_text().splitlines()[0]
    assert header == "t_s,u_C,T_C,CEM_min,y_CEM_min"
    cols = read_csv_columns(out, ["t_s", "T_C"])
    assert len(cols["t_s"]) == 501
    assert cols["T_C"][100] == pytest.approx(48.045, abs=0.05)  # semi-infinite solution
    rel = cols["y_CEM_min"][1:] / cols["CEM_min"][1:] - 1
    assert np.all(np.abs(rel) <= 0.2 + 1e-6)
    assert "peak T" in capsys.readouterr().out


def test_simulate_applies_modelling_errors(tmp_path) -> None:
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    main(["simulate", "--dim", "1", "--out", str(a)])
    main(["simulate", "--dim", "1", "--alpha-error", "0.2", "--r-error", "-0.2", "--out", str(b)])
    ta, tb = read_csv_columns(a, ["T_C"])["T_C"], read_csv_columns(b, ["T_C"])["T_C"]
    assert tb[100] > ta[100] + 0.5


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--protocol", "warp:1"], "unknown protocol"),
        (["--protocol", "constant:80"], "outside the device range"),
        (["--conductivity", "-0.5"], "argument --conductivity: value must be > 0"),
        (["--random", "-0.1"], "argument --random: value must be >= 0"),
        (["--random", "5"], "--random 5 with --shift 0 gives negative sensed doses"),
        (["--shift", "-0.9", "--random", "0.2"], "with --shift -0.9 gives negative"),
        (["--seed", "-1"], "argument --seed: value must be an integer >= 0, got -1"),
        (["--seed", "1.5"], "argument --seed: expected an integer seed >= 0"),
        (["--alpha-error", "inf"], "argument --alpha-error: value must be a finite number"),
        (["--alpha-error", "nan"], "argument --alpha-error: value must be a finite number"),
        (["--alpha-error", "-1"], "argument --alpha-error: value must lie in (-1, inf)"),
        (["--r-error", "1"], "argument --r-error: value must lie in (-1, 1)"),
        (["--dropout", "1"], "argument --dropout: value must lie in [0, 1)"),
        (["--protocol", "step-off:inf"], "t_off must be a finite number"),
        (["--protocol", "random:-3"], "random protocol seed must be an integer >= 0"),
        (["--protocol", "pulses:10,10,inf"], "count must be an integer"),
        (["--steps", "0"], "argument --steps: value must be an integer in [1, "),
        (["--cells-x", "10000000"], "argument --cells-x: value must be an integer in [2, "),
    ],
)
def test_simulate_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, message) -> None:
    out = tmp_path / "sim.csv"
    assert main(["simulate", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_unwritable_output_path(tmp_path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["simulate", "--out", str(blocker / "sim.csv")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_existing_output_survives_a_failed_run(tmp_path) -> None:
    out = tmp_path / "sim.csv"
    out.write_text("keep me")
    assert main(["simulate", "--protocol", "constant:99", "--out", str(out)]) == 2
    assert out.read_text() == "keep me"


def test_dataset_command(tmp_path, capsys) -> None:
    out = tmp_path / "data" / "paper.npz"
    assert main(["dataset", "--dim", "1", "--steps", "60", "--out", str(out)]) == 0
    ds = load_dataset(out)
    assert ds.n_episodes == 60 and ds.name == "paper"
    assert "content hash" in capsys.readouterr().out
    both = tmp_path / "both.npz"
    assert (
        main(
            [
                "dataset",
                "--kind",
                "both",
                "--episodes",
                "5",
                "--steps",
                "60",
                "--dim",
                "1",
                "--out",
                str(both),
            ]
        )
        == 0
    )
    assert load_dataset(both).n_episodes == 65
