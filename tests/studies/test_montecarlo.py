"""Monte Carlo studies end to end: executors agree, resume equals an uninterrupted run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from studies.cli import main
from studies.config import study_from_dict
from studies.executors import make_executor
from studies.montecarlo import run_study

TINY = {
    "name": "tiny",
    "runs": 3,
    "steps": 60,
    "seed": 3,
    "model": "paper",
    "eval_until_s": 40.0,
    "plant": {"dim": 1, "cells_x": 100},
    "conditions": [{"random_halfwidth": 0.2, "protocol": "step-off:40"}, {"d_alpha": 0.2}],
    "estimators": [{"name": "openloop"}, {"name": "ekf"}],
}


def _write_toml(path: Path, raw: dict) -> Path:
    lines = [f"{k} = {json.dumps(v)}" for k, v in raw.items() if not isinstance(v, (dict, list))]
    lines += ["[plant]", *(f"{k} = {json.dumps(v)}" for k, v in raw["plant"].items())]
    for c in raw["conditions"]:
        lines += ["[[conditions]]", *(f"{k} = {json.dumps(v)}" for k, v in c.items())]
    for e in raw["estimators"]:
        lines += ["[[estimators]]", *(f"{k} = {json.dumps(v)}" for k, v in e.items())]
    path.write_text("\n".join(lines) + "\n")
    return path


def _runs_csv(out: Path) -> str:
    return (out / "runs.csv").read_text()


def test_local_and_process_executors_give_identical_numbers(tmp_path) -> None:
    study = study_from_dict(TINY)
    a = run_study(study, tmp_path / "local", executor=make_executor("local"))
    b = run_study(study, tmp_path / "process", executor=make_executor("process", 2))
    assert _runs_csv(tmp_path / "local") == _runs_csv(tmp_path / "process")
    assert len(a.runs) == 6
    assert {r["estimator"] for r in a.summary} == {"openloop", "ekf", "bayes"}
    ra, rb = (
        sorted(a.runs, key=lambda r: (r.condition, r.run)),
        sorted(b.runs, key=lambda r: (r.condition, r.run)),
    )
    for x, y in zip(ra, rb, strict=True):
        np.testing.assert_array_equal(x.series["ekf"]["T_mean_C"], y.series["ekf"]["T_mean_C"])


def test_ray_executor_gives_identical_numbers(tmp_path) -> None:
    ray = pytest.importorskip("ray", reason="ray is an optional extra: pip install '.[ray]'")
    study = study_from_dict({**TINY, "runs": 2})
    try:
        ex = make_executor("ray", 2)
        run_study(study, tmp_path / "ray", executor=ex)
    finally:
        ray.shutdown()
    run_study(study, tmp_path / "local", executor=make_executor("local"))
    assert _runs_csv(tmp_path / "ray") == _runs_csv(tmp_path / "local")


def test_study_outputs_and_values(tmp_path) -> None:
    study = study_from_dict(TINY)
    res = run_study(study, tmp_path, executor=make_executor("local"))
    summary = json.loads((tmp_path / "summary.json").read_text())
    recs = {(r["condition"], r["estimator"]): r for r in summary["records"]}
    assert set(recs) == {
        (c, e) for c in ("random20pct", "alpha+20pct") for e in ("openloop", "ekf", "bayes")
    }
    rec = recs[("random20pct", "ekf")]
    assert rec["n_runs"] == 3 and rec["metrics"]["max_err_before_stop_C"]["n"] == 3
    # a noise-free sensor, yet the runs differ: each draws its body temperature
    ol = recs[("alpha+20pct", "openloop")]["metrics"]["max_err_before_stop_C"]
    assert ol["std"] > 0.01 and ol["mean"] > 0.3  # alpha +20 % is a real model error
    # aggregated mean equals the mean of runs.csv rows
    rows = [line.split(",") for line in _runs_csv(tmp_path).splitlines()]
    col = rows[0].index("max_err_before_stop_C")
    vals = [float(r[col]) for r in rows[1:] if r[0] == "random20pct" and r[2] == "ekf"]
    assert np.mean(vals) == pytest.approx(rec["metrics"]["max_err_before_stop_C"]["mean"], rel=1e-5)
    # ... and runs.csv says what each drew, the same for every row of a run
    t0 = rows[0].index("true_T0_C")
    drawn = {(r[0], r[1]): {r[t0]} for r in rows[1:]}
    for r in rows[1:]:
        drawn[(r[0], r[1])].add(r[t0])
    assert all(len(v) == 1 for v in drawn.values()) and len(drawn) == 6
    assert len({next(iter(v)) for v in drawn.values()}) == 6
    alpha = rows[0].index("true_d_alpha")
    assert {r[alpha] for r in rows[1:] if r[0] == "alpha+20pct"} == {"0.2"}
    assert "## random20pct" in (tmp_path / "report.md").read_text()
    assert res.runs_of("random20pct")[0].series["ekf"]["T_mean_C"].shape == (61,)


def test_second_run_into_same_directory_needs_resume(tmp_path) -> None:
    study = study_from_dict({**TINY, "runs": 1})
    run_study(study, tmp_path, executor=make_executor("local"))
    from plant.errors import ConfigError

    with pytest.raises(ConfigError, match="--resume"):
        run_study(study, tmp_path, executor=make_executor("local"))
    with pytest.raises(ConfigError, match="different study"):
        run_study(
            study_from_dict({**TINY, "seed": 99}),
            tmp_path,
            executor=make_executor("local"),
            resume=True,
        )


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("runz = 3\n", "unknown key 'runz'"),
        ("runs = -2\n", "runs must be an integer in [1, "),
        ("seed = -2\n", "seed must be an integer >= 0"),
        ('[[estimators]]\nname = "kalmanish"\n', "unknown estimator 'kalmanish'"),
        ('[[estimators]]\nname = "pf"\nsettings = { n_particles = 1 }\n', "n_particles"),
    ],
)
def test_bad_study_files_exit_2_with_one_line(tmp_path, capsys, content, message) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(content)
    assert main(["study", str(bad), "--executor", "local", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_bad_runs_override(tmp_path, capsys) -> None:
    assert main(["study", "fig6", "--runs", "0", "--out", str(tmp_path / "o")]) == 2
    assert "argument --runs: value must be an integer in [1, " in capsys.readouterr().err


def _numba_threads(_: object) -> int:
    import numba

    return numba.get_num_threads()


def test_pool_workers_run_single_threaded() -> None:
    """Each worker gets one core's worth of numba threads: the pool is the parallelism."""
    results = dict(make_executor("process", 2).map(_numba_threads, [0, 1, 2]))
    assert results == {0: 1, 1: 1, 2: 1}


def _pid(_: object) -> int:
    import os

    return os.getpid()


def test_a_kept_pool_serves_every_map_until_its_block_ends(tmp_path) -> None:
    """Inside ``with``, one pool runs study after study (as ``necrotherm study paper``),
    with the numbers of any other executor; outside, each map has a pool of its own."""
    executor = make_executor("process", 2)
    with executor as pool:
        first = set(dict(pool.map(_pid, range(6))).values())
        study = study_from_dict(TINY)
        kept = run_study(study, tmp_path / "kept", executor=pool)
        again = set(dict(pool.map(_pid, range(6))).values())
        # every worker the pool ever started (it spawns on demand and never replaces one;
        # which of them takes a task is up to it, so the maps' own sets may differ)
        workers = set(pool._pool._processes)
    assert first | again <= workers and len(workers) <= 2  # the same pool, study after study
    run_study(study, tmp_path / "local", executor=make_executor("local"))
    assert _runs_csv(tmp_path / "kept") == _runs_csv(tmp_path / "local")
    assert len(kept.runs) == 6
    after = set(dict(executor.map(_pid, range(6))).values())
    assert after.isdisjoint(first)  # the kept pool was shut: a new one
