"""Running ``studies.cli.main`` in-process on one argument list and judging the outcome.

The command-line contract: exit code 0, or 2 with exactly one line on stderr
(``necrotherm <command>: error: ...``); never a traceback, never another code.
:func:`run_case` runs one case with stdout and stderr captured at the file
descriptors (so C extensions and worker processes are captured too), a time
limit, and warnings recorded; :func:`judge` turns the outcome into a
:class:`Finding` or ``None``.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import sys
import tempfile
import threading
import time
import traceback
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "FINDINGS",
    "WARNINGS",
    "CaseResult",
    "CaseTimeout",
    "FifoReader",
    "Finding",
    "judge",
    "run_case",
    "strip_progress",
]

_PROJECT = ("plant", "nss", "estimators", "studies")


#: Every broken contract seen this session: signature -> (first finding, count).
FINDINGS: dict[str, tuple[Finding, int]] = {}

#: Python warnings raised by cases (a real run prints each on stderr, beside the one
#: error line): "command: exit code: warning" -> (first argv, count). Reported, not failed.
WARNINGS: dict[str, tuple[tuple[str, ...], int]] = {}


class CaseTimeout(BaseException):
    """Raised by the alarm when one case runs past its time limit."""


@dataclass
class CaseResult:
    """What one run of ``main(argv)`` did."""

    argv: list[str]
    code: int | None
    stdout: bytes
    stderr: str
    exc: BaseException | None = None
    tb: list[traceback.FrameSummary] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0


@dataclass(frozen=True)
class Finding:
    """A broken contract: its signature (for deduplication), the argv and the last line."""

    signature: str
    argv: tuple[str, ...]
    last_line: str


class FifoReader:
    """Drain a FIFO from a thread, so a command writing to it never blocks forever."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = bytearray()
        self._stop = threading.Event()
        # Non-blocking: the open succeeds before any writer arrives.
        self._fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                chunk = os.read(self._fd, 65536)
            except BlockingIOError:
                chunk = b""
            if chunk:
                self.data += chunk
            else:
                time.sleep(0.005)

    def close(self) -> None:
        """Stop the thread and close the read end."""
        self._stop.set()
        self._thread.join(5)
        os.close(self._fd)


@contextlib.contextmanager
def _captured_fds() -> Iterator[dict[str, bytes]]:
    """Point fds 1 and 2 (and sys.stdout/sys.stderr) at temporary files for the block."""
    result: dict[str, bytes] = {}
    files = tempfile.TemporaryFile(), tempfile.TemporaryFile()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    saved = os.dup(1), os.dup(2)
    old = sys.stdout, sys.stderr
    os.dup2(files[0].fileno(), 1)
    os.dup2(files[1].fileno(), 2)
    sys.stdout = io.TextIOWrapper(open(os.dup(1), "wb"), encoding="utf-8", write_through=True)
    sys.stderr = io.TextIOWrapper(open(os.dup(2), "wb"), encoding="utf-8", write_through=True)
    try:
        yield result
    finally:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
                stream.close()
        sys.stdout, sys.stderr = old
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)
        for key, f in zip(("stdout", "stderr"), files, strict=True):
            f.seek(0)
            result[key] = f.read()
            f.close()


def _on_alarm(signum: int, frame: object) -> None:
    raise CaseTimeout


def run_case(argv: Sequence[str], *, cwd: Path, limit_s: float) -> CaseResult:
    """Run ``studies.cli.main(argv)`` in ``cwd`` with output captured and a time limit.

    Parameters
    ----------
    argv
        The arguments (without the program name).
    cwd
        Working directory of the case (relative paths and default outputs land there).
    limit_s
        Seconds before the case is interrupted with :class:`CaseTimeout`.
    """
    from studies.cli import main

    argv = list(argv)
    here = Path.cwd()
    code: int | None = None
    exc: BaseException | None = None
    tb: list[traceback.FrameSummary] = []
    start = time.perf_counter()
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with _captured_fds() as out:
            os.chdir(cwd)
            signal.setitimer(signal.ITIMER_REAL, limit_s)
            try:
                code = main(argv)
            except BaseException as e:  # everything escaping main is judged, even SystemExit
                exc = e
                tb = traceback.extract_tb(e.__traceback__)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, previous)
                os.chdir(here)
    seconds = time.perf_counter() - start
    return CaseResult(
        argv,
        code,
        out["stdout"],
        out["stderr"].decode("utf-8", errors="replace"),
        exc,
        tb,
        [f"{w.category.__name__}: {w.message}" for w in caught],
        seconds,
    )


#: A tqdm progress bar as ``study`` and ``demo`` draw it on stderr.
_PROGRESS = re.compile(r"^[^\n\r]*\d+%\|[^\n\r]*\|[^\n\r]*\]\s*$|^[^\n\r]*: \d+\w*/?\S* \[")


def strip_progress(stderr: str) -> list[str]:
    """The lines of ``stderr`` that are not progress bars (tqdm redraws with ``\\r``)."""
    lines = []
    for line in re.split(r"[\r\n]", stderr):
        if line.strip() and not _PROGRESS.search(line):
            lines.append(line)
    return lines


def _where(tb: list[traceback.FrameSummary]) -> str:
    """The innermost project frame of a traceback, as ``module.py:function``."""
    for frame in reversed(tb):
        parts = Path(frame.filename).parts
        for i, part in enumerate(parts):
            if part in _PROJECT and "tests" not in parts[i:]:
                return f"{'/'.join(parts[i:])}:{frame.name}"
    return f"{Path(tb[-1].filename).name}:{tb[-1].name}" if tb else "?"


def judge(result: CaseResult) -> Finding | None:
    """The broken contract of a case, or None when it kept the contract."""
    command = next((a for a in result.argv if not a.startswith("-")), "<none>")
    argv = tuple(result.argv)
    if isinstance(result.exc, CaseTimeout):
        return Finding(f"{command}: timeout", argv, f"no result after {result.seconds:.0f} s")
    if result.exc is not None:
        last = "".join(traceback.format_exception_only(result.exc)).strip().splitlines()[-1]
        name = type(result.exc).__name__
        return Finding(f"{command}: {name} at {_where(result.tb)}", argv, last)
    if result.code not in (0, 2):
        return Finding(f"{command}: exit code {result.code}", argv, result.stderr[-300:])
    lines = strip_progress(result.stderr)
    if "Traceback (most recent call last)" in result.stderr:
        return Finding(f"{command}: traceback on stderr", argv, lines[-1] if lines else "")
    if result.code == 2:
        if len(lines) != 1:
            return Finding(
                f"{command}: {len(lines)} lines on stderr with exit code 2",
                argv,
                " | ".join(lines)[-300:],
            )
        if not lines[0].startswith("necrotherm"):
            return Finding(f"{command}: stderr line not from necrotherm", argv, lines[0][:300])
    return None
