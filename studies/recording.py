"""The study's rerun recording: ``recording.rrd`` with a default blueprint.

This is the only module that imports ``rerun``. One explicit
:class:`rerun.RecordingStream` per study (application id ``necrotherm``, a fresh
recording id), saved with its default blueprint before any data is logged; no
global recording is created. Everything is read from a finished
:class:`studies.montecarlo.StudyResults` except the depth profile, which is
recomputed from the logged inputs on a 1D plant (exact for the paper's geometry).

Layout (entity paths come from :func:`entity_path`)::

    /cond/{cond}/run/{run:04d}/plant/{T_C,CEM_min,u_C}      truth (closed loop: the oracle's)
    /cond/{cond}/run/{run:04d}/plant/depth/{profile,heatmap} T along the mid-line, 0-20 mm
                                                            (profile: T - 37 C; heatmap: T,
                                                            depth x step)
    /cond/{cond}/run/{run:04d}/limit/T_limit_C              closed loop: the safety limit
    /cond/{cond}/run/{run:04d}/est/{label}/plan/{plan,truth,ticks}  a planner's plan per
                                                            solve (2D: x min, y T_limit - T)
    /cond/{cond}/run/{run:04d}/sensor/y_CEM_min             measured CEM
    /cond/{cond}/run/{run:04d}/est/{label}/{T_mean_C,T_lo_C,T_hi_C,CEM_mean_min,nis}
    /cond/{cond}/run/{run:04d}/est/{label}/{T_true_C,u_C}   closed loop: its own plant
    /cond/{cond}/run/{run:04d}/est/{label}/noise_scale      the sensor noise level it learned
    /cond/{cond}/run/{run:04d}/est/{label}/param/{name}/{mean,lo,hi}  parameter states
    /cond/{cond}/run/{run:04d}/plant/param/{name}           the parameter's true value
    /cond/{cond}/run/{run:04d}/events                       stop and ablated, text logs
    /cond/{cond}/envelope/{label}/T_err_C/{p05,p50,p95}     across all runs
    /cond/{cond}/summary/{metric}/{label}                   per-run metric, every run
    /summary/table                                          the summary table (markdown)

Timelines: ``step`` (sequence) and ``t_s`` (duration). Full series are logged for
the study's ``representative_runs`` first runs of each condition, each series with
one ``send_columns`` call; every run's metrics go into the summary bar charts.
"""

from __future__ import annotations

import math
import subprocess
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from plant.dose import ABLATION_THRESHOLD_MIN
from plant.output_paths import check_output, output_file
from plant.tissue import BRAIN
from plant.version import package_version
from studies.figures import Z95, pair_color, rgb255
from studies.metrics import percentiles_over_runs
from studies.runs import PROFILE_DEPTHS_M, TRUE_PARAMETER, row_has_belief
from studies.storage import pairs_of
from studies.study_toml import study_toml

__all__ = [
    "APPLICATION_ID",
    "DEPTHS_MM",
    "RECORDING_NAME",
    "default_blueprint",
    "entity_path",
    "representative_runs",
    "study_toml",
    "write_recording",
]

APPLICATION_ID = "necrotherm"
RECORDING_NAME = "recording.rrd"
#: Depths of the logged temperature profile (mm from the ablation surface).
DEPTHS_MM = np.asarray(PROFILE_DEPTHS_M) * 1e3
_PERCENTILES = (5, 50, 95)
_OPEN_METRICS = ("max_err_before_stop_C", "rmse_before_stop_C", "coverage95", "mean_nees_T")
_CLOSED_METRICS = (
    "stop_time_s",
    "peak_T_after_stop_C",
    "cem_delivered_min",
    "max_err_before_stop_C",
)
_PROFILE_FRAMES = 200
_LIMIT_COLOR = "#d62728"


def entity_path(condition: str, *parts: str, run: int | None = None) -> str:
    """Entity path of a recording item; the one place the layout is spelled out.

    Parameters
    ----------
    condition
        Condition name.
    *parts
        Further path parts; a part with ``/`` (a label such as ``ekf/paper``)
        becomes nested parts. Each part is escaped for rerun.
    run
        Run index: the item lives under ``run/{run:04d}``.

    Returns
    -------
    str
        E.g. ``entity_path("nominal", "est", "ekf", "T_mean_C", run=0)`` is
        ``/cond/nominal/run/0000/est/ekf/T_mean_C``.
    """
    items = ["cond", condition]
    if run is not None:
        items += ["run", f"{run:04d}"]
    for p in parts:
        items += [q for q in str(p).split("/") if q]
    return "/" + "/".join(rr.escape_entity_path_part(q) for q in items)


def representative_runs(results: Any, condition: str) -> list[int]:
    """Run indices of a condition whose full series are recorded."""
    runs = [r.run for r in results.runs_of(condition)]
    return runs[: max(results.study.representative_runs, 0)]


# ------------------------------------------------------------------ metadata
def _git_describe() -> str:
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


# ------------------------------------------------------------------ blueprint
#: Widest grid of estimator panels (columns) in a condition's tab.
_PANEL_COLUMNS = 4
#: Title of the panel of the rows that need no estimator (the oracle, the governor).
_REFERENCES = "references (true plant)"


def _series_contents(origin: str, paths: Sequence[str]) -> list[str]:
    return [f"+ {p}" for p in paths] if paths else [f"+ {origin}/**"]


def _row_groups(results: Any) -> list[tuple[str, list[str]]]:
    """Row labels grouped by estimator (its stop rules or controllers as variants).

    Rows without an estimator (the oracle, the governor) form one group of their own,
    last; ``bayes`` is a group like the estimators', and so is a controller that holds
    its own belief (the ``bayes`` stop).
    """
    groups: dict[str, list[str]] = {}
    references: list[str] = []
    for label, (estimator, controller) in results.pairs().items():
        if estimator:
            groups.setdefault(estimator, []).append(label)
        elif row_has_belief((estimator, controller)):
            groups[label] = [label]
        else:
            references.append(label)
    out = list(groups.items())
    if references:
        out.append((_REFERENCES, references))
    return out


def _whole_run(t_end_s: float) -> rrb.TimeAxis:
    """An x axis fixed on the whole run (the default follows the time cursor)."""
    return rrb.TimeAxis(
        view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
            end=rrb.TimeRangeBoundary.absolute(seconds=float(t_end_s)),
        )
    )


def _plot(
    origin: str,
    paths: Sequence[str],
    name: str,
    t_end_s: float,
    legend: bool = True,
) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        origin=origin,
        contents=_series_contents(origin, paths),
        name=name,
        axis_x=_whole_run(t_end_s),
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop, visible=legend),
    )


def _condition_tab(results: Any, cond: Any, r0: int) -> rrb.Container:
    """One condition: a panel per estimator, a comparison row, the sensor and the depth."""
    study = results.study
    closed = study.kind == "closed_loop"
    runs = results.runs_of(cond.name)
    t_end = float(runs[0].t_s[-1]) if runs and runs[0].t_s.size else float(study.steps)
    depth = f"{study.plant.depth_m * 1000:g} mm"

    def p(*parts: str) -> str:
        return entity_path(cond.name, *parts, run=r0)

    pairs = results.pairs()
    panels = []
    for title, group in _row_groups(results):
        paths = [] if closed else [p("plant", "T_C")]
        for label in group:
            if closed:
                paths.append(p("est", label, "T_true_C"))
            keys = ("T_mean_C",) if title == _REFERENCES else ("T_mean_C", "T_lo_C", "T_hi_C")
            paths += [p("est", label, k) for k in keys]
        if closed:
            paths.append(p("limit", "T_limit_C"))
        # The legend would cover the data: the name says what is drawn, hovering names it.
        if title == _REFERENCES:
            what = ", ".join(group)
        elif not pairs[group[0]][0]:  # a controller's own belief (the bayes stop)
            what = "its own belief: mean, 95 % band, own plant's truth"
        elif closed:
            controllers = [pairs[label][1] for label in group]
            what = ", ".join(controllers)
            if "predictive" in controllers and len(controllers) > 1:
                what += " (darker)"
        else:
            what = "mean, 95 % band, truth"
        name = f"{title} · {what} · T at {depth}, run {r0}"
        panels.append(_plot(p(), paths, name, t_end, legend=title == _REFERENCES))
    labels = results.labels()
    means = [p("plant", "T_C")] if not closed else []
    means += [p("est", label, "T_mean_C") for label in labels]
    comparison = [
        _plot(p(), means, "every estimate (means; colours as above)", t_end, legend=False),
        rrb.TimeSeriesView(
            origin=entity_path(cond.name, "envelope"),
            name="T error across runs (5 / 50 / 95 %)",
            axis_x=_whole_run(t_end),
            plot_legend=rrb.PlotLegend(visible=False),
        ),
        _plot(p(), [p("est", label, "nis") for label in labels], "NIS", t_end, legend=False),
    ]
    shown = next((r for r in runs if r.run == r0), runs[0]) if runs else None
    learners = [label for label in labels if shown and "noise_scale" in shown.series[label]]
    if learners:
        paths = [p("est", label, "noise_scale") for label in learners]
        name = "sensor noise learned: scale of the assumed variance"
        comparison.append(_plot(p(), paths, name, t_end, legend=False))
    cem = [p("plant", "CEM_min"), p("sensor", "y_CEM_min")]
    cem += [p("est", label, "CEM_mean_min") for label in labels]
    sensing = [
        _plot(p(), cem, "CEM43: true, sensed, estimated", t_end, legend=False),
        rrb.TensorView(
            origin=p("plant", "depth", "heatmap"),
            name="T (C) over depth (rows, 0-20 mm) and time",
            scalar_mapping=rrb.TensorScalarMapping(colormap="turbo"),
            view_fit="Fill",
        ),
        rrb.BarChartView(
            origin=p("plant", "depth", "profile"), name="T - 37 C along depth (0-20 mm), now"
        ),
        rrb.TextLogView(origin=p("events"), name="Events"),
    ]
    panel_rows = -(-len(panels) // _PANEL_COLUMNS)
    rows: list[rrb.Container] = [
        rrb.Grid(*panels, grid_columns=-(-len(panels) // panel_rows)),
        rrb.Horizontal(*comparison),
        rrb.Horizontal(*sensing, column_shares=[2, 3, 1.5, 1.5]),
    ]
    shares = [5 if panel_rows > 1 else 3, 2, 2]
    planners = [
        label
        for label in labels
        if runs and "plan_T_C" in next((r for r in runs if r.run == r0), runs[0]).series[label]
    ]
    if planners:
        plans = [
            rrb.Spatial2DView(
                origin=p("est", label, "plan"),
                name=f"{label} · the plan at the time cursor (x min, up: hotter)",
            )
            for label in planners
        ]
        rows.append(rrb.Horizontal(*plans))
        shares.append(2)
    names = _parameters(results)
    if names:
        params = []
        for name in names:
            paths = [p("plant", "param", name)] + [
                p("est", label, "param", name, k)
                for label, pair in results.pairs().items()
                if pair[0]
                for k in ("mean", "lo", "hi")
            ]
            params.append(_plot(p(), paths, f"{name}: estimates and truth", t_end, legend=False))
        rows.append(rrb.Horizontal(*params))
        shares.append(2)
    return rrb.Vertical(*rows, row_shares=shares, name=cond.name)


def default_blueprint(results: Any) -> rrb.Blueprint:
    """The layout the recording opens with.

    One tab per condition, for its first representative run: a panel per estimator
    (the truth, its mean and 95 % band; in closed loop each of its stop rules or
    controllers as a variant with its own plant's true T, and the limit), then the
    means of all side by side, the error envelope across runs and the NIS; the
    dose true, sensed and estimated, the temperature over depth and time, the depth
    profile now, and the events; the parameter estimates when the model has
    parameter states. Every plot shows the whole run. A last tab holds the summary
    table and every run's metrics as bar charts. The blueprint and selection
    panels open collapsed, to leave the plots the room.
    """
    study = results.study
    tabs: list[rrb.Container] = []
    for cond in study.conditions:
        reps = representative_runs(results, cond.name)
        if reps:
            tabs.append(_condition_tab(results, cond, reps[0]))
    metrics = _CLOSED_METRICS if study.kind == "closed_loop" else _OPEN_METRICS
    bars = [
        rrb.BarChartView(origin=entity_path(c.name, "summary", m), name=f"{c.name}: {m}")
        for c in study.conditions
        for m in metrics
    ]
    summary = rrb.Vertical(
        rrb.TextDocumentView(origin="/summary/table", name="Summary"),
        rrb.Grid(*bars, grid_columns=len(metrics)),
        row_shares=[1, 2],
        name="Summary",
    )
    return rrb.Blueprint(
        rrb.Tabs(*tabs, summary, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="t_s", state="collapsed"),
    )


# ------------------------------------------------------------------ logging
class _Logger:
    """Thin wrapper: one ``send_columns`` per series on the step and t_s timelines."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self._styled: set[str] = set()

    def style(self, path: str, name: str, color: str, width: float = 1.5, points: bool = False):
        if path in self._styled:
            return
        self._styled.add(path)
        rgb = rgb255(color)
        if points:
            self.rec.log(
                path, rr.SeriesPoints(colors=[rgb], names=[name], marker_sizes=[1.5]), static=True
            )
        else:
            self.rec.log(
                path, rr.SeriesLines(colors=[rgb], names=[name], widths=[width]), static=True
            )

    def series(self, path: str, t_s: np.ndarray, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=np.float64)
        ok = np.isfinite(values)
        if not ok.any():
            return
        steps = np.arange(values.size)[ok]
        self.rec.send_columns(
            path,
            indexes=[
                rr.TimeColumn("step", sequence=steps),
                rr.TimeColumn("t_s", duration=np.asarray(t_s, dtype=np.float64)[ok]),
            ],
            columns=rr.Scalars.columns(scalars=values[ok]),
        )


def _t_axis(run: Any, n: int) -> np.ndarray:
    t = np.asarray(run.t_s, dtype=np.float64)
    return t if t.size == n else np.arange(n, dtype=np.float64)


def _parameters(results: Any) -> tuple[str, ...]:
    """The parameter states of the study's assumed model, as its runs recorded them."""
    return results.runs[0].parameter_names if results.runs else ()


def _log_run(log: _Logger, results: Any, run: Any, depth_T: np.ndarray | None) -> None:
    study = results.study
    closed = study.kind == "closed_loop"
    c, r = run.condition, run.run
    labels = list(run.series)
    ref = run.series[labels[0]]  # the row the truth is shown from: the oracle in closed loop
    n = ref["T_true_C"].size
    t = _t_axis(run, n)

    def p(*parts: str) -> str:
        return entity_path(c, *parts, run=r)

    truth = "#000000"
    for key, name, val in (
        ("T_C", "true T", ref["T_true_C"]),
        ("CEM_min", "true CEM", ref["cem_true_min"]),
        ("u_C", "surface u", ref["u_C"]),
    ):
        log.style(p("plant", key), name + (" (oracle)" if closed else ""), truth, 2.5)
        log.series(p("plant", key), t, val)
    log.style(p("sensor", "y_CEM_min"), "sensed CEM", "#7f7f7f", points=True)
    log.series(p("sensor", "y_CEM_min"), t, ref["y_cem_min"])
    for name in _parameters(results):
        true = run.truth.get(TRUE_PARAMETER.get(name, name), float("nan"))
        log.style(p("plant", "param", name), f"true {name}", truth, 2.5)
        log.series(p("plant", "param", name), t, np.full(n, true))

    if closed:
        limit = study.stop.T_limit_C
        log.style(p("limit", "T_limit_C"), f"T_limit {limit:g} C", _LIMIT_COLOR, 1.5)
        log.series(p("limit", "T_limit_C"), t, np.full(n, limit))
    pairs = pairs_of(run)
    events: list[tuple[int, str, str]] = []
    for label in labels:
        s = run.series[label]
        color = pair_color(*pairs[label])
        mean, std = s["T_mean_C"], s["T_std_C"]
        for key, name, val, width in (
            ("T_mean_C", f"{label} T", mean, 2.0),
            ("T_lo_C", f"{label} 95 % band", mean - Z95 * std, 0.75),
            ("T_hi_C", f"{label} 95 % band", mean + Z95 * std, 0.75),
            ("CEM_mean_min", f"{label} CEM", s["cem_mean_min"], 1.5),
            ("nis", f"{label} NIS", s["nis"], 1.0),
        ):
            log.style(p("est", label, key), name, color, width)
            log.series(p("est", label, key), t, val)
        if "noise_scale" in s:
            log.style(p("est", label, "noise_scale"), f"{label} noise scale", color, 1.5)
            log.series(p("est", label, "noise_scale"), t, s["noise_scale"])
        for name in _parameters(results):
            if s["x_mean"].shape[1] != len(run.state_names):
                break  # a row without an estimator
            i = run.state_names.index(name)
            pm, ps = s["x_mean"][:, i], s["x_std"][:, i]
            for key, what, val, width in (
                ("mean", name, pm, 2.0),
                ("lo", f"{name} 2.5 %", pm - Z95 * ps, 0.75),
                ("hi", f"{name} 97.5 %", pm + Z95 * ps, 0.75),
            ):
                log.style(p("est", label, "param", name, key), f"{label} {what}", color, width)
                log.series(p("est", label, "param", name, key), t, val)
        if closed:
            log.style(p("est", label, "T_true_C"), f"{label} true T", color, 1.0)
            log.series(p("est", label, "T_true_C"), t, s["T_true_C"])
            log.style(p("est", label, "u_C"), f"{label} u", color, 1.0)
            log.series(p("est", label, "u_C"), t, s["u_C"])
        m = run.metrics.get(label, {})
        stop_t = m.get("stop_time_s", float("nan"))
        if np.isfinite(stop_t):
            k = int(np.searchsorted(t, stop_t))
            reason = m.get("stop_reason", "stop")
            events.append((k, "WARN", f"{label}: stop ({reason}) at t = {stop_t:g} s"))
        if closed or label == labels[0]:
            hit = np.flatnonzero(s["cem_true_min"] >= ABLATION_THRESHOLD_MIN)
            if hit.size:
                who = label if closed else "plant"
                events.append((int(hit[0]), "INFO", f"{who}: ablated at t = {t[hit[0]]:g} s"))
    if events:
        events.sort()
        steps = np.array([e[0] for e in events])
        log.rec.send_columns(
            p("events"),
            indexes=[
                rr.TimeColumn("step", sequence=steps),
                rr.TimeColumn("t_s", duration=t[np.minimum(steps, n - 1)]),
            ],
            columns=rr.TextLog.columns(text=[e[2] for e in events], level=[e[1] for e in events]),
        )
    for label in labels:
        if "plan_T_C" in run.series[label]:
            _log_plans(log.rec, results, run, label, p("est", label, "plan"))
    if depth_T is not None:
        _log_depth(log.rec, p("plant", "depth"), t, depth_T)


def _log_plans(rec: rr.RecordingStream, results: Any, run: Any, label: str, path: str) -> None:
    """A planner's plan at each solve, as lines in a 2D view, latest at the time cursor.

    x is minutes from the start, y the temperature below the limit (C), so hotter is
    up and the limit is the top edge: the plan (mean and its z-sd band) drawn from
    the solve on, over the row's own true T and the limit, labelled at the left.
    """
    s = run.series[label]
    study = results.study
    limit = study.stop.T_limit_C
    pair = results.pairs().get(label, (label, ""))
    color = rgb255(pair_color(*pair))
    t = _t_axis(run, s["T_true_C"].size)
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    z = float(dict(_controller_settings(study, pair[1])).get("z", study.stop.z))

    def xy(t_s: np.ndarray, T_C: np.ndarray) -> np.ndarray:
        return np.column_stack([np.asarray(t_s) / 60.0, limit - np.asarray(T_C)])

    floor_C = float(np.floor(np.nanmin(s["T_true_C"])))
    ticks = np.arange(math.ceil(limit) - 1, floor_C - 1, -2.0)
    rec.log(
        f"{path}/truth",
        rr.LineStrips2D(
            [xy(t, s["T_true_C"]), xy([0.0, t[-1]], [limit, limit])],
            colors=[(0, 0, 0), rgb255(_LIMIT_COLOR)],
            radii=[0.02, 0.03],
            labels=["true T (own plant)", f"T_limit {limit:g} C"],
        ),
        static=True,
    )
    rec.log(
        f"{path}/ticks",
        rr.Points2D(
            np.column_stack([np.zeros(ticks.size), limit - ticks]),
            labels=[f"{v:g} C" for v in ticks],
            radii=0.04,
            colors=(90, 90, 90),
        ),
        static=True,
    )
    for j, t0 in enumerate(s["plan_t_s"]):
        mean, sd = s["plan_T_C"][j].astype(np.float64), s["plan_T_std_C"][j].astype(np.float64)
        tt = t0 + dt * np.arange(1, mean.size + 1)
        ok = bool(s["plan_ok"][j])
        rec.set_time("step", sequence=round(t0 / dt))
        rec.set_time("t_s", duration=float(t0))
        rec.log(
            f"{path}/plan",
            rr.LineStrips2D(
                [xy(tt, mean), xy(tt, mean + z * sd), xy(tt, mean - z * sd)],
                colors=[color] * 3 if ok else [(160, 160, 160)] * 3,
                radii=[0.04, 0.015, 0.015],
                labels=[f"plan at {t0:g} s" + ("" if ok else " (failed: off)"), "", ""],
            ),
        )
    rec.reset_time()


def _controller_settings(study: Any, controller_label: str) -> dict[str, Any]:
    """The settings a study's controller of this label runs with."""
    spec = next((c for c in study.controllers if c.label == controller_label), None)
    return spec.settings_with(study.stop) if spec is not None else {}


def _log_depth(rec: rr.RecordingStream, path: str, t: np.ndarray, T: np.ndarray) -> None:
    """Depth profile: a bar chart over depth per step (the moving front) and a heatmap."""
    # Depth down the rows, time along the columns: the heating front as it moves in.
    rec.log(
        f"{path}/heatmap",
        rr.Tensor(
            T.T.astype(np.float32),
            dim_names=["depth_index", "step"],
            value_range=(float(np.nanmin(T)), float(np.nanmax(T))),
        ),
        static=True,
    )
    # The depths and the colour once; the bars' heights per frame. A frame costs about
    # 0.7 ms (1.4 ms with the depths and colour again): at most _PROFILE_FRAMES per run.
    profile = f"{path}/profile"
    static = [  # as component batches: from_fields without values warns (rerun 0.41)
        rr.components.TensorDataBatch(DEPTHS_MM).described(rr.BarChart.descriptor_abscissa()),
        rr.components.ColorBatch(rgb255("#d62728")).described(rr.BarChart.descriptor_color()),
    ]
    rec.log(profile, static, static=True)
    for k in range(0, T.shape[0], max(1, -(-T.shape[0] // _PROFILE_FRAMES))):
        rec.set_time("step", sequence=k)
        rec.set_time("t_s", duration=float(t[k]))
        rec.log(profile, rr.BarChart.from_fields(values=T[k] - BRAIN.T_blood_C))
    rec.reset_time()


def _depth_profiles(results: Any) -> dict[tuple[str, int], np.ndarray]:
    """Temperature along the mid-line, (K+1, len(DEPTHS_MM)), per representative run.

    The runs keep it (the plant reads it while it runs); a run file of an
    earlier version has none, and its run then shows no profile.
    """
    out: dict[tuple[str, int], np.ndarray] = {}
    for cond in results.study.conditions:
        reps = representative_runs(results, cond.name)
        for run in results.runs_of(cond.name):
            if run.run not in reps:
                continue
            profile = next((s["profile_C"] for s in run.series.values() if "profile_C" in s), None)
            if profile is not None:
                out[(cond.name, run.run)] = np.asarray(profile, dtype=np.float64)
    return out


def _log_envelopes(log: _Logger, results: Any) -> None:
    pairs = results.pairs()
    for cond in results.study.conditions:
        runs = results.runs_of(cond.name)
        if not runs:
            continue
        for label in runs[0].series:
            err = np.stack(
                [r.series[label]["T_mean_C"] - r.series[label]["T_true_C"] for r in runs]
            )
            q = percentiles_over_runs(err, _PERCENTILES)
            t = _t_axis(runs[0], err.shape[1])
            for pct, row in zip(_PERCENTILES, q, strict=True):
                path = entity_path(cond.name, "envelope", label, "T_err_C", f"p{pct:02d}")
                log.style(
                    path,
                    f"{label} error p{pct:02d}",
                    pair_color(*pairs[label]),
                    2.0 if pct == 50 else 0.75,
                )
                log.series(path, t, row)


def _log_summaries(rec: rr.RecordingStream, results: Any) -> None:
    study = results.study
    pairs = results.pairs()
    metrics = _CLOSED_METRICS if study.kind == "closed_loop" else _OPEN_METRICS
    for cond in study.conditions:
        runs = results.runs_of(cond.name)
        if not runs:
            continue
        labels = list(runs[0].series)
        width = 0.8 / len(labels)
        idx = np.array([r.run for r in runs], dtype=np.float64)
        for m in metrics:
            for i, label in enumerate(labels):
                vals = np.array([r.metrics[label].get(m, np.nan) for r in runs], dtype=np.float64)
                rec.log(
                    entity_path(cond.name, "summary", m, label),
                    rr.BarChart(
                        np.nan_to_num(vals, nan=0.0),
                        abscissa=idx - 0.4 + (i + 0.5) * width,
                        widths=[width],
                        color=rgb255(pair_color(*pairs[label])),
                    ),
                    static=True,
                )
    from studies.tables import summary_table

    text = f"# Study `{study.name}`\n\n```\n{summary_table(results)}\n```\n"
    rec.log("/summary/table", rr.TextDocument(text, media_type="text/markdown"), static=True)


def write_recording(results: Any, path: str | Path | None = None) -> Path:
    """Write the study's recording (default ``results.out_dir / "recording.rrd"``).

    Parameters
    ----------
    results
        A finished :class:`studies.montecarlo.StudyResults`; only read.
    path
        Output file; the default is the study directory's ``recording.rrd``.

    Returns
    -------
    pathlib.Path
        The file written. It is written beside the target and renamed into place,
        so an interrupted write never leaves a half-written recording.
    """
    target = Path(path) if path is not None else Path(results.out_dir) / RECORDING_NAME
    # The output-path policy: a link's target is written, a FIFO in place.
    out = check_output(target, make_parents=True)
    profiles = _depth_profiles(results)
    with output_file(out) as tmp:
        _write_recording(results, tmp, profiles)
    return target


def _write_recording(results: Any, tmp: Path, profiles: dict[Any, Any]) -> None:
    study = results.study
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
    try:
        rec.save(tmp, default_blueprint=default_blueprint(results))
        rec.send_recording_name(study.name)
        rec.send_property(
            "study",
            rr.AnyValues(
                name=study.name,
                toml=study_toml(study),
                fingerprint=study.fingerprint(),
                seed=int(study.seed),
                package_version=package_version(),
                git_describe=_git_describe(),
            ),
        )
        log = _Logger(rec)
        for cond in study.conditions:
            reps = set(representative_runs(results, cond.name))
            for run in results.runs_of(cond.name):
                if run.run in reps:
                    _log_run(log, results, run, profiles.get((cond.name, run.run)))
        _log_envelopes(log, results)
        _log_summaries(rec, results)
        rec.flush()
    finally:
        rec.disconnect()
