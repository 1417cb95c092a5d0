"""The CSV schema of ``simulate`` / ``estimate`` files, CSV reading and writing, npz reading.

Writing goes through the output-path policy of :mod:`plant.output_paths`.
"""

from __future__ import annotations

import codecs
import csv
import io
import os
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from plant.errors import DataError
from plant.output_paths import OutputTarget, write_output_text

__all__ = [
    "SIMULATE_COLUMNS",
    "read_csv_columns",
    "read_npz",
    "write_csv_columns",
]

SIMULATE_COLUMNS = ("t_s", "u_C", "T_C", "CEM_min", "y_CEM_min")
#: Bytes read at a time by :func:`read_csv_columns` (each chunk is checked as it arrives).
_CHUNK_BYTES = 1 << 20


def read_npz(path: str | os.PathLike[str], what: str) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` archive (no pickles), or one :class:`DataError` line.

    Parameters
    ----------
    path
        The archive.
    what
        What the file should be ("dataset", "run file"), for the message.

    Raises
    ------
    DataError
        When the file is missing, unreadable, not a zip archive, truncated or
        corrupt, or holds pickled objects.
    """
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            raise DataError(f"{what} {path} is a single .npy array, not an .npz archive")
        with loaded as z:
            return {key: z[key] for key in z.files}
    except DataError:
        raise
    except OSError as exc:
        raise DataError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    except (ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as exc:
        # numpy says "pickled data" for any bytes that are neither zip nor .npy
        reason = "not an .npz archive" if "pickle" in str(exc) else str(exc)
        raise DataError(f"{path} is not a readable .npz {what}: {reason}") from None


def write_csv_columns(
    path: str | os.PathLike[str] | OutputTarget,
    columns: Mapping[str, np.ndarray],
    *,
    fmt: str = "{:.10g}",
) -> Path:
    """Write equal-length 1-D columns as CSV with a header, under the output-path policy.

    NaN values are written as empty fields (a missing sample). ``path`` may be
    an :class:`OutputTarget` from :func:`check_output` (``-`` for standard output).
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
    return write_output_text(path, buf.getvalue())


def _read_text(p: Path) -> str:
    """The UTF-8 text of a file (a byte-order mark dropped), or one DataError.

    The file is read in chunks and checked as it arrives, so a binary stream
    (``/dev/zero``, ``/dev/urandom``) fails at its first bad byte instead of
    being read to the end. A NUL byte marks a binary file; it and an invalid
    UTF-8 sequence are reported by the byte offset of whichever comes first.
    """
    decoder = codecs.getincrementaldecoder("utf-8")()
    parts: list[str] = []
    offset = 0  # bytes read before this chunk
    try:
        with open(p, "rb") as f:
            while True:
                chunk = f.read(_CHUNK_BYTES)
                pending = decoder.getstate()[0]
                final = not chunk
                nul = chunk.find(b"\0")
                try:
                    parts.append(decoder.decode(chunk, final=final))
                except UnicodeDecodeError as exc:
                    bad = offset - len(pending) + exc.start
                    if not 0 <= nul < bad - offset:
                        byte = (pending + chunk)[exc.start]
                        raise DataError(
                            f"cannot read {p}: not UTF-8 text (byte 0x{byte:02x} at offset {bad})"
                        ) from None
                if nul >= 0:
                    raise DataError(
                        f"cannot read {p}: a binary file, not CSV text "
                        f"(NUL byte at offset {offset + nul})"
                    )
                if final:
                    break
                offset += len(chunk)
    except OSError as exc:
        raise DataError(f"cannot read {p}: {exc.strerror or exc}") from None
    text = "".join(parts)
    return text[1:] if text.startswith("\ufeff") else text


def _shown(name: str) -> str:
    """A header name as messages show it: as is, or quoted when it has unprintable characters."""
    return name if name.isprintable() else repr(name)


def read_csv_columns(
    path: str | os.PathLike[str], required: Sequence[str]
) -> dict[str, np.ndarray]:
    """Read a UTF-8 CSV with a header into float columns; empty fields become NaN.

    Parameters
    ----------
    path
        CSV file (UTF-8, with or without a byte-order mark).
    required
        Column names that must be present.

    Returns
    -------
    dict
        Every column of the file, as float arrays of one length.

    Raises
    ------
    DataError
        When the file is unreadable, binary or not UTF-8 (the message gives the
        byte offset of the first bad byte), not CSV, has a missing or repeated
        column, a row of the wrong width, or a value that is not a number.
    """
    p = Path(path)
    text = _read_text(p)
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: list[tuple[int, list[str]]] = []
    try:
        for row in reader:
            if any(field.strip() for field in row):
                rows.append((reader.line_num, row))
    except csv.Error as exc:
        raise DataError(f"{p}:{reader.line_num}: not valid CSV: {exc}") from None
    if not rows:
        raise DataError(f"{p} is empty")
    header = [h.strip() for h in rows[0][1]]
    missing = [c for c in required if c not in header]
    if missing:
        has = ", ".join(map(_shown, header))
        raise DataError(f"{p} lacks column(s) {', '.join(missing)} (has {has})")
    repeated = sorted({h for h in header if header.count(h) > 1})
    if repeated:
        raise DataError(f"{p}: column {_shown(repeated[0])} appears more than once in the header")
    columns: dict[str, list[float]] = {h: [] for h in header}
    for line_no, row in rows[1:]:
        if len(row) != len(header):
            raise DataError(f"{p}:{line_no}: expected {len(header)} fields, got {len(row)}")
        for h, field in zip(header, row, strict=True):
            field = field.strip()
            try:
                columns[h].append(float(field) if field else float("nan"))
            except ValueError:
                shown = repr(field) if len(field) <= 40 else f"{field[:40]!r}..."
                raise DataError(
                    f"{p}:{line_no}: column {_shown(h)}: {shown} is not a number"
                ) from None
    if len(rows) < 2:
        raise DataError(f"{p} has a header but no rows")
    return {h: np.asarray(v, dtype=float) for h, v in columns.items()}
