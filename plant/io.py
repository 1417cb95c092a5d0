"""Atomic file output and the CSV schema of ``simulate`` / ``estimate`` files."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import secrets
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from plant.errors import DataError

__all__ = [
    "SIMULATE_COLUMNS",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_writable",
    "read_csv_columns",
    "write_csv_columns",
]

SIMULATE_COLUMNS = ("t_s", "u_C", "T_C", "CEM_min", "y_CEM_min")


def check_writable(path: str | os.PathLike[str]) -> Path:
    """Fail early, with one line, when ``path`` cannot be written.

    Parameters
    ----------
    path
        File that is about to be written.

    Returns
    -------
    Path
        The path, resolved.
    """
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise DataError(f"output path {out} is a directory")
    if not parent.is_dir():
        raise DataError(f"cannot write {out}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise DataError(f"cannot write {out}: directory {parent} is not writable")
    return out


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` on success.

    Nothing is left behind when the body raises, and a reader never sees a
    half-written file.
    """
    out = check_writable(path)
    # Not tempfile.mkstemp: its files are mode 0600; this one gets the usual umask.
    tmp_path = out.parent / f".{out.name}.{secrets.token_hex(6)}.tmp"
    os.close(os.open(tmp_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
    try:
        yield tmp_path
        os.replace(tmp_path, out)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file, then rename)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_csv_columns(
    path: str | os.PathLike[str],
    columns: Mapping[str, np.ndarray],
    *,
    fmt: str = "{:.10g}",
) -> Path:
    """Write equal-length 1-D columns as CSV with a header, atomically.

    NaN values are written as empty fields (a missing sample).
    """
    names = list(columns)
    arrays = [np.asarray(columns[n], dtype=float) for n in names]
    lengths = {a.shape for a in arrays}
    if len(lengths) != 1 or arrays[0].ndim != 1:
        raise DataError(f"columns must be 1-D of one length, got shapes {sorted(lengths)}")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(names)
    for row in zip(*arrays, strict=True):
        writer.writerow(["" if np.isnan(v) else fmt.format(v) for v in row])
    return atomic_write_text(path, buf.getvalue())


def read_csv_columns(
    path: str | os.PathLike[str], required: Sequence[str]
) -> dict[str, np.ndarray]:
    """Read a CSV with a header into float columns; empty fields become NaN.

    Parameters
    ----------
    path
        CSV file.
    required
        Column names that must be present.

    Returns
    -------
    dict
        Every column of the file, as float arrays.

    Raises
    ------
    DataError
        When the file is unreadable, a required column is missing, or a value is
        not a number.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read {p}: {exc.strerror or exc}") from None
    rows = list(csv.reader(io.StringIO(text)))
    rows = [r for r in rows if any(field.strip() for field in r)]
    if not rows:
        raise DataError(f"{p} is empty")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise DataError(f"{p} lacks column(s) {', '.join(missing)} (has {', '.join(header)})")
    data: dict[str, list[float]] = {h: [] for h in header}
    for line_no, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise DataError(f"{p}:{line_no}: expected {len(header)} fields, got {len(row)}")
        for h, field in zip(header, row, strict=True):
            field = field.strip()
            try:
                data[h].append(float(field) if field else float("nan"))
            except ValueError:
                raise DataError(f"{p}:{line_no}: column {h}: {field!r} is not a number") from None
    if len(rows) < 2:
        raise DataError(f"{p} has a header but no rows")
    return {h: np.asarray(v, dtype=float) for h, v in data.items()}
