"""Run files: each row's (estimator, controller) pair is stored, and older files still load."""

from __future__ import annotations

import io
import json

import numpy as np

from studies.outputs import runs_csv
from studies.runs import ORACLE, RunResult
from studies.storage import load_run, pairs_from_labels, pairs_of, run_path, save_run

_NAMES = ("u_C", "T_true_C", "cem_true_min", "y_cem_min", "T_mean_C", "T_std_C")


def _series(k: int = 4) -> dict[str, np.ndarray]:
    s = {name: np.linspace(37.0, 40.0, k) for name in _NAMES}
    s["cov"] = np.tile(np.eye(2), (k, 1, 1))
    return s


def _closed_result() -> RunResult:
    labels = [ORACLE, "ekf/paper", "ekf/predictive"]
    return RunResult(
        "table2",
        1,
        {label: _series() for label in labels},
        {label: {"rmse_C": 0.5, "stop_reason": "temperature"} for label in labels},
        np.arange(4.0),
        {
            ORACLE: ("", ORACLE),
            "ekf/paper": ("ekf", "paper"),
            "ekf/predictive": ("ekf", "predictive"),
        },
    )


def test_a_run_file_keeps_the_pairs(tmp_path) -> None:
    result = _closed_result()
    path = run_path(tmp_path, result.condition, result.run)
    assert path == tmp_path / "runs" / "table2" / "0001.npz"
    save_run(path, result)
    back = load_run(path)
    assert back.pairs == result.pairs
    assert list(back.series) == list(result.series)
    for label, s in result.series.items():
        for name, a in s.items():
            np.testing.assert_array_equal(back.series[label][name], a)


def test_pairs_stored_win_over_the_label(tmp_path) -> None:
    """A label is only a name: what the row stands for comes from the stored pair."""
    result = RunResult(
        "c",
        0,
        {"fast": _series()},
        {"fast": {"rmse_C": 1.0}},
        np.arange(4.0),
        {"fast": ("ekf_tuned", "paper")},
    )
    save_run(tmp_path / "r.npz", result)
    assert load_run(tmp_path / "r.npz").pairs == {"fast": ("ekf_tuned", "paper")}


def test_a_run_file_without_pairs_derives_them_from_its_labels(tmp_path) -> None:
    """Files written before the pairs were stored load with the pairs the labels spell."""
    result = _closed_result()
    arrays = {f"{lb}::{k}": v for lb, s in result.series.items() for k, v in s.items()}
    meta = {
        "condition": "table2",
        "run": 1,
        "metrics": result.metrics,
        "labels": list(result.series),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, t_s=result.t_s, meta_json=np.str_(json.dumps(meta)), **arrays)
    path = tmp_path / "old.npz"
    path.write_bytes(buf.getvalue())
    assert load_run(path).pairs == result.pairs


def test_pairs_from_labels() -> None:
    assert pairs_from_labels(["openloop", "ekf"]) == {
        "openloop": ("openloop", "protocol"),
        "ekf": ("ekf", "protocol"),
    }
    assert pairs_from_labels([ORACLE, "pf/paper"]) == {
        ORACLE: ("", ORACLE),
        "pf/paper": ("pf", "paper"),
    }
    # results built in memory without pairs get the derived ones
    bare = RunResult("c", 0, {}, {"openloop": {}, "ekf": {}})
    assert pairs_of(bare) == {"openloop": ("openloop", "protocol"), "ekf": ("ekf", "protocol")}


def test_runs_csv_writes_the_pair_beside_the_label() -> None:
    rows = [line.split(",") for line in runs_csv([_closed_result()]).splitlines()]
    assert rows[0][:6] == [
        "condition",
        "run",
        "estimator",
        "estimator_label",
        "controller",
        "rmse_C",
    ]
    assert [r[2:5] for r in rows[1:]] == [
        [ORACLE, "", ORACLE],
        ["ekf/paper", "ekf", "paper"],
        ["ekf/predictive", "ekf", "predictive"],
    ]
