"""The ``necrotherm`` command line.

Each subcommand lives in its own module under :mod:`studies.commands` and exposes
``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``. Command
modules import heavy dependencies (torch, gtsam, rerun) inside ``run`` only, so
``necrotherm simulate`` starts quickly.

Every input error is reported as one line on stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from plant.errors import NecrothermError

__all__ = ["COMMANDS", "build_parser", "main"]

# name -> module; order is the order of `necrotherm --help`.
COMMANDS: dict[str, str] = {
    "simulate": "studies.commands.simulate",
    "dataset": "studies.commands.dataset",
    "train": "studies.commands.train",
    "estimate": "studies.commands.estimate",
    "study": "studies.commands.study",
    "demo": "studies.commands.demo",
    "view": "studies.commands.view",
    "estimators": "studies.commands.list_estimators",
    "controllers": "studies.commands.list_controllers",
    "errors": "studies.commands.list_errors",
}


class _OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are a single line, exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """Build the parser with every available subcommand."""
    parser = _OneLineParser(
        prog="necrotherm",
        description="Necrosis-driven tissue-temperature estimation for thermal ablation.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_OneLineParser)
    sub.required = True
    for name, module_name in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # subcommand not part of this build
            raise
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _is_project_error(exc: BaseException) -> bool:
    package = type(exc).__module__.split(".")[0]
    return isinstance(exc, NecrothermError) or package in _PACKAGES


_PACKAGES = frozenset({"plant", "nss", "estimators", "control", "studies"})


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error, already printed (2)
        return exc.code if isinstance(exc.code, int) else 2
    from studies.interrupts import Terminated, exit_code, signals_as_exceptions

    try:
        with signals_as_exceptions():
            return int(args._run(args) or 0)
    except ValueError as exc:
        # Input errors raised on purpose by any part of the project (plant's
        # NecrothermError family, estimators' EstimatorError, nss' CheckpointError)
        # are one line and exit 2; anything else is a bug and keeps its traceback.
        if not _is_project_error(exc):
            raise
        # One line even when the message quotes a path or value with a line break in it.
        message = str(exc).replace("\r", "\\r").replace("\n", "\\n")
        print(f"necrotherm {args.command}: error: {message}", file=sys.stderr)
        return 2
    except OSError as exc:
        # The file system refused (a name too long, a disk full, no permission) where
        # no check could foresee it: the user's to fix, one line.
        where = f"{exc.filename}: " if exc.filename else ""
        print(
            f"necrotherm {args.command}: error: {where}{exc.strerror or exc}".replace("\n", "\\n"),
            file=sys.stderr,
        )
        return 2
    except MemoryError:
        print(
            f"necrotherm {args.command}: error: not enough memory (a setting too large for "
            "this machine: particles, hidden units, steps or runs)",
            file=sys.stderr,
        )
        return 2
    except (KeyboardInterrupt, Terminated) as exc:
        # Files being written were discarded by the output-path policy's cleanup.
        print(f"necrotherm {args.command}: interrupted", file=sys.stderr)
        return exit_code(exc)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
