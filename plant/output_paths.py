"""The project's output-path policy: how every command writes a file.

A regular file or a new path is written atomically (temporary file, then rename);
a symlink's target is written and the link kept; a character device or FIFO is
written in place; ``-`` (or the file already open as standard output) is standard
output where a command allows it. Whatever cannot be written is one
:class:`~plant.errors.DataError` line, found before any work starts by creating a
probe file beside the target. See docs/design.md, "Output paths".
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import stat
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from plant.errors import DataError

__all__ = [
    "STDOUT",
    "OutputTarget",
    "check_output",
    "check_output_directory",
    "output_file",
    "remove_stale_temporaries",
    "write_output_bytes",
    "write_output_text",
]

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
    probe = _temporary_name(directory / out.name, "probe")
    try:
        os.close(os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    except OSError as exc:
        raise DataError(f"cannot write {out}: {exc.strerror or exc} in {directory}") from None
    probe.unlink(missing_ok=True)


def _is_standard_output(st: os.stat_result) -> bool:
    """Whether ``st`` is the file behind this process's file descriptor 1."""
    try:
        fd1 = os.fstat(1)
    except OSError:
        return False
    return (st.st_dev, st.st_ino) == (fd1.st_dev, fd1.st_ino)


def _is_descriptor_link(path: Path) -> bool:
    """Whether ``path``'s chain of symlinks passes through ``/proc/*/fd`` or ``/dev/fd``.

    ``/dev/stdout`` is such a link: it names an open file descriptor, whatever
    file (or pipe) is behind it.
    """
    current = path
    for _ in range(40):  # the kernel's own limit on a chain of links
        parts = Path(os.path.abspath(current)).parts
        if parts[1:2] == ("dev",) and parts[2:3] == ("fd",):
            return True
        if len(parts) > 3 and parts[1] == "proc" and parts[3] == "fd":
            return True
        if not current.is_symlink():
            return False
        current = current.parent / os.readlink(current)
    return False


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
    - ``-`` is standard output where ``allow_stdout`` (CSV outputs), and so is
      any path naming the file already open as standard output (``/dev/stdout``,
      or the file stdout was redirected to), so that what the command prints goes
      to stderr instead of colliding with the data;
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
    try:
        st = out.stat()  # through any symlinks
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise DataError(f"cannot write {out}: {exc.strerror or exc}") from None
    target = Path(os.path.realpath(out)) if out.is_symlink() else out
    if st is not None and allow_stdout and _is_standard_output(st):
        # /dev/stdout, or the file the shell redirected stdout to: writing it by name
        # would reopen it at offset 0 and collide with what the command prints.
        return OutputTarget(out, out, "stdout")
    if st is not None and not stat.S_ISREG(st.st_mode):
        if stat.S_ISDIR(st.st_mode):
            raise DataError(f"output path {out} is a directory")
        if not (stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode)):
            raise DataError(f"cannot write {out}: not a regular file, device or FIFO")
        if not os.access(out, os.W_OK):
            raise DataError(f"cannot write {out}: permission denied")
        # Opened by the name given: /dev/stdout's link into /proc resolves to no path.
        return OutputTarget(out, out, "direct")
    if st is not None and out.is_symlink() and _is_descriptor_link(out):
        # /dev/stdout (or /dev/fd/N) redirected to a file: write into the open file,
        # as the shell expects, rather than replace the file behind its back.
        return OutputTarget(out, out, "direct")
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


_TEMPORARY = re.compile(r"^\..+\.[0-9a-f]{12}\.(tmp|probe)$")


#: The longest file name (bytes) most file systems take.
_NAME_MAX = 255


def _temporary_name(target: Path, kind: str) -> Path:
    """``.NAME.<12 hex>.tmp`` beside ``target``: hidden, unique, recognisable.

    ``NAME`` is cut short where the whole would pass the file system's 255 bytes, so
    that any name the file system takes can be written atomically.
    """
    suffix = f".{secrets.token_hex(6)}.{kind}"
    room = _NAME_MAX - 1 - len(suffix)
    name = os.fsencode(target.name)[:room].decode(errors="ignore")
    return target.parent / f".{name}{suffix}"


def remove_stale_temporaries(directory: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporaries an interrupted write left under ``directory``.

    A write killed by SIGKILL (or a power cut) cannot clean up after itself;
    a resumed study calls this first. Only files named as :func:`output_file`
    names its temporaries are touched.

    Returns
    -------
    list of Path
        The files removed.
    """
    removed = []
    for path in sorted(Path(directory).rglob(".*")):
        if _TEMPORARY.match(path.name) and path.is_file() and not path.is_symlink():
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def check_output_directory(path: str | os.PathLike[str]) -> Path:
    """Create ``path`` as a directory if needed and check that files can be made in it.

    Raises
    ------
    DataError
        One line when ``path`` is something other than a directory, cannot be
        created, or is read-only.
    """
    if not os.fspath(path):
        raise DataError("the output directory is empty")
    out = Path(path)
    try:
        if out.exists() and not out.is_dir():
            raise DataError(f"output directory {out} exists and is not a directory")
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create directory {out}: {exc.strerror or exc}") from None
    _probe_directory(out, out / "output")
    return out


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
    tmp_path = _temporary_name(out.target, "tmp")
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
