"""The per-run file format: ``runs/COND/RRRR.npz``, one file per finished run.

A run file is an ``.npz`` archive read with ``allow_pickle=False``:

- ``t_s`` (K+1,): the time of each sample;
- ``meta_json``: JSON text with ``condition``, ``run``, ``metrics`` (per row label),
  ``labels`` (the row labels in order), ``pairs`` (per row label, the
  ``[estimator label, controller name]`` pair it stands for), ``state_names``,
  ``truth`` (what the run drew) and ``parameter_names`` (the model's parameter states);
- per row label, ``LABEL::NAME`` for each series of :attr:`studies.runs.RunResult.series`.

Files written before ``pairs`` was stored lack it; :func:`pairs_from_labels` derives
the pairs from the labels as the tables used to (``ekf/paper`` is ``("ekf", "paper")``,
the closed-loop ``oracle`` is ``("", "oracle")``, an open-loop ``ekf`` is
``("ekf", "protocol")``). Files of version 0.1.0 coded ``stop_reason`` as 0/1/2;
:func:`named_stop_reasons` reads them as names.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from plant.errors import DataError
from plant.io import read_npz
from plant.output_paths import output_file
from studies.runs import ORACLE, STOP_REASONS, RunResult, RunSpec

__all__ = [
    "OPEN_LOOP_CONTROLLER",
    "finished_specs",
    "load_run",
    "named_stop_reasons",
    "pairs_from_labels",
    "pairs_of",
    "run_path",
    "save_run",
]

#: The controller of every open-loop row: the condition's protocol, played back.
OPEN_LOOP_CONTROLLER = "protocol"
_SEP = "::"


def run_path(out_dir: Path, condition: str, run: int) -> Path:
    """Where one run's result lives."""
    return out_dir / "runs" / condition / f"{run:04d}.npz"


def finished_specs(out_dir: Path, specs: Iterable[RunSpec]) -> list[RunSpec]:
    """The specs whose run file exists in ``out_dir``, in the given order."""
    return [s for s in specs if run_path(out_dir, s.condition.name, s.run_index).exists()]


def pairs_from_labels(labels: Sequence[str]) -> dict[str, tuple[str, str]]:
    """The (estimator label, controller name) pair of each row label, read from the label.

    For run files written before the pairs were stored, and for results built without
    them. A study is closed loop when a label holds a ``/`` (``estimator/rule``); its
    :data:`studies.runs.ORACLE` row has no estimator. Open-loop rows are the estimator
    labels under the protocol.
    """
    closed = any("/" in label for label in labels)
    pairs: dict[str, tuple[str, str]] = {}
    for label in labels:
        if closed and "/" in label:
            estimator, _, controller = label.rpartition("/")
            pairs[label] = (estimator, controller)
        elif closed and label == ORACLE:
            pairs[label] = ("", ORACLE)
        else:
            pairs[label] = (label, OPEN_LOOP_CONTROLLER)
    return pairs


def pairs_of(result: RunResult) -> dict[str, tuple[str, str]]:
    """Per row label of a run: its pair, as stored or (when missing) derived from labels."""
    labels = list(result.series) or list(result.metrics)
    if result.pairs and all(label in result.pairs for label in labels):
        return {label: tuple(result.pairs[label]) for label in labels}
    return pairs_from_labels(labels)


def save_run(path: Path, result: RunResult) -> RunResult:
    """Write one run atomically (arrays in npz, metrics as JSON; no pickles).

    Returns the run as :func:`load_run` will read it back (its metadata through the
    JSON it was written as, the same arrays), so that a study can summarise the runs
    it just made without reading them again.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"{label}{_SEP}{k}": v for label, s in result.series.items() for k, v in s.items()}
    meta = {
        "condition": result.condition,
        "run": result.run,
        "metrics": result.metrics,
        "labels": list(result.series),
        "pairs": {label: list(pair) for label, pair in pairs_of(result).items()},
        "state_names": list(result.state_names),
        "truth": result.truth,
        "parameter_names": list(result.parameter_names),
    }
    meta_json = json.dumps(meta)
    buf = io.BytesIO()
    np.savez_compressed(buf, t_s=result.t_s, meta_json=np.str_(meta_json), **arrays)
    with output_file(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return _from_stored(json.loads(meta_json), arrays, result.t_s)


def load_run(path: Path) -> RunResult:
    """Read a run written by :func:`save_run` (or by an earlier version)."""
    z = read_npz(path, "run file")
    try:
        return _from_stored(json.loads(str(z["meta_json"])), z, z["t_s"])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DataError(f"cannot read run file {path}: {exc!r}") from None


def _from_stored(
    meta: dict[str, Any], arrays: Mapping[str, np.ndarray], t_s: np.ndarray
) -> RunResult:
    """A run from its stored metadata and its arrays (``label<sep>name`` keys)."""
    labels = list(meta["labels"])
    series: dict[str, dict[str, np.ndarray]] = {label: {} for label in labels}
    for key, value in arrays.items():
        if _SEP in key:
            label, name = key.split(_SEP, 1)
            series[label][name] = value
    stored = meta.get("pairs")
    if stored is None:
        pairs = pairs_from_labels(labels)
    else:
        pairs = {label: _pair(stored[label]) for label in labels}
    return RunResult(
        meta["condition"],
        int(meta["run"]),
        series,
        named_stop_reasons(meta["metrics"]),
        t_s,
        pairs,
        tuple(str(n) for n in meta.get("state_names", ())),
        {str(k): float(v) for k, v in meta.get("truth", {}).items()},
        tuple(str(n) for n in meta.get("parameter_names", ())),
    )


def _pair(value: Any) -> tuple[str, str]:
    estimator, controller = value
    if not isinstance(estimator, str) or not isinstance(controller, str):
        raise TypeError(f"a row's pair must be two names, got {value!r}")
    return estimator, controller


def named_stop_reasons(metrics: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Run files of version 0.1.0 coded ``stop_reason`` as 0/1/2; read them as names.

    Changes ``metrics`` in place and returns it.
    """
    for m in metrics.values():
        code = m.get("stop_reason")
        if isinstance(code, (int, float)) and code in (0, 1, 2):
            m["stop_reason"] = STOP_REASONS[int(code)]
    return metrics
