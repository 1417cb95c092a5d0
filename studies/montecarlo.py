"""Run a study: every run's result saved at once, resumable, then aggregated.

Output directory layout::

    study.json          the configuration and its fingerprint
    runs/COND/RRRR.npz  one file per run (written atomically as it finishes)
    runs.csv            a row per run and controller
    summary.json        per controller x condition: metrics (mean, std, min, max,
                        worst, n) and NEES/NIS consistency against chi-square bands
    report.md           tables and a verdict per condition

A killed study resumes with ``resume=True``: finished runs are read back, the
temporaries a killed write left are removed, the rest are run, and the numbers
equal those of an uninterrupted study. An interrupt (KeyboardInterrupt, or
:class:`studies.interrupts.Terminated` for SIGTERM) raised while a run is being
saved discards that run's temporary, so a run file is either whole or absent.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant.errors import ConfigError, DataError
from plant.io import read_npz
from plant.output_paths import output_file, remove_stale_temporaries, write_output_text
from studies.config import StudyConfig
from studies.metrics import aggregate, nees, per_step_consistency
from studies.runs import STOP_REASONS, RunResult, execute_run, make_specs

__all__ = [
    "StudyResults",
    "load_results",
    "load_run",
    "run_study",
    "save_run",
]

_SEP = "::"


def _package_version() -> str:
    try:
        from importlib.metadata import version

        return version("necrotherm")
    except Exception:
        return "unknown"


def run_path(out_dir: Path, condition: str, run: int) -> Path:
    """Where one run's result lives."""
    return out_dir / "runs" / condition / f"{run:04d}.npz"


def save_run(path: Path, result: RunResult) -> None:
    """Write one run atomically (arrays in npz, metrics as JSON; no pickles)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"{label}{_SEP}{k}": v for label, s in result.series.items() for k, v in s.items()}
    meta = {
        "condition": result.condition,
        "run": result.run,
        "metrics": result.metrics,
        "labels": list(result.series),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, t_s=result.t_s, meta_json=np.str_(json.dumps(meta)), **arrays)
    with output_file(path) as tmp:
        tmp.write_bytes(buf.getvalue())


def load_run(path: Path) -> RunResult:
    """Read a run written by :func:`save_run`."""
    z = read_npz(path, "run file")
    try:
        meta = json.loads(str(z["meta_json"]))
        series: dict[str, dict[str, np.ndarray]] = {label: {} for label in meta["labels"]}
        for key, value in z.items():
            if _SEP in key:
                label, name = key.split(_SEP, 1)
                series[label][name] = value
        result = RunResult(
            meta["condition"], int(meta["run"]), series, _named(meta["metrics"]), z["t_s"]
        )
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DataError(f"cannot read run file {path}: {exc!r}") from None
    return result


def _named(metrics: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Run files of version 0.1.0 coded ``stop_reason`` as 0/1/2; read them as names."""
    for m in metrics.values():
        code = m.get("stop_reason")
        if isinstance(code, (int, float)) and code in (0, 1, 2):
            m["stop_reason"] = STOP_REASONS[int(code)]
    return metrics


@dataclass(frozen=True)
class StudyResults:
    """A finished study: its config, every run, and the aggregated summary."""

    study: StudyConfig
    out_dir: Path
    runs: list[RunResult]
    summary: list[dict[str, Any]]

    def labels(self) -> list[str]:
        """Controller labels in the order of the first run."""
        return list(self.runs[0].series) if self.runs else []

    def runs_of(self, condition: str) -> list[RunResult]:
        """Runs of one condition, by run index."""
        return sorted((r for r in self.runs if r.condition == condition), key=lambda r: r.run)


def _write_study_json(out_dir: Path, study: StudyConfig, resume: bool) -> None:
    path = out_dir / "study.json"
    record = {
        "config": study.to_dict(),
        "fingerprint": study.fingerprint(),
        "package_version": _package_version(),
    }
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            old = {}
        if not resume:
            raise ConfigError(
                f"{out_dir} already holds a study; pass --resume to continue it or choose "
                "another --out"
            )
        if old.get("fingerprint") != study.fingerprint():
            raise ConfigError(f"cannot resume: {out_dir} holds a different study configuration")
    write_output_text(path, json.dumps(record, indent=2, default=str))


def _consistency(runs: list[RunResult], label: str) -> dict[str, dict[str, float]]:
    K = runs[0].series[label]["T_mean_C"].size
    nees_runs = np.full((len(runs), K - 1), np.nan)
    nis_runs = np.full((len(runs), K - 1), np.nan)
    for i, r in enumerate(runs):
        s = r.series[label]
        err = np.stack([s["T_mean_C"] - s["T_true_C"], s["cem_mean_min"] - s["cem_true_min"]], -1)
        try:
            nees_runs[i] = nees(err[1:], s["cov"][1:])
        except np.linalg.LinAlgError:
            pass
        nis_runs[i] = s["nis"][1:]
    return {
        "nees": per_step_consistency(nees_runs, dof=2),
        "nis": per_step_consistency(nis_runs, dof=1),
    }


def summarise(study: StudyConfig, runs: Sequence[RunResult]) -> list[dict[str, Any]]:
    """Per condition x controller: aggregated metrics and consistency."""
    records = []
    for cond in study.conditions:
        cruns = sorted((r for r in runs if r.condition == cond.name), key=lambda r: r.run)
        if not cruns:
            continue
        for label in cruns[0].series:
            metrics = aggregate([r.metrics[label] for r in cruns])
            records.append(
                {
                    "condition": cond.name,
                    "estimator": label,
                    "kind": study.kind,
                    "n_runs": len(cruns),
                    "metrics": metrics,
                    "consistency": _consistency(cruns, label),
                }
            )
    return records


def _runs_csv(runs: Sequence[RunResult]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    keys: list[str] = []
    for r in runs:
        for m in r.metrics.values():
            keys = list(m)
            break
        if keys:
            break
    writer.writerow(["condition", "run", "estimator", *keys])
    for r in sorted(runs, key=lambda r: (r.condition, r.run)):
        for label, m in r.metrics.items():
            writer.writerow(
                [
                    r.condition,
                    r.run,
                    label,
                    *(_csv_field(m[k]) for k in keys),
                ]
            )
    return buf.getvalue()


def _csv_field(value: float | str) -> str:
    """A metric in runs.csv: a name as it is, a number to 6 digits, NaN as empty."""
    if isinstance(value, str):
        return value
    return "" if math.isnan(value) else f"{value:.6g}"


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def write_outputs(results: StudyResults) -> None:
    """Write summary.json, runs.csv and report.md (atomically)."""
    from studies.report import render_report

    out = results.out_dir
    write_output_text(
        out / "summary.json",
        json.dumps(
            _json_safe(
                {
                    "study": results.study.name,
                    "kind": results.study.kind,
                    "records": results.summary,
                }
            ),
            indent=2,
        ),
    )
    write_output_text(out / "runs.csv", _runs_csv(results.runs))
    write_output_text(out / "report.md", render_report(results))


def load_results(study: StudyConfig, out_dir: Path) -> StudyResults:
    """Read every finished run of a study directory and summarise it."""
    runs = []
    for spec in make_specs(study):
        path = run_path(out_dir, spec.condition.name, spec.run_index)
        if path.exists():
            runs.append(load_run(path))
    return StudyResults(study, out_dir, runs, summarise(study, runs))


def run_study(
    study: StudyConfig,
    out_dir: str | Path,
    *,
    executor: Any,
    resume: bool = False,
    on_run: Callable[[int, int], None] | None = None,
    write: bool = True,
) -> StudyResults:
    """Run (or finish) a study and write its outputs.

    Parameters
    ----------
    study
        The configuration.
    out_dir
        Output directory (created).
    executor
        From :func:`studies.executors.make_executor`.
    resume
        Continue a study already in ``out_dir`` (same configuration).
    on_run
        Called as ``on_run(done, total)`` after each run is saved (progress).
    write
        Also write summary.json, runs.csv and report.md.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create {out}: {exc.strerror}") from None
    _write_study_json(out, study, resume)
    if resume:  # what a SIGKILL mid-write left behind
        remove_stale_temporaries(out)
    specs = make_specs(study)
    todo = [s for s in specs if not run_path(out, s.condition.name, s.run_index).exists()]
    done = len(specs) - len(todo)
    if on_run:
        on_run(done, len(specs))
    for _, result in executor.map(execute_run, todo):
        save_run(run_path(out, result.condition, result.run), result)
        done += 1
        if on_run:
            on_run(done, len(specs))
    results = load_results(study, out)
    if write:
        write_outputs(results)
    return results
