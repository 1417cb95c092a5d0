"""Paper-style PNG figures of a finished study (matplotlib, Agg, no pyplot state).

Every figure is drawn from a :class:`studies.montecarlo.StudyResults`; nothing is
re-run. ``write_figures`` writes into ``results.out_dir / "figures"``:

- ``overview.png``: the estimator comparison across Monte Carlo runs. Open loop:
  distribution of the max |T error| before the stop, run-averaged NEES against its
  chi-square band, and 95 % coverage, per condition and estimator. Closed loop:
  peak T after the stop (with T_limit), stop time, dose delivered and runs above
  the limit, per controller.
- ``{condition}_estimates.png``: the first run's true T against each estimate
  with its 95 % band, and CEM true vs sensed (the paper's Fig. 5-8; the open-loop
  estimator is the NSS prediction against the FEM). Closed loop (Fig. 9): one panel
  per stop rule, each controller's own plant, its stop marked, T_limit drawn.
- ``{condition}_errors.png``: the T error envelope across runs (5-95 %, median)
  and the run-averaged NEES per step with its chi-square band.

Each row is drawn by its (estimator, controller) pair (:meth:`StudyResults.pairs`):
colours come from :func:`pair_color` (and :func:`estimator_color` for a bare label,
which the rerun recording uses), the predictive stop rule is dashed.
"""

from __future__ import annotations

import math
import warnings
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from plant.output_paths import output_file
from studies.runs import ORACLE, row_has_belief

__all__ = [
    "DPI",
    "FIGSIZE_IN",
    "Z95",
    "estimator_color",
    "figure_names",
    "pair_color",
    "rgb255",
    "write_figures",
]

#: Resolution and sizes (inches) of the figures: pixel sizes are exact (no tight bbox).
DPI = 100
FIGSIZE_IN: dict[str, tuple[float, float]] = {
    "overview": (12.0, 7.0),
    "estimates": (12.0, 7.0),
    "errors": (12.0, 4.5),
    "control": (12.0, 8.0),
}

_BASE_COLORS = {
    "openloop": "#7f7f7f",
    "ekf": "#1f77b4",
    "ukf": "#ff7f0e",
    "pf": "#2ca02c",
    "fls": "#9467bd",
    ORACLE: "#8c564b",
}
# For estimators without a fixed colour (plug-ins), chosen by a stable hash of the name.
_EXTRA_COLORS = ("#e377c2", "#17becf", "#bcbd22", "#393b79", "#637939", "#8c6d31", "#843c39")
_TRUTH = "#000000"
#: Half-width of a central 95 % normal interval in standard deviations: the estimate bands
#: of the figures and of the recording (``scipy.stats.norm.ppf(0.975)``).
Z95 = 1.959963984540054
_LIMIT = "#d62728"


def pair_color(estimator: str, controller: str) -> str:
    """Colour (``#rrggbb``) of a row given as its (estimator label, controller name) pair.

    The estimator picks the hue (fixed for the shipped estimators, a stable hash for
    others; a row without an estimator, the oracle, takes its controller's); the
    ``predictive`` stop rule is drawn in a darker shade of it. The same pair always
    gets the same colour, in figures and in the recording.
    """
    name = estimator or controller
    base = _BASE_COLORS.get(name)
    if base is None:
        base = _EXTRA_COLORS[zlib.crc32(name.encode()) % len(_EXTRA_COLORS)]
    if controller == "predictive":
        r, g, b = rgb255(base)
        return f"#{int(r * 0.6):02x}{int(g * 0.6):02x}{int(b * 0.6):02x}"
    return base


def estimator_color(label: str) -> str:
    """Colour of a row label such as ``ekf`` or ``ekf/predictive`` (see :func:`pair_color`).

    For callers that hold only the label: its pair is derived as for a run file
    that does not store it (:func:`studies.storage.pairs_from_labels`).
    """
    from studies.storage import pairs_from_labels

    return pair_color(*pairs_from_labels([label])[label])


def rgb255(color: str) -> tuple[int, int, int]:
    """``#rrggbb`` to an (r, g, b) tuple of 0-255 integers."""
    c = color.lstrip("#")
    return int(c[0:2], 16), int(c[2:4], 16), int(c[4:6], 16)


def _linestyle(pair: tuple[str, str]) -> str:
    return "--" if pair[1] == "predictive" else "-"


def figure_names(study: Any) -> list[str]:
    """File names (in ``figures/``) that :func:`write_figures` writes for a study.

    A closed-loop study with a controller that does more than stop (``mpc``,
    ``governor``) also gets ``{condition}_control.png``.
    """
    names = ["overview.png"]
    control = bool(_control_labels(study))
    for c in study.conditions:
        names += [f"{c.name}_estimates.png", f"{c.name}_errors.png"]
        if control:
            names.append(f"{c.name}_control.png")
    return names


def _control_labels(study: Any) -> list[str]:
    """Closed loop: the labels of the study's controllers, when one of them does more
    than stop (the figure compares them); empty otherwise."""
    from control.registry import only_stops

    if study.kind != "closed_loop" or all(only_stops(c.name) for c in study.controllers):
        return []
    return [c.label for c in study.controllers]


# ----------------------------------------------------------------- helpers
def _new_figure(kind: str, rows: int = 1, cols: int = 1, **kw: Any) -> tuple[Any, Any]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=FIGSIZE_IN[kind], dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def _save(fig: Any, path: Path) -> Path:
    # The output-path policy: a link's target is written, a FIFO in place.
    with output_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def _finite(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return a[np.isfinite(a)]


def _metric_values(results: Any, cond: str, label: str, key: str) -> np.ndarray:
    return _finite([r.metrics.get(label, {}).get(key, math.nan) for r in results.runs_of(cond)])


def _record(results: Any, cond: str, label: str) -> dict[str, Any] | None:
    return next(
        (r for r in results.summary if r["condition"] == cond and r["estimator"] == label), None
    )


def _grouped_box(ax: Any, results: Any, labels: list[str], key: str, ylabel: str) -> None:
    """Box plot per condition (groups along x) and label (colours)."""
    conds = [c.name for c in results.study.conditions if results.runs_of(c.name)]
    pairs = results.pairs()
    n = len(labels)
    width = 0.8 / max(n, 1)
    for i, label in enumerate(labels):
        pos, data = [], []
        for j, c in enumerate(conds):
            v = _metric_values(results, c, label, key)
            if v.size:
                pos.append(j - 0.4 + (i + 0.5) * width)
                data.append(v)
        if not data:
            continue
        color = pair_color(*pairs[label])
        ax.boxplot(
            data,
            positions=pos,
            widths=width * 0.85,
            patch_artist=True,
            manage_ticks=False,
            boxprops={"facecolor": color, "alpha": 0.6, "edgecolor": color},
            medianprops={"color": "black"},
            whiskerprops={"color": color},
            capprops={"color": color},
            flierprops={"markeredgecolor": color, "markersize": 3},
        )
        ax.plot([], [], color=color, lw=6, alpha=0.6, label=label)
    ax.set_xticks(range(len(conds)), conds, rotation=20 if len(conds) > 3 else 0, fontsize=8)
    ax.set_xlim(-0.6, len(conds) - 0.4)
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", alpha=0.3)


def _grouped_bars(ax: Any, results: Any, labels: list[str], value: Any, ylabel: str) -> list[str]:
    conds = [c.name for c in results.study.conditions if results.runs_of(c.name)]
    pairs = results.pairs()
    width = 0.8 / max(len(labels), 1)
    for i, label in enumerate(labels):
        xs, ys = [], []
        for j, c in enumerate(conds):
            rec = _record(results, c, label)
            v = value(rec) if rec is not None else math.nan
            if v is not None and math.isfinite(v):
                xs.append(j - 0.4 + (i + 0.5) * width)
                ys.append(v)
        ax.bar(xs, ys, width=width * 0.9, color=pair_color(*pairs[label]), label=label)
    ax.set_xticks(range(len(conds)), conds, rotation=20 if len(conds) > 3 else 0, fontsize=8)
    ax.set_xlim(-0.6, len(conds) - 0.4)
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", alpha=0.3)
    return conds


# ----------------------------------------------------------------- overview
def _overview(results: Any, path: Path) -> Path:
    study = results.study
    labels = results.labels()
    if study.kind == "open_loop":
        fig, axes = _new_figure("overview", 2, 2)
        _grouped_box(
            axes[0, 0],
            results,
            labels,
            "max_err_before_stop_C",
            f"max |T error|, t <= {study.eval_until_s:g} s (C)",
        )
        axes[0, 0].set_title("Error distribution over Monte Carlo runs")
        _grouped_box(axes[0, 1], results, labels, "rmse_before_stop_C", "RMSE before stop (C)")
        axes[0, 1].set_title("RMSE over runs")
        ax = axes[1, 0]
        conds = _grouped_bars(
            ax, results, labels, lambda r: r["consistency"]["nees"]["mean"], "mean NEES"
        )
        ax.set_yscale("log")
        for j, c in enumerate(conds):
            rec = _record(results, c, labels[0])
            if rec is not None:
                lo, hi = rec["consistency"]["nees"]["lo"], rec["consistency"]["nees"]["hi"]
                ax.fill_between([j - 0.45, j + 0.45], lo, hi, color="#2ca02c", alpha=0.15, lw=0)
        ax.axhline(2.0, color="black", lw=0.8, ls=":")
        ax.set_title("Consistency: NEES (2 dof) with its 95 % chi-square band")
        ax = axes[1, 1]
        _grouped_bars(
            ax,
            results,
            labels,
            lambda r: r["metrics"]["coverage95"]["mean"],
            "95 % interval coverage",
        )
        ax.axhline(0.95, color="black", lw=0.8, ls=":")
        ax.set_ylim(0, 1.05)
        ax.set_title("Coverage of the 95 % band")
    else:
        fig, axes = _new_figure("overview", 2, 2)
        s = study.stop
        _grouped_box(axes[0, 0], results, labels, "peak_T_after_stop_C", "peak true T (C)")
        axes[0, 0].axhline(s.T_limit_C, color=_LIMIT, lw=1.2, label=f"T_limit {s.T_limit_C:g} C")
        axes[0, 0].set_title("Peak temperature after the stop")
        _grouped_box(axes[0, 1], results, labels, "stop_time_s", "stop time (s)")
        axes[0, 1].set_title("When the ablation was stopped")
        _grouped_box(axes[1, 0], results, labels, "cem_delivered_min", "CEM delivered (min)")
        axes[1, 0].axhline(70.0, color="black", lw=0.8, ls=":")
        axes[1, 0].set_title("Dose delivered at the target depth")
        _grouped_bars(
            axes[1, 1],
            results,
            labels,
            lambda r: r["metrics"]["exceeded_limit"]["mean"],
            "fraction of runs above T_limit",
        )
        axes[1, 1].set_ylim(0, 1.05)
        axes[1, 1].set_title("Safety: runs whose true T exceeded the limit")
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside right upper", fontsize=8)
    fig.suptitle(f"Study {study.name}: estimators across {study.total_runs} Monte Carlo runs")
    return _save(fig, path)


# ----------------------------------------------------------------- per condition
def _time(run: Any, n: int) -> np.ndarray:
    t = np.asarray(run.t_s, dtype=np.float64)
    return t if t.size == n else np.arange(n, dtype=np.float64)


def _estimates(results: Any, cond: Any, path: Path) -> Path | None:
    runs = results.runs_of(cond.name)
    if not runs:
        return None
    run = runs[0]
    study = results.study
    labels = list(run.series)
    pairs = results.pairs()
    closed = study.kind == "closed_loop"
    depth = f"{study.plant.depth_m * 1000:g} mm"
    groups: list[tuple[str, list[str]]]
    if closed:
        # Each rule's controllers, then the references in every panel: the oracle and a
        # controller's own belief (the bayes stop).
        references = [
            lb
            for lb in labels
            if pairs[lb] == ("", ORACLE) or (not pairs[lb][0] and row_has_belief(pairs[lb]))
        ]
        # The controllers the estimators ran under, in order (the study's `[stop] rules`
        # unless it names its controllers).
        rules = list(dict.fromkeys(pairs[lb][1] for lb in labels if pairs[lb][0]))
        groups = [
            (
                f"stop rule: {rule}",
                [lb for lb in labels if pairs[lb][0] and pairs[lb][1] == rule] + references,
            )
            for rule in rules
        ] or [("references", references)]
    else:
        groups = [("estimates", labels)]
    fig, axes = _new_figure("estimates", 2, len(groups), sharex=True)
    for col, (title, group) in enumerate(groups):
        axT, axC = axes[0, col], axes[1, col]
        group = [g for g in group if g in run.series]
        for i, label in enumerate(group):
            s = run.series[label]
            t = _time(run, s["T_mean_C"].size)
            pair = pairs[label]
            color = pair_color(*pair)
            if i == 0 and not closed:
                axT.plot(t, s["T_true_C"], color=_TRUTH, lw=2.2, label="true T (FEM)")
                axC.plot(t, s["cem_true_min"], color=_TRUTH, lw=2.2, label="true CEM")
            elif closed:  # each controller drives its own plant
                axT.plot(t, s["T_true_C"], color=color, lw=1.0, alpha=0.45)
                axC.plot(t, s["cem_true_min"], color=color, lw=1.0, alpha=0.45)
            if i == 0:
                axC.plot(t, s["y_cem_min"], ".", color="#7f7f7f", ms=2, label="sensed CEM")
            mean, std = s["T_mean_C"], s["T_std_C"]
            axT.plot(t, mean, color=color, ls=_linestyle(pair), lw=1.6, label=label)
            if row_has_belief(pair):  # a row that knows the truth (the oracle) has no band
                axT.fill_between(
                    t, mean - Z95 * std, mean + Z95 * std, color=color, alpha=0.12, lw=0
                )
            axC.plot(t, s["cem_mean_min"], color=color, ls=_linestyle(pair), lw=1.2)
            stop_t = run.metrics.get(label, {}).get("stop_time_s", math.nan)
            if closed and math.isfinite(stop_t):
                axT.axvline(stop_t, color=color, ls=":", lw=1.0)
        if closed:
            st = study.stop
            axT.axhline(st.T_limit_C, color=_LIMIT, lw=1.4, label=f"T_limit {st.T_limit_C:g} C")
            axT.axhline(
                st.T_limit_C - st.buffer_C,
                color=_LIMIT,
                lw=0.8,
                ls="--",
                label=f"T_limit - buffer {st.T_limit_C - st.buffer_C:g} C",
            )
            axT.plot([], [], color="gray", ls=":", label="stop")
            axT.plot([], [], color="gray", alpha=0.45, label="own plant's true T")
        axC.axhline(70.0, color="black", lw=0.8, ls=":", label="ablated (70 min)")
        axT.set_title(f"{cond.name}, run {run.run}: {title}", fontsize=10)
        axT.set_ylabel(f"T at {depth} (C)")
        axC.set_ylabel(f"CEM43 at {depth} (min)")
        axC.set_xlabel("t (s)")
        axT.grid(True, alpha=0.3)
        axC.grid(True, alpha=0.3)
        axT.legend(fontsize=7, loc="best")
        axC.legend(fontsize=7, loc="upper left")
    return _save(fig, path)


def _errors(results: Any, cond: Any, path: Path) -> Path | None:
    from studies.metrics import chi2_band, nees_T, percentiles_over_runs

    runs = results.runs_of(cond.name)
    if not runs:
        return None
    labels = list(runs[0].series)
    pairs = results.pairs()
    fig, axes = _new_figure("errors", 1, 2)
    axE, axN = axes[0, 0], axes[0, 1]
    t = None
    for label in labels:
        err = np.stack([r.series[label]["T_mean_C"] - r.series[label]["T_true_C"] for r in runs])
        t = _time(runs[0], err.shape[1])
        p05, p50, p95 = percentiles_over_runs(err, (5, 50, 95))
        pair = pairs[label]
        color = pair_color(*pair)
        axE.fill_between(t, p05, p95, color=color, alpha=0.15, lw=0)
        axE.plot(t, p50, color=color, ls=_linestyle(pair), lw=1.5, label=label)
        if not row_has_belief(pair):  # the truth (the oracle): no NEES
            continue
        vals = np.full((len(runs), err.shape[1]), np.nan)
        for i, r in enumerate(runs):
            s = r.series[label]
            vals[i, 1:] = nees_T(err[i, 1:], s["cov"][1:, 0, 0])
        vals[~np.isfinite(vals)] = np.nan
        with np.errstate(all="ignore"):
            avg = np.nanmean(vals, axis=0)
        axN.plot(t, avg, color=color, ls=_linestyle(pair), lw=1.2, label=label)
    lo, hi = chi2_band(1, len(runs))
    if t is not None:
        axN.fill_between(
            t, lo, hi, color="#2ca02c", alpha=0.2, lw=0, label=f"95 % band ({len(runs)} runs)"
        )
    axE.axhline(0.0, color="black", lw=0.8)
    axE.set_title(f"{cond.name}: T error across {len(runs)} runs (median, 5-95 %)", fontsize=10)
    axE.set_xlabel("t (s)")
    axE.set_ylabel("T estimate - true T (C)")
    axE.grid(True, alpha=0.3)
    axE.legend(fontsize=7)
    axN.set_yscale("log")
    axN.set_title("Run-averaged NEES of T (1 dof) per step", fontsize=10)
    axN.set_xlabel("t (s)")
    axN.set_ylabel("NEES")
    axN.grid(True, alpha=0.3)
    axN.legend(fontsize=7)
    return _save(fig, path)


def _control(results: Any, cond: Any, path: Path) -> Path | None:
    """Fig. 9 style, a column per controller: each estimator's own plant under it.

    Rows: the true T at the target with the limit, the input, the true dose with the
    ablation target; the first run of the condition.
    """
    controllers = _control_labels(results.study)
    runs = results.runs_of(cond.name)
    if not controllers or not runs:
        return None
    run, pairs, study = runs[0], results.pairs(), results.study
    depth = f"{study.plant.depth_m * 1000:g} mm"
    target = study.stop.cem_target_min or 70.0
    fig, axes = _new_figure("control", 3, len(controllers), sharex=True, sharey="row")
    for col, ctrl in enumerate(controllers):
        axT, axU, axC = axes[0, col], axes[1, col], axes[2, col]
        for label, s in run.series.items():
            if pairs[label][1] != ctrl:
                continue
            t = _time(run, s["T_true_C"].size)
            color = pair_color(*pairs[label])
            name = pairs[label][0] or label
            m = run.metrics.get(label, {})
            when = m.get("time_to_ablation_s", math.nan)
            tag = f"ablated at {when:.0f} s" if math.isfinite(when) else "not ablated"
            axT.plot(t, s["T_true_C"], color=color, lw=1.4, label=f"{name} ({tag})")
            axU.plot(t, s["u_C"], color=color, lw=1.0)
            axC.plot(t, s["cem_true_min"], color=color, lw=1.4)
        axT.axhline(study.stop.T_limit_C, color=_LIMIT, lw=1.2, label="T_limit")
        axC.axhline(target, color="black", lw=0.8, ls=":", label=f"target {target:g} min")
        axT.set_title(f"{cond.name}, run {run.run}: {ctrl}", fontsize=10)
        axT.legend(fontsize=7, loc="lower right")
        axC.legend(fontsize=7, loc="upper left")
        axC.set_xlabel("t (s)")
        for ax in (axT, axU, axC):
            ax.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel(f"true T at {depth} (C)")
    axes[1, 0].set_ylabel("surface input u (C)")
    axes[2, 0].set_ylabel(f"true CEM43 at {depth} (min)")
    for ax in axes[2]:
        ax.set_ylim(0, 2.0 * target)
    return _save(fig, path)


def write_figures(results: Any) -> list[Path]:
    """Write the study's PNG figures into ``results.out_dir / "figures"``.

    Parameters
    ----------
    results
        A finished :class:`studies.montecarlo.StudyResults` (only read).

    Returns
    -------
    list of pathlib.Path
        The files written, in the order of :func:`figure_names`.
    """
    out = Path(results.out_dir) / "figures"
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if not results.runs:
        return written
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN steps (e.g. no update yet)
        written.append(_overview(results, out / "overview.png"))
        for cond in results.study.conditions:
            for kind, draw in (
                ("estimates", _estimates),
                ("errors", _errors),
                ("control", _control),
            ):
                p = draw(results, cond, out / f"{cond.name}_{kind}.png")
                if p is not None:
                    written.append(p)
    return written
