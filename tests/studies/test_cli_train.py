"""``necrotherm train`` end to end on a tiny dataset; bad input exits 2 with one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nss import load_dynamics
from plant.dataset import Dataset, save_dataset, simulate_at_depth
from studies.cli import main


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    k = np.arange(80)
    u = np.where(k[None, :] < np.array([10, 20, 40, 60, 80, 5])[:, None], 70.0, 37.0)
    T, c = simulate_at_depth(u)
    path = tmp_path_factory.mktemp("data") / "tiny.npz"
    save_dataset(path, Dataset(name="tiny", u_C=u, T_C=T, cem_min=c, dt_s=1.0, depth_m=0.005))
    return path


def test_train_writes_a_loadable_checkpoint(tiny_data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.safetensors"
    code = main(
        [
            "train",
            "--data",
            str(tiny_data),
            "--out",
            str(out),
            "--preset",
            "fast",
            "--hidden",
            "8,8",
            "--latent",
            "2",
            "--quiet",
        ]
    )
    assert code == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["train_command"].startswith("necrotherm train --data")
    assert "--preset fast" in meta["train_command"]
    assert meta["dataset_hash"] and meta["training"]["epochs"] == 2
    dyn = load_dynamics(out)
    assert dyn.dim == 4
    printed = capsys.readouterr().out
    assert "wrote" in printed
    # the dose error in minutes and, as doses span decades, relative (its validation metric)
    logcem = meta["validation"]["val_max_abs_logcem_err"]
    assert f"log(CEM + 1 min) within {logcem:.3f}" in printed


@pytest.mark.parametrize(
    "argv_tail",
    [
        ["--data", "missing.npz", "--out", "m.safetensors"],
        ["--out", "m.pt"],
        ["--out", "m.safetensors", "--hidden", "8,x"],
        ["--out", "m.safetensors", "--latent", "-1"],
    ],
)
def test_bad_input_exits_2(tiny_data: Path, tmp_path: Path, capsys, argv_tail) -> None:
    argv = ["train", "--quiet", "--preset", "fast"]
    if "--data" not in argv_tail:
        argv += ["--data", str(tiny_data)]
    argv += [
        str(tmp_path / a) if a.endswith((".npz", ".safetensors", ".pt")) else a for a in argv_tail
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("necrotherm train: error:") and "\n" not in err
    assert not list(tmp_path.glob("m.*"))


def test_tampered_checkpoint_exits_2_on_load(tiny_data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.safetensors"
    assert (
        main(
            [
                "train",
                "--data",
                str(tiny_data),
                "--out",
                str(out),
                "--preset",
                "fast",
                "--hidden",
                "4",
                "--latent",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    blob = bytearray(out.read_bytes())
    blob[-1] ^= 1
    out.write_bytes(bytes(blob))
    from nss import CheckpointError

    with pytest.raises(CheckpointError, match="hash"):
        load_dynamics(out)


def test_parametric_dataset_trains_a_model_with_parameter_states(tmp_path: Path) -> None:
    data = tmp_path / "p.npz"
    plant = ["--dim", "1", "--cells-x", "20", "--steps", "30"]
    argv = ["dataset", "--kind", "parametric", *plant, "--episodes", "6", "--alpha-values", "3"]
    assert main([*argv, "--halfwidth", "0.3", "--out", str(data)]) == 0
    out = tmp_path / "m.safetensors"
    base = ["train", "--data", str(data), "--out", str(out), "--preset", "fast", "--quiet"]
    assert main([*base, "--hidden", "4", "--latent", "1", "--parameter-std", "0.002"]) == 0
    dyn = load_dynamics(out)
    assert dyn.state_groups["parameters"] == ("d_alpha", "d_R")
    assert dyn.noise.parameter_std == 0.002
    meta = json.loads(out.with_suffix(".json").read_text())
    assert "--parameter-std 0.002" in meta["train_command"]


def test_parameter_std_needs_parametric_data(tiny_data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.safetensors"
    argv = ["train", "--data", str(tiny_data), "--out", str(out), "--parameter-std", "1e-3"]
    assert main([*argv, "--quiet"]) == 2
    assert "per-episode parameters" in capsys.readouterr().err


def test_datasets_of_two_lengths_train_as_two_groups(
    tiny_data: Path, tmp_path: Path, capsys
) -> None:
    """The paper's short step-offs beside long regulated treatments: one model of both."""
    long = tmp_path / "long.npz"
    argv = ["dataset", "--kind", "regulated", "--episodes", "4", "--steps", "150", "--dim", "1"]
    assert main([*argv, "--out", str(long)]) == 0
    out = tmp_path / "m.safetensors"
    argv = ["train", "--data", str(tiny_data), "--data", str(long), "--out", str(out)]
    assert main([*argv, "--preset", "fast", "--hidden", "8,8", "--latent", "2", "--quiet"]) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["n_episodes"] == 10 and "+" in meta["dataset_hash"]
    assert f"--data {tiny_data} --data {long}" in meta["train_command"]
    assert load_dynamics(out).dim == 4
    # per-episode parameters in one dataset and not in the other: one line, exit 2
    par = tmp_path / "par.npz"
    argv = ["dataset", "--kind", "parametric-regulated", "--episodes", "4", "--steps", "150"]
    assert main([*argv, "--dim", "1", "--alpha-values", "3", "--out", str(par)]) == 0
    capsys.readouterr()
    argv = ["train", "--data", str(tiny_data), "--data", str(par), "--quiet", "--preset", "fast"]
    assert main([*argv, "--out", str(tmp_path / "p.safetensors")]) == 2
    err = capsys.readouterr().err.strip()
    assert "differ in their per-episode parameters" in err and "\n" not in err
    assert not (tmp_path / "p.safetensors").exists()
