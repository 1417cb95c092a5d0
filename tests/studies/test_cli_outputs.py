"""Every writing command under the output-path policy, and estimate's dose checks."""

from __future__ import annotations

import io
import os
import stat
import subprocess
import sys
import threading

import numpy as np
import pytest

from plant.io import read_csv_columns, write_csv_columns
from studies.cli import main
from tests.conftest import HANG_TIMEOUT_S
from tests.plant.test_output_policy import read_only_directory
from tests.studies.test_cli_estimate import sim_csv, toy_model  # noqa: F401  (fixtures)

SIM = ["simulate", "--dim", "1", "--cells-x", "20", "--steps", "30"]


def test_simulate_to_stdout_puts_the_summary_on_stderr(capfd) -> None:
    """``--out -``: the CSV alone on stdout, the human summary on stderr."""
    assert main([*SIM, "--out", "-"]) == 0
    out, err = capfd.readouterr()
    assert out.splitlines()[0] == "t_s,u_C,T_C,CEM_min,y_CEM_min"
    assert len(out.splitlines()) == 32
    assert "peak T" in err and "wrote standard output" in err
    cols = read_csv_columns(_text_file(out), ["T_C"])
    assert cols["T_C"][0] == pytest.approx(37.0)


def _text_file(text: str):
    import tempfile

    f = tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False)
    with f:
        f.write(text)
    return f.name


def test_simulate_into_a_fifo_read_by_a_thread(tmp_path) -> None:
    """A named pipe receives the CSV and is still a pipe afterwards."""
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    received = io.BytesIO()
    reader = threading.Thread(target=lambda: received.write(fifo.read_bytes()))
    reader.start()
    assert main([*SIM, "--out", str(fifo)]) == 0
    reader.join(timeout=HANG_TIMEOUT_S)
    assert not reader.is_alive()
    assert received.getvalue().decode().splitlines()[0] == "t_s,u_C,T_C,CEM_min,y_CEM_min"
    assert stat.S_ISFIFO(fifo.lstat().st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe.csv"]


def test_simulate_through_a_symlink_keeps_the_link(tmp_path) -> None:
    """The link's target gets the CSV; the link itself stays."""
    target = tmp_path / "real.csv"
    target.write_text("old")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    assert main([*SIM, "--out", str(link)]) == 0
    assert link.is_symlink()
    assert target.read_text().startswith("t_s,u_C")


@pytest.mark.parametrize("command", ["simulate", "estimate"])
def test_a_read_only_output_is_one_line_before_any_work(
    tmp_path,
    capsys,
    command,
    toy_model,  # noqa: F811
    sim_csv,  # noqa: F811
) -> None:
    """Exit 2 with one line naming the path; the input is never read."""
    with read_only_directory(tmp_path) as ro:
        out = ro / "out.csv"
        if command == "simulate":
            argv = [*SIM, "--out", str(out)]
        else:
            argv = ["estimate", str(tmp_path / "not-there.csv"), "--out", str(out)]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "cannot write" in err and "out.csv" in err
        assert "not-there" not in err  # refused before the input was looked at


def test_estimate_to_stdout(capfd, sim_csv, toy_model) -> None:  # noqa: F811
    """``estimate --out -`` writes the estimate CSV to stdout, the summary to stderr."""
    path, _ = sim_csv
    assert main(["estimate", str(path), "--estimator", "ekf", "--out", "-"]) == 0
    out, err = capfd.readouterr()
    assert out.splitlines()[0] == "t_s,T_mean_C,T_std_C,CEM_mean_min,CEM_std_min"
    assert len(out.splitlines()) == 162
    assert "ekf over 161 rows" in err


def _record(tmp_path, y: np.ndarray):
    K = y.size - 1
    path = tmp_path / "rec.csv"
    write_csv_columns(
        path,
        {"t_s": np.arange(K + 1.0), "u_C": np.full(K + 1, 60.0), "y_CEM_min": y},
    )
    return path


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (-0.5, "rec.csv:12: y_CEM_min -0.5 is negative"),
        (1e308, "rec.csv:12: y_CEM_min 1e+308 exceeds"),
        (2.0e9, "rec.csv:12: y_CEM_min 2e+09 exceeds"),
    ],
)
def test_impossible_doses_name_their_row(tmp_path, capsys, toy_model, bad, message) -> None:  # noqa: F811
    """Negative doses, and doses 70 C could not deliver in the record, are rejected by row."""
    y = np.linspace(0.0, 1.0, 41)
    y[10] = bad
    path = _record(tmp_path, y)
    out = tmp_path / "est.csv"
    assert main(["estimate", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()
    # The switch passes raw data through: the estimator then runs (a negative dose is
    # a usable measurement) or fails on the dose with its own one-line error.
    code = main(["estimate", str(path), "--allow-raw-doses", "--out", str(out)])
    err = capsys.readouterr().err
    assert "y_CEM_min" not in err
    assert code == 0 if bad < 0 else code in (0, 2)
    assert out.exists() == (code == 0)


def test_the_dose_bound_is_twice_70_C_over_the_record() -> None:
    """0.5^(43 - 70) min per min at 70 C, for 40 s, times two."""
    from studies.commands.estimate import max_plausible_dose_min

    assert max_plausible_dose_min(40.0) == pytest.approx(2 * 0.5**-27 * 40 / 60, rel=1e-12)


def test_dataset_and_train_refuse_unwritable_outputs_first(tmp_path, capsys) -> None:
    """Both check --out before building data or training."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["dataset", "--dim", "1", "--steps", "5", "--out", str(blocker / "d.npz")]) == 2
    assert "not a directory" in capsys.readouterr().err.lower()
    argv = ["train", "--data", str(tmp_path / "absent.npz"), "--out"]
    assert main([*argv, str(blocker / "m.safetensors")]) == 2
    err = capsys.readouterr().err
    assert "not a directory" in err.lower() and "absent" not in err


def _necrotherm(*argv: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "studies", *argv], check=False, **kwargs)


def test_dev_stdout_redirected_to_a_file_holds_the_csv_alone(tmp_path) -> None:
    """``--out /dev/stdout > f``: f gets the CSV, the summary goes to stderr."""
    target = tmp_path / "redirected.csv"
    with target.open("wb") as f:
        done = _necrotherm(*SIM, "--out", "/dev/stdout", stdout=f, stderr=subprocess.PIPE)
    assert done.returncode == 0, done.stderr
    lines = target.read_text().splitlines()
    assert lines[0] == "t_s,u_C,T_C,CEM_min,y_CEM_min" and len(lines) == 32
    assert b"peak T" in done.stderr


def test_dev_stdout_into_a_pipe_and_binary_outputs_to_dev_null(tmp_path) -> None:
    """A pipe gets the CSV only; a dataset may go to /dev/null even when stdout is /dev/null."""
    done = _necrotherm(*SIM, "--out", "/dev/stdout", capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.splitlines()[0] == "t_s,u_C,T_C,CEM_min,y_CEM_min"
    assert "peak T" not in done.stdout
    args = ("dataset", "--dim", "1", "--cells-x", "20", "--steps", "5", "--out", "/dev/null")
    done = _necrotherm(*args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert done.returncode == 0, done.stderr
    assert stat.S_ISCHR(os.lstat("/dev/null").st_mode)


def test_the_study_help_names_every_shipped_preset(capsys) -> None:
    from studies.config import preset_names

    assert main(["study", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps the help
    assert f"preset name ({', '.join(preset_names())}) or a file" in text
