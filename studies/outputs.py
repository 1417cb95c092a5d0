"""What a study writes besides its run files: study.json, runs.csv, summary.json,
report.md, and (through :func:`finish_study`) the figures and the rerun recording.

Every file is written atomically through :mod:`plant.output_paths`.

``runs.csv`` has one row per run and row label: ``condition``, ``run``, ``estimator``
(the row label, e.g. ``ekf`` or ``ekf/paper`` or ``oracle``), then the row's pair as
``estimator_label`` (``""`` for the oracle) and ``controller`` (``protocol`` in open
loop, the stop rule or ``oracle`` in closed loop), then one column per metric,
then what the run drew for its truth (``true_T0_C``, ``true_d_alpha``, ``true_d_R``,
``true_shift``, ``true_body_offset_C``; :data:`studies.runs.TRUTH_KEYS`).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from plant.errors import ConfigError
from plant.output_paths import write_output_text
from plant.version import package_version
from studies.config import StudyConfig
from studies.frames import run_rows
from studies.runs import RunResult

__all__ = [
    "check_study_json",
    "csv_field",
    "finish_study",
    "json_safe",
    "runs_csv",
    "write_outputs",
    "write_study_json",
]


def check_study_json(out_dir: Path, study: StudyConfig, resume: bool) -> None:
    """Refuse a directory holding a study unless resuming the same one, and run files
    without the study that made them (the checks of :func:`write_study_json`)."""
    path = out_dir / "study.json"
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
    elif any((out_dir / "runs").glob("*/*.npz")):
        # Run files without the study that made them: reusing them would mix studies.
        raise ConfigError(
            f"{out_dir} holds run files (runs/) but no study.json: choose another --out or "
            "remove them"
        )


def write_study_json(out_dir: Path, study: StudyConfig, resume: bool) -> None:
    """Write ``study.json`` after :func:`check_study_json`."""
    check_study_json(out_dir, study, resume)
    record = {
        "config": study.to_dict(),
        "fingerprint": study.fingerprint(),
        "package_version": package_version(),
    }
    write_output_text(out_dir / "study.json", json.dumps(record, indent=2, default=str))


def runs_csv(runs: Sequence[RunResult]) -> str:
    """The text of runs.csv: rows sorted by condition and run, labels in run order."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    columns, rows = run_rows(runs)
    writer.writerow(columns)
    for row in rows:
        writer.writerow([*row[:2], *(csv_field(v) for v in row[2:])])
    return buf.getvalue()


def csv_field(value: float | str) -> str:
    """A metric in runs.csv: a name as it is, a number to 6 digits, NaN as empty."""
    if isinstance(value, str):
        return value
    return "" if math.isnan(value) else f"{value:.6g}"


def json_safe(obj: Any) -> Any:
    """``obj`` with non-finite floats as None (JSON ``null``), in nested dicts and lists."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [json_safe(v) for v in obj]
    return obj


def write_outputs(results: Any) -> None:
    """Write summary.json, runs.csv and report.md of a :class:`studies.aggregate.StudyResults`."""
    from studies.report import render_report

    out = results.out_dir
    write_output_text(
        out / "summary.json",
        json.dumps(
            json_safe(
                {
                    "study": results.study.name,
                    "kind": results.study.kind,
                    "records": results.summary,
                }
            ),
            indent=2,
        ),
    )
    write_output_text(out / "runs.csv", runs_csv(results.runs))
    write_output_text(out / "report.md", render_report(results))


def finish_study(results: Any, *, recording: bool = True) -> None:
    """Write ``figures/*.png`` and ``recording.rrd``, then re-render report.md with figures."""
    if recording:
        from studies.figures import write_figures
        from studies.recording import write_recording

        write_figures(results)
        write_recording(results)
    write_outputs(results)
