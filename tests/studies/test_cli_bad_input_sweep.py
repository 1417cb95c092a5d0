"""Bad input a review's sweep of the command line found: one line, exit code 2, and no
output lost, replaced through a link or left half-made."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from estimators.errors import EstimatorConfigError
from estimators.particle import MAX_PARTICLES, PFConfig
from plant.errors import ConfigError, DataError
from studies.cli import main
from studies.config import MAX_NAME_LENGTH, study_from_dict

#: One 1D run of 20 steps with the EKF: a study that runs in about a second.
STUDY = """\
name = "probe"
runs = 1
steps = 20
seed = 1
model = "paper"
bayes = false
[plant]
dim = 1
cells_x = 30
{plant_extra}
[[conditions]]
name = "nominal"
random_halfwidth = 0.2
[[estimators]]
name = "ekf"
"""


def _study_file(tmp_path: Path, plant_extra: str = "", name: str = "probe.toml") -> Path:
    path = tmp_path / name
    path.write_text(STUDY.format(plant_extra=plant_extra))
    return path


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


# ------------------------------------------------------------------ values


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("a" * (MAX_NAME_LENGTH + 1), f"more than {MAX_NAME_LENGTH}"),
        ("..", "not starting with '.'"),
        (".hidden", "not starting with '.'"),
    ],
)
def test_names_that_become_paths_are_checked_first(name, message) -> None:
    raw = {"name": "s", "conditions": [{"name": name}], "estimators": [{"name": "ekf"}]}
    with pytest.raises(ConfigError, match=message):
        study_from_dict(raw)
    with pytest.raises(ConfigError, match=message):
        study_from_dict({**raw, "name": name, "conditions": [{}]})


def test_a_noise_whose_square_overflows_is_refused_by_name() -> None:
    raw = {"name": "s", "conditions": [{}], "estimators": [{"name": "ekf"}]}
    with pytest.raises(ConfigError, match=r"rel_std must be <= 1e\+100"):
        study_from_dict({**raw, "measurement": {"rel_std": 1e300}})
    with pytest.raises(ConfigError, match=r"q_scale must be <= 1e\+06"):
        study_from_dict({**raw, "q_scale": 1e10})
    with pytest.raises(ConfigError, match=r"T_limit_C must lie in \[30, 100\] C"):
        study_from_dict({**raw, "stop": {"T_limit_C": -1000.0}})


@pytest.mark.parametrize("n", [MAX_PARTICLES + 1, 10.5, True, "500"])
def test_particle_counts_are_whole_and_bounded(n) -> None:
    with pytest.raises(EstimatorConfigError, match="n_particles must be an integer in"):
        PFConfig(n_particles=n)
    assert PFConfig(n_particles=500.0).n_particles == 500


def test_seeds_beyond_64_bits_are_one_line(tmp_path, capsys) -> None:
    out = str(tmp_path / "s.csv")
    assert main(["simulate", "--dim", "1", "--steps", "2", "--seed", str(2**63), "--out", out]) == 2
    assert "below 2^63" in _one_line(capsys)
    assert not Path(out).exists()


def test_a_network_too_large_to_train_is_refused(tmp_path, capsys) -> None:
    from nss.architecture import MAX_HIDDEN_WIDTH, NSSArchitecture

    with pytest.raises(ConfigError, match=f"at most {MAX_HIDDEN_WIDTH} units"):
        NSSArchitecture(hidden=(32, 10**8))
    data = tmp_path / "d.npz"
    argv = ["dataset", "--dim", "1", "--cells-x", "20", "--steps", "30", "--out", str(data)]
    assert main(argv) == 0
    out = tmp_path / "m.safetensors"
    argv = ["train", "--data", str(data), "--hidden", "100000000", "--quiet", "--out", str(out)]
    capsys.readouterr()
    assert main(argv) == 2
    assert "hidden layers" in _one_line(capsys)


def test_a_dataset_at_rest_holds_nothing_to_learn() -> None:
    from nss.initialization import fit_linear

    with pytest.raises(DataError, match="stays at rest"):
        fit_linear(np.zeros((4, 31)), np.zeros((4, 30)), 3)


def test_the_file_system_refusing_is_one_line(monkeypatch, capsys) -> None:
    """An OSError no check foresaw (a full disk, say) and a MemoryError."""
    import studies.commands.simulate as simulate

    def full(args):
        raise OSError(28, "No space left on device", "out.csv")

    monkeypatch.setattr(simulate, "run", full)
    assert main(["simulate", "--out", "x.csv"]) == 2
    assert _one_line(capsys) == "necrotherm simulate: error: out.csv: No space left on device"

    def big(args):
        raise MemoryError

    monkeypatch.setattr(simulate, "run", big)
    assert main(["simulate", "--out", "x.csv"]) == 2
    assert "not enough memory" in _one_line(capsys)


# ------------------------------------------------------- study directories


def test_an_empty_output_directory_is_refused(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    study = _study_file(tmp_path)
    assert main(["study", str(study), "--out", ""]) == 2
    assert "output directory is empty" in _one_line(capsys)
    assert not (tmp_path / "study.json").exists() and not (tmp_path / "runs").exists()
    assert main(["demo", "--runs", "1", "--steps", "2", "--out", ""]) == 2
    assert "output directory is empty" in _one_line(capsys)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: (d / "figures").write_text("x"), "figures exists and is not a directory"),
        (lambda d: (d / "recording.rrd").mkdir(), "recording.rrd is a directory"),
        (lambda d: (d / "runs").write_text("x"), "runs exists and is not a directory"),
        (lambda d: (d / "runs" / "nominal").mkdir(parents=True) or None, None),
        (
            lambda d: (d / "runs" / "nominal" / "0000.npz").mkdir(parents=True),
            "0000.npz is a directory",
        ),
    ],
)
def test_a_study_tree_that_cannot_be_written_is_refused_before_any_run(
    tmp_path, capsys, make, message
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    make(out)
    code = main(["study", str(_study_file(tmp_path)), "--out", str(out)])
    if message is None:  # an empty run directory is fine
        assert code == 0
        return
    assert code == 2
    assert message in _one_line(capsys)
    assert not (out / "study.json").exists()


def test_links_and_fifos_among_a_studys_outputs_are_kept(tmp_path) -> None:
    out = tmp_path / "out"
    (out / "figures").mkdir(parents=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "r.rrd").write_text("old")
    (elsewhere / "o.png").write_text("old")
    (out / "recording.rrd").symlink_to(elsewhere / "r.rrd")
    (out / "figures" / "overview.png").symlink_to(elsewhere / "o.png")
    assert main(["study", str(_study_file(tmp_path)), "--out", str(out)]) == 0
    for link, target in (
        (out / "recording.rrd", elsewhere / "r.rrd"),
        (out / "figures" / "overview.png", elsewhere / "o.png"),
    ):
        assert link.is_symlink() and link.resolve() == target
        assert target.stat().st_size > 1000  # the new output, written through the link
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    leftovers = [p.name for p in out.rglob(".*")] + [p.name for p in elsewhere.glob(".*")]
    assert leftovers == []


def test_a_recording_into_a_fifo_is_written_in_place(tmp_path) -> None:
    import threading

    from studies.api import run_study
    from studies.recording import write_recording

    results = run_study(_study_file(tmp_path), tmp_path / "out", figures=False)
    fifo = tmp_path / "rec.fifo"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    write_recording(results, fifo)
    reader.join(timeout=60)
    assert fifo.exists() and not fifo.is_file()  # still the FIFO
    assert got and len(got[0]) > 1000


def test_a_target_beyond_the_tissue_is_refused_before_any_run(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert main(["study", str(_study_file(tmp_path, "depth_m = 0.5")), "--out", str(out)]) == 2
    assert "depth_m must lie inside the 0.02 m deep tissue" in _one_line(capsys)
    assert not out.exists() or not any(out.iterdir())


def test_a_failed_first_run_leaves_no_study_json(tmp_path, monkeypatch) -> None:
    import studies.montecarlo as montecarlo
    from studies.config import load_study
    from studies.executors import make_executor

    def refuse(spec):
        raise ConfigError("a value only a run can check")

    study = load_study(_study_file(tmp_path))[0]
    out = tmp_path / "out"
    monkeypatch.setattr(montecarlo, "execute_run", refuse)
    with pytest.raises(ConfigError, match="only a run"):
        montecarlo.run_study(study, out, executor=make_executor("local", 1))
    assert not (out / "study.json").exists()
    # so that the corrected study runs in the same directory, without --resume
    monkeypatch.undo()
    montecarlo.run_study(study, out, executor=make_executor("local", 1))
    assert (out / "study.json").exists()


def test_run_files_without_their_study_are_not_reused(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert main(["study", str(_study_file(tmp_path)), "--out", str(out)]) == 0
    (out / "study.json").unlink()
    capsys.readouterr()
    assert main(["study", str(_study_file(tmp_path)), "--out", str(out)]) == 2
    assert "holds run files (runs/) but no study.json" in _one_line(capsys)


def test_a_resumed_run_file_without_a_metric_reads_as_nan() -> None:
    from studies.metrics import aggregate

    agg = aggregate([{"a": 1.0, "r": "x"}, {"b": 2.0}, {"a": 3.0, "r": "y"}])
    assert agg["a"]["mean"] == 2.0 and agg["b"]["mean"] == 2.0
    assert agg["r"]["counts"] == {"x": 1, "y": 1}


def test_two_studies_of_one_name_are_refused_before_either_runs(tmp_path, capsys) -> None:
    _study_file(tmp_path, name="base.toml")
    both = tmp_path / "both.toml"
    both.write_text(f'include = ["{tmp_path / "base.toml"}", "{tmp_path / "base.toml"}"]\n')
    out = tmp_path / "out"
    assert main(["study", str(both), "--out", str(out)]) == 2
    assert "two studies named probe" in _one_line(capsys)
    assert not (out / "probe").exists()


# ------------------------------------------------------------ links as --out


def test_demo_into_a_link_replaces_the_target_and_keeps_the_link(tmp_path) -> None:
    real = tmp_path / "real"
    argv = ["demo", "--runs", "1", "--steps", "2", "--estimators", "ekf"]
    assert main([*argv, "--out", str(real)]) == 0
    first = json.loads((real / "study.json").read_text())
    link = tmp_path / "link"
    link.symlink_to(real)
    assert main([*argv, "--out", str(link)]) == 0
    assert link.is_symlink() and link.resolve() == real.resolve()
    assert json.loads((real / "study.json").read_text())["config"] == first["config"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "real"]


def test_a_checkpoint_through_a_link_keeps_its_metadata_beside_its_weights(tmp_path) -> None:
    from nss.checkpoint import load, metadata_path

    data = tmp_path / "d.npz"
    argv = ["dataset", "--dim", "1", "--cells-x", "20", "--steps", "30", "--out", str(data)]
    assert main(argv) == 0
    target = tmp_path / "tgt.safetensors"
    link = tmp_path / "link.safetensors"
    link.symlink_to(target)
    argv = ["train", "--data", str(data), "--epochs", "1", "--warmup-epochs", "0", "--quiet"]
    assert main([*argv, "--latent", "1", "--out", str(link)]) == 0
    assert link.is_symlink() and target.is_file()
    assert metadata_path(link) == metadata_path(target) == tmp_path / "tgt.json"
    assert not (tmp_path / "link.json").exists()
    assert load(link).arch == load(target).arch


def test_an_included_file_is_read_beside_the_file_that_includes_it(tmp_path, monkeypatch) -> None:
    from studies.config import load_study

    (tmp_path / "sub").mkdir()
    _study_file(tmp_path / "sub", name="base.toml")
    (tmp_path / "sub" / "both.toml").write_text('include = ["base.toml"]\n')
    monkeypatch.chdir(tmp_path)  # no base.toml here
    assert [s.name for s in load_study("sub/both.toml")] == ["probe"]


def test_the_longest_name_the_file_system_takes_is_written_atomically(tmp_path) -> None:
    out = tmp_path / ("a" * 251 + ".csv")  # 255 bytes
    assert (
        main(["simulate", "--dim", "1", "--cells-x", "20", "--steps", "3", "--out", str(out)]) == 0
    )
    assert out.read_text().startswith("t_s,")
    assert [p.name for p in tmp_path.iterdir()] == [out.name]
