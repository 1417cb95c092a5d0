"""SIGTERM and SIGINT as exceptions, so that an interrupted command cleans up.

Python turns SIGINT into :class:`KeyboardInterrupt`; SIGTERM, by default, ends the
process at once, leaving half-written temporaries behind. Inside
:func:`signals_as_exceptions` SIGTERM raises :class:`Terminated` instead, so the
``finally`` blocks and the output-path policy's cleanup run for both.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["Terminated", "exit_code", "ignore_interrupts", "signals_as_exceptions"]


class Terminated(BaseException):
    """Raised in the main thread when the process receives SIGTERM."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def signals_as_exceptions() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` (SIGINT stays KeyboardInterrupt).

    Only the main thread can install handlers; elsewhere the block changes nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def exit_code(exc: BaseException) -> int:
    """The shell's convention for a process ended by a signal: 128 + the signal number."""
    if isinstance(exc, Terminated):
        return 128 + signal.SIGTERM
    return 128 + signal.SIGINT


def ignore_interrupts() -> None:
    """Worker-process initializer: leave SIGINT to the parent.

    Ctrl-C reaches every process of the terminal's group; the parent stops the
    study and shuts the pool down, and the workers must not die mid-run with
    tracebacks of their own.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
