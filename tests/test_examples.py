"""The scripts of examples/ run as a researcher would run them, with few runs and steps."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from tests.conftest import HANG_TIMEOUT_S

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=HANG_TIMEOUT_S,
    )


@pytest.fixture(scope="module")
def plugin_study(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("examples") / "plugin"
    proc = _run(
        str(ROOT / "examples" / "plugin_estimator.py"),
        *("--runs", "2", "--steps", "40", "--executor", "local", "--out", str(out)),
        cwd=out.parent,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_every_example_is_tested() -> None:
    assert {p.name for p in (ROOT / "examples").glob("*.py")} == {
        "alpha_sweep.py",
        "custom_figure.py",
        "held_out_mixes.py",
        "plugin_estimator.py",
    }


def test_held_out_mixes_tabulates_every_joint_estimator_per_mix(tmp_path) -> None:
    out = tmp_path / "held-out"
    proc = _run(
        str(ROOT / "examples" / "held_out_mixes.py"),
        *("--runs", "1", "--steps", "30", "--executor", "local", "--out", str(out)),
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[0].split() == ["coverage95", "nees_T_median", "err_after_stop_C"]
    rows = lines[2:-1]  # pandas names each condition on its first row only
    labels = ["ekf", "ukf", "pf", "fls", "mm", "bayes"]
    assert [r.split()[-4] for r in rows] == labels * 3
    assert [r.split()[0] for r in rows[:: len(labels)]] == ["prior-mix", "mix-b", "mix-c"]
    runs = pd.read_csv(out / "runs.csv")
    c = runs[runs.condition == "mix-c"].iloc[0]
    assert (c.true_d_alpha, c.true_d_R, c.true_shift) == pytest.approx((0.25, -0.25, 0.35))
    assert "Study `held-out`" in (out / "report.md").read_text()


def test_alpha_sweep_tabulates_and_plots_the_error_against_its_size(tmp_path) -> None:
    out = tmp_path / "sweep"
    proc = _run(
        str(ROOT / "examples" / "alpha_sweep.py"),
        *("--runs", "1", "--steps", "30", "--executor", "local", "--out", str(out)),
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines[0].split() == ["estimator", "bayes", "ekf", "openloop", "ukf"]
    sizes = [float(line.split()[0]) for line in lines[2:9]]
    assert sizes == [-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3]
    assert (out / "alpha_sweep.png").stat().st_size > 10_000
    runs = pd.read_csv(out / "runs.csv")
    assert len(runs) == 7 * 4  # seven conditions, one run, four rows


def test_the_plugin_estimator_runs_beside_the_builtins(plugin_study) -> None:
    runs = pd.read_csv(plugin_study / "runs.csv")
    assert set(runs["estimator"]) == {"ekf", "ukf", "fading", "fading-0.95", "bayes"}
    fading = runs[runs.estimator == "fading-0.95"]
    assert (fading["estimator_label"] == "fading-0.95").all()
    assert fading["max_err_C"].notna().all() and (fading["coverage95"] > 0).all()
    # it is not the EKF under another name: fading memory changes the numbers
    ekf = runs[runs.estimator == "ekf"]
    assert fading["max_err_C"].to_numpy() != pytest.approx(ekf["max_err_C"].to_numpy())


def test_custom_figure_reads_a_finished_directory(plugin_study, tmp_path) -> None:
    path = tmp_path / "bands.png"
    example = str(ROOT / "examples" / "custom_figure.py")
    proc = _run(
        example, str(plugin_study), "--condition", "table2", "--out", str(path), cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert path.stat().st_size > 10_000
    bad = _run(example, str(plugin_study), "--condition", "nope", cwd=tmp_path)
    assert bad.returncode == 2
    assert (
        bad.stderr.strip()
        .splitlines()[-1]
        .endswith("error: no condition 'nope'; the study has table2, random20pct_shift-20pct")
    )
