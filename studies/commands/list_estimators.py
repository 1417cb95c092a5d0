"""``necrotherm estimators``: list the registered estimators (built-in and plug-ins)."""

from __future__ import annotations

import argparse

HELP = "list the registered estimators with one-line summaries"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This command has no options."""


def run(args: argparse.Namespace) -> int:
    """Print ``name  summary`` per estimator, built-ins first."""
    from estimators import available

    print_summaries(available())
    return 0


def print_summaries(names: dict[str, str]) -> None:
    """``name  summary`` per line, names padded to one width."""
    width = max(len(n) for n in names)
    for name, summary in names.items():
        print(f"{name:<{width}}  {summary}")
