"""Inputs the command-line fuzzer found: each is one line on stderr and exit code 2."""

from __future__ import annotations

import pytest

from studies.cli import main

TINY = ["--dim", "1", "--cells-x", "20", "--steps", "5"]


@pytest.fixture
def short_dataset(tmp_path):
    path = tmp_path / "d6.npz"
    assert (
        main(["dataset", "--dim", "1", "--cells-x", "20", "--steps", "6", "--out", str(path)]) == 0
    )
    return path


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["simulate", *TINY, "--perfusion", "1e308"], "perfusion_kg_per_m3_s must lie in [0, 100]"),
        (["simulate", *TINY, "--perfusion", "1e300"], "perfusion_kg_per_m3_s must lie in [0, 100]"),
        (["simulate", *TINY, "--conductivity", "1e308"], "k_W_per_m_C must lie in [0.001, 100]"),
        (["dataset", *TINY, "--conductivity", "1e-300"], "k_W_per_m_C must lie in [0.001, 100]"),
        (["dataset", *TINY, "--kind=--"], "--kind must be paper, extended, both, parametric"),
        (["dataset", *TINY, "--depth-mm", "nan"], "argument --depth-mm: value must be a finite"),
        (["dataset", *TINY, "--kind", "extended", "--seed", "-1"], "argument --seed"),
        (["view", "a\nb"], "no recording at a\\nb"),
        (["train", "--data", "/dev/null"], "/dev/null is not a readable .npz dataset"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message) -> None:
    """Overflowing tissue, an argparse corner, NaN options, line breaks, an empty file."""
    out = ["--out", str(tmp_path / ("m.safetensors" if argv[0] == "train" else "o.csv"))]
    assert main([*argv, *(out if argv[0] != "view" else [])]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_a_file_name_too_long_is_one_line(tmp_path, capsys) -> None:
    """ENAMETOOLONG from the file system, for a file and for the demo's directory."""
    name = "a" * 300
    assert main(["simulate", *TINY, "--out", str(tmp_path / f"{name}.csv")]) == 2
    assert "File name too long" in capsys.readouterr().err
    assert main(["demo", "--runs", "1", "--steps", "2", "--out", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "File name too long" in err


def test_demo_under_a_file_is_one_line(tmp_path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["demo", "--runs", "1", "--steps", "2", "--out", str(blocker / "demo")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a directory" in err.lower()


def test_episodes_too_short_for_the_latent_order(tmp_path, capsys, short_dataset) -> None:
    argv = ["train", "--data", str(short_dataset), "--latent", "3", "--epochs", "1"]
    assert main([*argv, "--quiet", "--out", str(tmp_path / "m.safetensors")]) == 2
    err = capsys.readouterr().err.strip()
    assert "too short to realise a linear model of order 4" in err
    assert len(err.splitlines()) == 1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--latent-std", "1e300"], "argument --latent-std: value must be <= 1e+100"),
        (["--prior-T-std", "1e200"], "argument --prior-T-std: value must be <= 1e+100"),
    ],
)
def test_standard_deviations_whose_square_overflows(tmp_path, capsys, argv, message) -> None:
    """A std is squared into a variance; one beyond 1e100 is refused by name."""
    assert main(["estimate", str(tmp_path / "x.csv"), *argv, "--out", str(tmp_path / "e")]) == 2
    assert message in capsys.readouterr().err


def test_huge_integers_are_not_finite_numbers() -> None:
    """An integer beyond a float's range (Python or TOML) is a ConfigError, not OverflowError."""
    from plant.errors import ConfigError
    from studies.config import Condition, PriorSpec

    with pytest.raises(ConfigError, match="d_alpha must be a finite number, got an integer"):
        Condition(d_alpha=10**400)
    with pytest.raises(ConfigError, match=r"T_std_C must be <= 1e\+100"):
        PriorSpec(T_std_C=1e308)
