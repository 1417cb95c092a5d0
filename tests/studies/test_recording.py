"""The study recording: a valid .rrd whose entity paths and values match the results."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from studies.config import Condition, EstimatorSpec, StopRule, StudyConfig, study_from_dict
from studies.executors import make_executor
from studies.montecarlo import StudyResults, run_study

rr = pytest.importorskip("rerun")

from studies.recording import (  # noqa: E402
    APPLICATION_ID,
    DEPTHS_MM,
    default_blueprint,
    entity_path,
    write_recording,
)
from studies.study_toml import study_toml  # noqa: E402
from tests.conftest import HANG_TIMEOUT_S  # noqa: E402

RERUN = Path(sys.executable).with_name("rerun")


def tiny_study(kind: str) -> StudyConfig:
    """A study that runs in about a second: two estimators, short runs."""
    estimators = (EstimatorSpec(name="openloop"), EstimatorSpec(name="ekf"))
    if kind == "open_loop":
        return StudyConfig(
            name="tiny_open",
            kind="open_loop",
            conditions=(Condition(name="nominal"), Condition(d_alpha=0.2, random_halfwidth=0.2)),
            estimators=estimators,
            runs=3,
            seed=1,
            steps=40,
            eval_until_s=30.0,
            representative_runs=2,
            plant=dataclasses.replace(StudyConfig(name="x").plant, dim=1, cells_x=100),
        )
    return StudyConfig(
        name="tiny_closed",
        kind="closed_loop",
        conditions=(
            Condition(
                name="table2", d_alpha=0.2, d_R=-0.2, random_halfwidth=0.2, protocol="constant:70"
            ),
        ),
        estimators=estimators,
        runs=2,
        seed=9,
        steps=90,
        representative_runs=1,
        stop=StopRule(rules=("paper",)),
        plant=dataclasses.replace(StudyConfig(name="x").plant, dim=1, cells_x=100),
    )


def tiny_results(out_dir: Path, kind: str) -> StudyResults:
    """Run :func:`tiny_study` into ``out_dir`` (locally)."""
    return run_study(tiny_study(kind), out_dir, executor=make_executor("local", 1))


@pytest.fixture(scope="module", params=["open_loop", "closed_loop"])
def results(request, tmp_path_factory) -> StudyResults:
    return tiny_results(tmp_path_factory.mktemp(request.param), request.param)


def _read(path: Path) -> dict[str, list[Any]]:
    """Record batches per entity path."""
    out: dict[str, list[Any]] = defaultdict(list)
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        out[str(chunk.entity_path)].append(chunk.to_record_batch())
    return out


def _scalars(batches: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """(step, value) of a Scalars entity, sorted by step."""
    steps, vals = [], []
    for b in batches:
        if "Scalars:scalars" not in b.schema.names:
            continue
        steps += b.column("step").to_pylist()
        vals += [v[0] for v in b.column("Scalars:scalars").to_pylist()]
    order = np.argsort(steps, kind="stable")
    return np.asarray(steps)[order], np.asarray(vals, dtype=np.float64)[order]


def _check_depth_profile(batches: list[Any], profile_C: np.ndarray) -> None:
    """The bar chart over depth: its depths and colour once, the rise above 37 C per frame."""
    static = [b for b in batches if "step" not in b.schema.names]
    (abscissa,) = [v for b in static for v in b.column("BarChart:abscissa").to_pylist()]
    np.testing.assert_allclose(abscissa[0]["buffer"], DEPTHS_MM)
    frames = {}
    for b in batches:
        if "step" in b.schema.names:
            steps, values = b.column("step").to_pylist(), b.column("BarChart:values").to_pylist()
            frames.update({k: v[0] for k, v in zip(steps, values, strict=True)})
    assert 0 in frames and len(frames) > 10
    for k, tensor in frames.items():
        np.testing.assert_allclose(tensor["buffer"], profile_C[k] - 37.0, atol=1e-12)


@pytest.fixture(scope="module")
def recording(results) -> tuple[StudyResults, Path, dict[str, list[Any]]]:
    path = write_recording(results)
    return results, path, _read(path)


def test_entity_paths_follow_the_layout() -> None:
    assert entity_path("nominal", "plant", "T_C", run=3) == "/cond/nominal/run/0003/plant/T_C"
    assert (
        entity_path("table2", "est", "ekf/predictive", "nis", run=0)
        == "/cond/table2/run/0000/est/ekf/predictive/nis"
    )
    assert entity_path("a+20pct", "envelope", "ekf", "T_err_C", "p05") == (
        "/cond/a\\+20pct/envelope/ekf/T_err_C/p05"
    )


def test_rerun_verifies_the_file(recording) -> None:
    results, path, _ = recording
    assert path == results.out_dir / "recording.rrd"
    assert path.stat().st_size > 10_000
    assert not list(path.parent.glob(".recording.rrd.*"))  # no temporary left behind
    if not RERUN.exists():
        pytest.skip("rerun executable not beside the interpreter")
    proc = subprocess.run(
        [str(RERUN), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=HANG_TIMEOUT_S,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_representative_runs_hold_the_full_series(recording) -> None:
    results, _, data = recording
    study = results.study
    for cond in study.conditions:
        runs = results.runs_of(cond.name)
        for run in runs[: study.representative_runs]:
            ref_label = "oracle" if study.kind == "closed_loop" else results.labels()[0]
            ref = run.series[ref_label]
            steps, T = _scalars(data[entity_path(cond.name, "plant", "T_C", run=run.run)])
            np.testing.assert_array_equal(steps, np.arange(ref["T_true_C"].size))
            np.testing.assert_allclose(T, ref["T_true_C"], rtol=0, atol=1e-12)
            _, y = _scalars(data[entity_path(cond.name, "sensor", "y_CEM_min", run=run.run)])
            ok = np.isfinite(ref["y_cem_min"])
            np.testing.assert_allclose(y, ref["y_cem_min"][ok], atol=1e-12)
            for label, s in run.series.items():
                p = entity_path(cond.name, "est", label, "T_mean_C", run=run.run)
                np.testing.assert_allclose(_scalars(data[p])[1], s["T_mean_C"], atol=1e-12)
                hi = _scalars(data[entity_path(cond.name, "est", label, "T_hi_C", run=run.run)])[1]
                np.testing.assert_allclose(hi, s["T_mean_C"] + 1.959963984540054 * s["T_std_C"])
                assert data[entity_path(cond.name, "est", label, "nis", run=run.run)] or (
                    label == "oracle"
                )
            assert data[entity_path(cond.name, "plant", "depth", "heatmap", run=run.run)]
            _check_depth_profile(
                data[entity_path(cond.name, "plant", "depth", "profile", run=run.run)],
                next(s["profile_C"] for s in run.series.values() if "profile_C" in s),
            )
        # Runs past the representative ones: no series, but their metrics are logged.
        for run in runs[study.representative_runs :]:
            assert entity_path(cond.name, "plant", "T_C", run=run.run) not in data


def test_stop_events_are_logged(recording) -> None:
    results, _, data = recording
    if results.study.kind != "closed_loop":
        pytest.skip("open loop has no stop")
    run = results.runs_of("table2")[0]
    batches = data[entity_path("table2", "events", run=run.run)]
    texts = [t for b in batches for row in b.column("TextLog:text").to_pylist() for t in row]
    stop = run.metrics["ekf/paper"]["stop_time_s"]
    assert any(t.startswith("ekf/paper: stop") and f"{stop:g} s" in t for t in texts)


def test_envelope_and_summary_cover_every_run(recording) -> None:
    results, _, data = recording
    for cond in results.study.conditions:
        runs = results.runs_of(cond.name)
        for label in results.labels():
            err = np.stack(
                [r.series[label]["T_mean_C"] - r.series[label]["T_true_C"] for r in runs]
            )
            p50 = _scalars(data[entity_path(cond.name, "envelope", label, "T_err_C", "p50")])[1]
            np.testing.assert_allclose(p50, np.nanpercentile(err, 50, axis=0), atol=1e-12)
            metric = "stop_time_s" if results.study.kind == "closed_loop" else "mean_nees_T"
            (batch,) = data[entity_path(cond.name, "summary", metric, label)]
            (tensor,) = batch.column("BarChart:values").to_pylist()[0]
            expected = np.nan_to_num([r.metrics[label][metric] for r in runs], nan=0.0)
            assert tensor["shape"] == [len(runs)]
            np.testing.assert_allclose(tensor["buffer"], expected)
    assert "/summary/table" in data


def test_properties_hold_the_study(recording) -> None:
    results, _, data = recording
    (batch,) = [b for b in data["/__properties/study"] if "toml" in b.schema.names]
    text = batch.column("toml").to_pylist()[0][0]
    assert study_from_dict(tomllib.loads(text)) == results.study
    assert batch.column("seed").to_pylist()[0][0] == results.study.seed
    assert batch.column("package_version").to_pylist()[0][0]


def test_study_toml_round_trips_a_preset() -> None:
    from studies.config import load_study

    for study in load_study("fig9") + load_study("fig6"):
        assert study_from_dict(tomllib.loads(study_toml(study))) == study


def test_blueprint_has_a_tab_per_condition_and_a_summary(results) -> None:
    bp = default_blueprint(results)
    tabs = bp.root_container
    names = [c.name for c in tabs.contents]
    assert names == [*(c.name for c in results.study.conditions), "Summary"]
    assert APPLICATION_ID == "necrotherm"


def test_writing_reads_results_only(results, monkeypatch, tmp_path) -> None:
    import studies.runs

    def boom(*args, **kwargs):
        raise AssertionError("the recording must not re-run the study")

    monkeypatch.setattr(studies.runs, "execute_run", boom)
    monkeypatch.setattr(studies.runs, "assumed_dynamics", boom)
    assert write_recording(results, tmp_path / "again.rrd").stat().st_size > 0


def test_parameter_states_are_logged_with_their_truth(tmp_path) -> None:
    """A study estimating the sensor's shift: its posterior per row and its true value."""
    study = dataclasses.replace(
        tiny_study("open_loop"),
        conditions=(Condition(shift=0.3, random_halfwidth=0.2),),
        measurement=dataclasses.replace(StudyConfig(name="x").measurement, estimate_shift=True),
        runs=1,
        representative_runs=1,
    )
    res = run_study(study, tmp_path, executor=make_executor("local", 1))
    data = _read(write_recording(res))
    cond, run = study.conditions[0].name, res.runs[0]
    _, true = _scalars(data[entity_path(cond, "plant", "param", "sensor_shift", run=0)])
    np.testing.assert_array_equal(true, np.full(41, 0.3))
    i = run.state_names.index("sensor_shift")
    s = run.series["ekf"]
    _, mean = _scalars(
        data[entity_path(cond, "est", "ekf", "param", "sensor_shift", "mean", run=0)]
    )
    _, hi = _scalars(data[entity_path(cond, "est", "ekf", "param", "sensor_shift", "hi", run=0)])
    np.testing.assert_allclose(mean, s["x_mean"][:, i], rtol=1e-12)
    np.testing.assert_allclose(hi, s["x_mean"][:, i] + 1.959963984540054 * s["x_std"][:, i])


def test_each_estimator_has_its_panel_and_every_plot_shows_the_whole_run(results) -> None:
    """A condition's tab: a panel per estimator (its variants inside), then the comparisons."""
    bp = default_blueprint(results)
    tab = bp.root_container.contents[0]
    panels, comparison, sensing = tab.contents[:3]
    pairs = results.pairs()
    estimators = list(dict.fromkeys(e for e, _ in pairs.values() if e))
    closed = results.study.kind == "closed_loop"
    titles = [v.name.split(" · ")[0] for v in panels.contents]
    references = ["references (true plant)"] if closed else []
    assert titles == [*estimators, *references]
    first = panels.contents[0]
    run = results.runs_of(results.study.conditions[0].name)[0]
    # the panel holds every variant of its estimator, with its band, and nothing else
    mine = [label for label, (e, _) in pairs.items() if e == estimators[0]]
    shown = {c.split("/est/")[1].rsplit("/", 1)[0] for c in first.contents if "/est/" in c}
    assert shown == set(mine)
    assert any(c.endswith("/T_lo_C") for c in first.contents)
    assert any(c.endswith("/limit/T_limit_C") for c in first.contents) == closed
    end_ns = round(float(run.t_s[-1]) * 1e9)
    for view in [*panels.contents, comparison.contents[0], comparison.contents[2]]:
        assert repr(view.properties["TimeAxis"]).count(f"'end': {end_ns}") == 1, view.name
    heatmap = sensing.contents[1]
    assert heatmap.origin.endswith("/plant/depth/heatmap")
    assert sensing.column_shares[1] == max(sensing.column_shares)  # the room it needs


def test_a_planners_plans_are_kept_and_shown_moving_with_the_time_cursor(tmp_path) -> None:
    from studies.config import ControllerSpec
    from studies.storage import load_run, run_path

    study = dataclasses.replace(
        tiny_study("closed_loop"),
        name="plans",
        runs=1,
        steps=40,
        estimators=(EstimatorSpec(name="ekf"),),
        controllers=(ControllerSpec(name="mpc", settings=(("resolve_s", 10.0),)),),
        stop=StopRule(rules=("paper",), margin_C=0.1),
    )
    results = run_study(study, tmp_path / "plans", executor=make_executor("local", 1))
    cond = study.conditions[0].name
    stored = load_run(run_path(results.out_dir, cond, 0)).series["ekf/mpc"]
    # a solve every 10 s: at 0, 10, 20, 30, 40 s; each plan covers plan_s + coast_s = 120 s
    np.testing.assert_array_equal(stored["plan_t_s"], [0.0, 10.0, 20.0, 30.0, 40.0])
    assert stored["plan_T_C"].shape == stored["plan_T_std_C"].shape == (5, 120)
    assert np.all(stored["plan_T_std_C"] > 0) and stored["plan_ok"].tolist() == [1.0] * 5
    assert "plan_t_s" not in results.runs[0].series["oracle"]  # the oracle plans nothing
    data = _read(write_recording(results))
    plan = entity_path(cond, "est", "ekf/mpc", "plan", "plan", run=0)
    steps = sorted(
        s for b in data[plan] if "step" in b.schema.names for s in b.column("step").to_pylist()
    )
    assert steps == [0, 10, 20, 30, 40]
    views = default_blueprint(results).root_container.contents[0].contents[3].contents
    assert [v.origin for v in views] == [entity_path(cond, "est", "ekf/mpc", "plan", run=0)]
