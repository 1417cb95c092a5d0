"""File output under one policy, and the CSV schema of ``simulate`` / ``estimate`` files."""

from __future__ import annotations

import codecs
import contextlib
import csv
import io
import os
import secrets
import stat
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant.errors import DataError

__all__ = [
    "SIMULATE_COLUMNS",
    "STDOUT",
    "OutputTarget",
    "check_output",
    "output_file",
    "read_csv_columns",
    "write_csv_columns",
    "write_output_bytes",
    "write_output_text",
]

SIMULATE_COLUMNS = ("t_s", "u_C", "T_C", "CEM_min", "y_CEM_min")
#: Bytes read at a time by :func:`read_csv_columns` (each chunk is checked as it arrives).
_CHUNK_BYTES = 1 << 20


#: The path that means standard output, for outputs that allow it (CSV files).
STDOUT = "-"


@dataclass(frozen=True, slots=True)
class OutputTarget:
    """Where an output goes and how it is written (see :func:`check_output`).

    Attributes
    ----------
    path
        What the user gave.
    target
        The file that receives the bytes: ``path`` itself, or a symlink's target.
    mode
        ``"atomic"`` (a regular file or a new path: temporary file beside the
        target, then a rename), ``"direct"`` (an existing character device or
        FIFO, opened and written in place) or ``"stdout"``.
    """

    path: Path
    target: Path
    mode: str


def _probe_directory(directory: Path, out: Path) -> None:
    """Create and remove a file in ``directory``: the only check a read-only mount cannot fool."""
    probe = directory / f".{out.name}.{secrets.token_hex(6)}.probe"
    try:
        os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    except OSError as exc:
        raise DataError(f"cannot write {out}: {exc.strerror or exc} in {directory}") from None
    probe.unlink(missing_ok=True)


def check_output(
    path: str | os.PathLike[str], *, allow_stdout: bool = False, make_parents: bool = False
) -> OutputTarget:
    """Decide how ``path`` is written, failing with one line when it cannot be.

    The project's output-path policy, applied by every command that writes a file:

    - a regular file or a new path is written atomically (temporary file beside
      it, then a rename), so a reader never sees half a file and an interrupted
      write leaves the old one intact;
    - a symlink is resolved and its target written atomically; the link stays;
    - an existing character device or FIFO (``/dev/null``, a named pipe) is
      written directly, never replaced;
    - ``-`` is standard output where ``allow_stdout`` (CSV outputs);
    - anything else (a directory, a socket or block device, a missing or
      read-only directory, no permission) raises :class:`DataError`.

    Parameters
    ----------
    path
        The output path the user gave.
    allow_stdout
        Accept ``-`` for standard output.
    make_parents
        Create missing parent directories (they stay if the command fails later).

    Returns
    -------
    OutputTarget
        The checked target; pass it (or the path) to :func:`output_file`.
    """
    text = os.fspath(path)
    if text == STDOUT:
        if not allow_stdout:
            raise DataError("'-' (standard output) is not accepted for this output")
        return OutputTarget(Path(STDOUT), Path(STDOUT), "stdout")
    if not text:
        raise DataError("the output path is empty")
    out = Path(text)
    target = Path(os.path.realpath(out)) if out.is_symlink() else out
    try:
        st = target.stat()
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise DataError(f"cannot write {out}: {exc.strerror or exc}") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        if stat.S_ISDIR(st.st_mode):
            raise DataError(f"output path {out} is a directory")
        if not (stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode)):
            raise DataError(f"cannot write {out}: not a regular file, device or FIFO")
        if not os.access(target, os.W_OK):
            raise DataError(f"cannot write {out}: permission denied")
        return OutputTarget(out, target, "direct")
    parent = target.parent
    if make_parents and not parent.exists():
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DataError(f"cannot create directory {parent}: {exc.strerror or exc}") from None
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise DataError(f"cannot write {out}: {parent} {what}")
    _probe_directory(parent, out)
    return OutputTarget(out, target, "atomic")


@contextlib.contextmanager
def output_file(path: str | os.PathLike[str] | OutputTarget) -> Iterator[Path]:
    """Yield the path to write ``path``'s content to, following :func:`check_output`.

    For an atomic target this is a temporary file beside it, renamed over the
    target when the body returns and removed when it raises (a reader never sees
    a half-written file). For a device or FIFO it is the target itself.
    Standard output has no path: use :func:`write_output_bytes`.
    """
    out = path if isinstance(path, OutputTarget) else check_output(path)
    if out.mode == "stdout":
        raise DataError("standard output cannot be written through a path")
    if out.mode == "direct":
        yield out.target
        return
    # Not tempfile.mkstemp: its files are mode 0600; this one gets the usual umask.
    tmp_path = out.target.parent / f".{out.target.name}.{secrets.token_hex(6)}.tmp"
    try:
        os.close(os.open(tmp_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
    except OSError as exc:
        raise DataError(f"cannot write {out.path}: {exc.strerror or exc}") from None
    try:
        yield tmp_path
        os.replace(tmp_path, out.target)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_output_bytes(path: str | os.PathLike[str] | OutputTarget, data: bytes) -> Path:
    """Write ``data`` to ``path`` under the output-path policy (:func:`check_output`)."""
    out = path if isinstance(path, OutputTarget) else check_output(path)
    if out.mode == "stdout":
        sys.stdout.flush()
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
        return out.path
    try:
        with output_file(out) as tmp:
            tmp.write_bytes(data)
    except OSError as exc:
        raise DataError(f"cannot write {out.path}: {exc.strerror or exc}") from None
    return out.path


def write_output_text(path: str | os.PathLike[str] | OutputTarget, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` under the output-path policy."""
    return write_output_bytes(path, text.encode("utf-8"))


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
