"""``report.md``: summary tables, a verdict per condition, figures embedded when present.

The figures are those of :mod:`studies.figures` (``overview.png``, then per condition
``{condition}_estimates.png`` and ``{condition}_errors.png``), linked relative to the
study directory so the report renders wherever the directory is moved.

A summary record names its row by label (``estimator``); which estimator and
controller the row stands for is read from the results' pairs
(:meth:`studies.aggregate.StudyResults.pairs`), never parsed from the label.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from control.governor import GOVERNOR
from control.registry import only_stops
from studies.bayes import BayesGrid
from studies.bayes_stop import BAYES_STOP
from studies.config import BAYES
from studies.runs import ORACLE, TRUE_PARAMETER, row_has_belief

__all__ = ["render_report"]

#: The estimator label of the open-loop baseline the verdicts compare with.
_OPEN_LOOP = "openloop"
Pairs = dict[str, tuple[str, str]]


#: From this magnitude on a figure is printed in scientific notation (a NEES of 1e13
#: written out in full reads as a table cell's worth of digits, not as a number).
_SCIENTIFIC_FROM = 1e5


def _f(v: float | None, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if abs(v) >= _SCIENTIFIC_FROM:
        return f"{v:.{max(digits, 1) + 1}g}"
    return f"{v:.{digits}f}"


def _pct(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{v * 100:.0f} %"


def _unfactored(c: dict[str, Any]) -> str:
    n = c.get("unfactored_runs", 0)
    return f"; {n} run{'s' if n != 1 else ''} without a joint NEES" if n else ""


def _m(rec: dict[str, Any], key: str, stat: str = "mean") -> float:
    return rec["metrics"].get(key, {}).get(stat, math.nan)


def _open_loop_table(records: list[dict[str, Any]]) -> list[str]:
    reference = next((r for r in records if r["estimator"] == BAYES), None)
    ref = _m(reference, "max_err_before_stop_C") if reference else math.nan
    lines = [
        "| estimator | max abs err before stop (C), mean | x bayes | worst "
        "| RMSE before stop (C) | bias (C) | max abs err after stop (C) | 95 % coverage "
        "| NEES of T, mean (steps inside the 95 % band) | NIS |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        c = r["consistency"]["nees_T"]
        err = _m(r, "max_err_before_stop_C")
        ratio = err / ref if ref > 0 else math.nan
        lines.append(
            f"| {r['estimator']} | {_f(err)} | {_f(ratio)} "
            f"| {_f(_m(r, 'max_err_before_stop_C', 'worst'))} "
            f"| {_f(_m(r, 'rmse_before_stop_C'))} | {_f(_m(r, 'bias_before_stop_C'))} "
            f"| {_f(_m(r, 'max_err_after_stop_C'))} | {_f(_m(r, 'coverage95'))} "
            f"| {_f(c['mean'], 2)} ({_pct(c['inside'])}{_unfactored(r['consistency']['nees'])}) "
            f"| {_f(r['consistency']['nis']['mean'], 2)} |"
        )
    return lines


def _closed_loop_table(records: list[dict[str, Any]], pairs: Pairs) -> list[str]:
    """One row per controller; a row that holds no belief (the oracle) has no estimation
    error to show."""
    lines = [
        "| controller | stop time (s), mean | peak T after stop (C), mean | worst "
        "| runs above limit | time above limit (s), mean | CEM delivered (min), mean "
        "| max abs err before stop (C) | forecast band holds the peak |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        exceeded = _m(r, "exceeded_limit") * r["n_runs"]
        believes = row_has_belief(pairs.get(r["estimator"], ("?", "")))
        err = _f(_m(r, "max_err_before_stop_C")) if believes else "-"
        lines.append(
            f"| {r['estimator']} | {_f(_m(r, 'stop_time_s'), 1)} "
            f"| {_f(_m(r, 'peak_T_after_stop_C'))} | {_f(_m(r, 'peak_T_after_stop_C', 'worst'))} "
            f"| {round(exceeded) if math.isfinite(exceeded) else '-'} / {r['n_runs']} "
            f"| {_f(_m(r, 'time_above_limit_s'), 1)} | {_f(_m(r, 'cem_delivered_min'), 1)} "
            f"| {err} | {_pct(_m(r, 'forecast_band_holds'))} |"
        )
    return lines


def _control_table(records: list[dict[str, Any]], bound_label: str | None) -> list[str]:
    """Closed loop: which controllers ablated the target, how fast, and how safely.

    The median time to ablation is over the runs that ablated; each controller's is
    also shown against that of the row ``bound_label`` (the oracle ``governor``, the
    bound), when the study has one.
    """
    if not any("ablated" in r["metrics"] for r in records):
        return []

    by_label = {r["estimator"]: r for r in records}
    bound_rec = by_label.get(bound_label) if bound_label else None
    bound = _m(bound_rec, "time_to_ablation_s", "median") if bound_rec else math.nan
    lines = [
        "| controller | ablated (true CEM43 >= target) | time to ablation (s), median "
        "| vs governor | runs above limit | peak T (C), worst "
        "| solve (ms): a run's median, mean / worst |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in records:
        label = r["estimator"]
        ablated = _m(r, "ablated") * r["n_runs"]
        exceeded = _m(r, "exceeded_limit") * r["n_runs"]
        t = _m(r, "time_to_ablation_s", "median")
        ratio = f"{t / bound:.2f}x" if math.isfinite(t) and math.isfinite(bound) else "-"
        solve = "-"
        if math.isfinite(_m(r, "median_solve_ms")):
            solve = f"{_f(_m(r, 'median_solve_ms'), 1)} / {_f(_m(r, 'worst_solve_ms', 'max'), 1)}"
        lines.append(
            f"| {label} | {round(ablated)} / {r['n_runs']} | {_f(t, 0)} | {ratio} "
            f"| {round(exceeded) if math.isfinite(exceeded) else '-'} / {r['n_runs']} "
            f"| {_f(_m(r, 'peak_T_C', 'max'))} | {solve} |"
        )
    never = [r["estimator"] for r in records if _m(r, "ablated", "max") == 0]
    if never:
        lines += ["", f"Ablated in none of the runs: {', '.join(never)}."]
    return lines


def _parameter_table(
    records: list[dict[str, Any]], names: tuple[str, ...], runs: list[Any]
) -> list[str]:
    """Each row's parameter posterior at the stop (mean of the runs' means and sds)."""
    truths = {}
    for name in names:
        values = [r.truth.get(TRUE_PARAMETER.get(name, name), math.nan) for r in runs]
        truths[name] = float(np.mean(values)) if values else math.nan
    head = " | ".join(f"{n} at the stop: mean (sd)" for n in names)
    lines = [
        f"| estimator | {head} |",
        "|---|" + "---|" * len(names),
        "| truth (mean over runs) | " + " | ".join(_f(truths[n], 3) for n in names) + " |",
    ]
    for r in records:
        cells = [
            f"{_f(_m(r, f'{n}_mean_stop'), 3)} ({_f(_m(r, f'{n}_std_stop'), 3)})" for n in names
        ]
        if all(c == "- (-)" for c in cells):
            continue
        lines.append(f"| {r['estimator']} | " + " | ".join(cells) + " |")
    return lines


def _range_text(lo: float, hi: float) -> str:
    return f"+-{hi:g}" if lo == -hi else f"{lo:g} to {hi:g}"


def _outside_bayes_prior_text(study: Any, runs: list[Any]) -> str | None:
    """How many runs drew a truth outside the ranges ``bayes`` integrates over, or None.

    The ranges are those of the study's :meth:`studies.bayes.BayesGrid.for_study`. Such
    a run's exact posterior piles up at the edge of its range with little spread, so its
    NEES measures the wrong prior, not the estimator (one such run can carry the
    condition's mean NEES to 1e13).
    """
    if not study.has_bayes or not runs:
        return None
    grid = BayesGrid.for_study(study)
    limits = {name: getattr(grid, f"{name}_range") for name in ("d_alpha", "d_R", "shift")}
    outside = dict.fromkeys(limits, 0)
    n_out = 0
    for r in runs:
        beyond = [
            n
            for n, (lo, hi) in limits.items()
            if not lo - 1e-9 <= r.truth.get(n, 0.5 * (lo + hi)) <= hi + 1e-9
        ]
        for n in beyond:
            outside[n] += 1
        n_out += bool(beyond)
    if not n_out:
        return None
    which = ", ".join(f"{n} in {c}" for n, c in outside.items() if c)
    ranges = ", ".join(f"{n} {_range_text(*limits[n])}" for n in limits)
    return (
        f"{n_out} of {len(runs)} runs drew a truth outside the prior of `bayes` ({ranges}; "
        f"outside: {which}): there its posterior piles up at the range's edge, and its "
        "coverage and NEES are those of a prior that excludes the truth."
    )


def _estimator(rec: dict[str, Any], pairs: Pairs) -> str:
    """The estimator label of a record's row (``""`` for a row without one)."""
    return pairs[rec["estimator"]][0]


def _controller(rec: dict[str, Any], pairs: Pairs) -> str:
    """The controller name of a record's row."""
    return pairs[rec["estimator"]][1]


def _open_loop_verdict(records: list[dict[str, Any]], pairs: Pairs) -> str:
    key = "max_err_before_stop_C"
    filters = [
        r
        for r in records
        if _estimator(r, pairs) not in (_OPEN_LOOP, BAYES) and math.isfinite(_m(r, key))
    ]
    base = next((r for r in records if _estimator(r, pairs) == _OPEN_LOOP), None)
    if not filters:
        if base:
            return (
                f"Open-loop model prediction only: max |T error| before the stop "
                f"{_f(_m(base, key))} C on average."
            )
        return ""
    ranked = sorted(filters, key=lambda r: _m(r, key))
    best = ranked[0]
    text = (
        f"Best estimator: **{best['estimator']}**, max |T error| before the stop "
        f"{_f(_m(best, key))} C on average (worst run {_f(_m(best, key, 'worst'))} C)"
    )
    if len(ranked) > 1:
        gap = _m(ranked[1], key) - _m(best, key)
        text += f", {_f(gap)} C ahead of {ranked[1]['estimator']}"
    text += "."
    reference = next((r for r in records if _estimator(r, pairs) == BAYES), None)
    if reference is not None and _m(reference, key) > 0:
        after = "max_err_after_stop_C"
        text += (
            f" The exact posterior (bayes) reaches {_f(_m(reference, key))} C: the best is "
            f"{_f(_m(best, key) / _m(reference, key))}x that; after the stop "
            f"{_f(_m(best, after))} C against bayes's {_f(_m(reference, after))} C."
        )
    if base is not None:
        b = _m(base, key)
        verdict = "beats" if _m(best, key) < b else "does not beat"
        text += f" It {verdict} the open-loop baseline ({_f(b)} C)."
    return text


def _closed_loop_best(
    records: list[dict[str, Any]], rule: str, pairs: Pairs, stop_labels: set[str]
) -> str:
    """Best estimator under one stop rule, against the open-loop baseline under it."""

    def key(r: dict[str, Any]) -> tuple[float, float, float]:
        # Safest first (fewest runs above the limit), then lowest worst peak when
        # unsafe, then the most dose delivered.
        over = _m(r, "exceeded_limit")
        peak = _m(r, "peak_T_after_stop_C", "worst") if over > 0 else 0.0
        return (over, peak, -_m(r, "cem_delivered_min"))

    rows = [r for r in records if _estimator(r, pairs) and _controller(r, pairs) == rule]
    base = next((r for r in rows if _estimator(r, pairs) == _OPEN_LOOP), None)
    cands = [r for r in rows if r is not base]
    if not cands:
        return ""
    best = min(cands, key=key)

    def describe(r: dict[str, Any]) -> str:
        over = _m(r, "exceeded_limit") * r["n_runs"]
        n_over = round(over) if math.isfinite(over) else "-"
        peak, worst = _m(r, "peak_T_after_stop_C"), _m(r, "peak_T_after_stop_C", "worst")
        return (
            f"above the limit in {n_over}/{r['n_runs']} runs, peak {_f(peak)} C "
            f"(worst {_f(worst)} C), stop at {_f(_m(r, 'stop_time_s'), 1)} s, "
            f"{_f(_m(r, 'cem_delivered_min'), 1)} min delivered"
        )

    kind = "stop rule" if rule in stop_labels else "controller"
    text = f"With the **{rule}** {kind}, **{best['estimator']}** did best: {describe(best)}."
    if base is not None:
        verdict = "beats" if key(best) < key(base) else "does not beat"
        text += f" It {verdict} the open-loop baseline {base['estimator']} ({describe(base)})."
    return text


def _closed_loop_verdict(records: list[dict[str, Any]], pairs: Pairs, stop_labels: set[str]) -> str:
    safe = [r for r in records if _m(r, "exceeded_limit", "max") == 0]
    unsafe = [r for r in records if _m(r, "exceeded_limit", "max") > 0]
    parts = []
    if safe:
        best = max(safe, key=lambda r: _m(r, "cem_delivered_min"))
        parts.append(
            f"Never above the limit: {', '.join(r['estimator'] for r in safe)}; of "
            f"these **{best['estimator']}** delivered the most dose "
            f"({_f(_m(best, 'cem_delivered_min'), 1)} min)."
        )
    if unsafe:
        parts.append(
            "Above the limit in some runs: "
            + ", ".join(
                f"{r['estimator']} ({round(_m(r, 'exceeded_limit') * r['n_runs'])}/{r['n_runs']})"
                for r in unsafe
            )
            + "."
        )
    text = " ".join(parts)
    # The stop rules the estimators ran under (the oracle has no estimator).
    rules = sorted({_controller(r, pairs) for r in records if _estimator(r, pairs)})
    for rule in rules:
        best = _closed_loop_best(records, rule, pairs, stop_labels)
        if best:
            text += "\n\n" + best
    bound = _bayes_stop_text(records, pairs)
    if bound:
        text += "\n\n" + bound
    return text


def _bayes_stop_text(records: list[dict[str, Any]], pairs: Pairs) -> str:
    """The ``bayes`` stop's dose, and the filters' predictive stops' as shares of it."""
    bound = next((r for r in records if pairs.get(r["estimator"]) == ("", BAYES_STOP)), None)
    if bound is None:
        return ""
    dose = _m(bound, "cem_delivered_min")
    over = _m(bound, "exceeded_limit") * bound["n_runs"]
    n_over = round(over) if math.isfinite(over) else "-"
    text = (
        f"The predictive rule on the exact posterior (**{bound['estimator']}**) delivered "
        f"{_f(dose, 1)} min, above the limit in {n_over}/{bound['n_runs']} runs"
    )
    doses = [
        _m(r, "cem_delivered_min")
        for r in records
        if _estimator(r, pairs) not in ("", _OPEN_LOOP) and _controller(r, pairs) == "predictive"
    ]
    doses = [d for d in doses if math.isfinite(d)]
    if doses and dose > 0:
        lo, hi = min(doses), max(doses)
        text += (
            f"; the filters' predictive stops delivered {_f(lo, 1)}-{_f(hi, 1)} min, "
            f"{lo / dose:.0%}-{hi / dose:.0%} of it"
        )
    return text + "."


def _stop_labels(study: Any) -> set[str]:
    """Labels of the study's controllers that are stop rules (they only switch off)."""
    return {c.label for c in study.controller_specs() if only_stops(c.name)}


def _figures(figures_dir: Path, names: list[str]) -> list[str]:
    lines = []
    for name in names:
        if (figures_dir / name).is_file():
            lines += [f"![{Path(name).stem}](figures/{name})", ""]
    return lines


def _latent_noise_text(study: Any) -> str:
    """The latent process noise the estimators assume: the study's, and any row's own."""
    rows = [
        (
            e.label,
            study.latent_std if e.latent_std is None else e.latent_std,
            study.latent_drive if e.latent_drive is None else e.latent_drive,
        )
        for e in study.estimators
    ]
    # "at every step" only where some row's noise follows the heating instead
    mixed = "heating" in {study.latent_drive, *(drive for _, _, drive in rows)}

    def words(std: float, drive: str) -> str:
        if drive == "heating":
            return f"{std:g} times the heating drive"
        return f"{std:g} at every step" if mixed else f"{std:g}"

    study_words = words(study.latent_std, study.latent_drive)
    own: dict[str, list[str]] = {}
    for label, std, drive in rows:
        if words(std, drive) != study_words:
            own.setdefault(words(std, drive), []).append(label)
    text = f"Latent process noise (sd per step): {study_words}"
    if own:
        text += " (" + "; ".join(f"{', '.join(ls)}: {v}" for v, ls in own.items()) + ")"
    return text + "."


def _noise_scales(results: Any, label: str) -> list[float]:
    """Every run's ``noise_scale_end`` of the rows of estimator ``label``."""
    return [
        float(m.get("noise_scale_end", math.nan))  # type: ignore[arg-type]
        for r in results.runs
        for row, m in r.metrics.items()
        if r.pairs.get(row, ("",))[0] == label
    ]


def _noise_learning_text(study: Any, scales: dict[str, list[float]]) -> str | None:
    """Which estimators learned the sensor's noise level (``scales``: per estimator
    label, every run's ``noise_scale_end``; NaN where it did not learn), how, and the
    range of the scales they ended with."""
    learned = {label: [v for v in values if v == v] for label, values in scales.items()}
    ranges = [f"{label} {min(v):.2f}-{max(v):.2f}" for label, v in learned.items() if v]
    if not ranges:
        return None
    # NoiseAdaptive's variational scale, or a bank's own weights over its noise scales
    variational = {e.label: study.learns_noise(e) for e in study.estimators}
    by = [label for label, v in learned.items() if v and variational.get(label)]
    banks = [label for label, v in learned.items() if v and not variational.get(label)]
    how = []
    if by:
        how.append(
            f"{', '.join(by)} (prior worth {study.measurement.noise_prior_readings:g} readings)"
        )
    if banks:
        how.append(f"{', '.join(banks)} (its members' weights over their noise scales)")
    return (
        f"Sensor noise level learned from the readings by {' and '.join(how)}; scale of the "
        f"assumed noise variance at the end, over all runs: {', '.join(ranges)}."
    )


def render_report(results: Any) -> str:
    """Markdown report of a :class:`studies.montecarlo.StudyResults`."""
    study = results.study
    pairs = results.pairs()
    figures_dir = results.out_dir / "figures"
    governor = next((c.label for c in study.controllers if c.name == GOVERNOR), None)
    lines = [f"# Study `{study.name}`", ""]
    lines.append(
        f"{study.kind.replace('_', ' ')}; {study.runs_text()}, seed {study.seed}, "
        f"{study.steps} steps of 1 s, NSS model `{study.model}`, plant {study.plant.dim}D FEM at "
        f"{study.plant.depth_m * 1000:g} mm."
    )
    lines.append(_latent_noise_text(study))
    scales = {e.label: _noise_scales(results, e.label) for e in study.estimators}
    learned = _noise_learning_text(study, scales)
    if learned:
        lines.append(learned)
    if study.kind == "open_loop":
        lines.append(f'"Before the stop" is t <= {study.eval_until_s:g} s.')
    else:
        s = study.stop
        lines.append(
            f"Stop rules: paper (T_est >= {s.T_limit_C:g} - {s.buffer_C:g} C), predictive "
            f"(forecast peak + {s.z:g} sd >= {s.T_limit_C:g} - {s.margin_C:g} C); necrosis "
            f"feedback stops at measured CEM {s.cem_target_min:g} min. `{ORACLE}` stops on the "
            "true plant's forecast."
        )
        if any(pair == ("", BAYES_STOP) for pair in pairs.values()):
            lines.append(
                "`bayes` applies the predictive rule to the exact posterior over the physics "
                "plant family (uniform over the estimators' prior ranges), not to an "
                "estimator: what a calibrated belief delivers with that rule."
            )
    lines.append("")
    lines += _figures(figures_dir, ["overview.png"])
    for cond in study.conditions:
        recs = [r for r in results.summary if r["condition"] == cond.name]
        if not recs:
            continue
        lines += [f"## {cond.name}", ""]
        if study.kind == "open_loop":
            lines += _open_loop_table(recs)
        else:
            lines += _closed_loop_table(recs, pairs)
        lines.append("")
        verdict = (
            _open_loop_verdict(recs, pairs)
            if study.kind == "open_loop"
            else _closed_loop_verdict(recs, pairs, _stop_labels(study))
        )
        if verdict:
            lines += [verdict, ""]
        runs = results.runs_of(cond.name)
        outside = _outside_bayes_prior_text(study, runs)
        if outside:
            lines += [outside, ""]
        control = _control_table(recs, governor) if study.kind == "closed_loop" else []
        if control:
            lines += ["Ablation control:", "", *control, ""]
        names = runs[0].parameter_names if runs else ()
        if names:
            lines += ["Parameter estimates:", ""]
            lines += [*_parameter_table(recs, names, runs), ""]
        lines += _figures(
            figures_dir,
            [f"{cond.name}_estimates.png", f"{cond.name}_errors.png", f"{cond.name}_control.png"],
        )
    return "\n".join(lines)
